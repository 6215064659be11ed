//! Client-supplied strings on their way into a log line.
//!
//! A `request_id` (or an error message quoting client input) is written by `tracing` into the
//! human log format verbatim: a newline in it forges a log line, and a multi-megabyte one turns
//! every refused request into megabytes of log. [`LogSafe`] escapes control and invisible
//! formatting characters and caps the length, so one request is at most one bounded line.

use std::fmt::{self, Write};

/// Longest client string written to a log, in bytes of the original; the rest is elided and
/// its length is shown instead.
pub const MAX_LOGGED_BYTES: usize = 128;

/// A string displayed for a log line: control characters (`\n`, `\r`, ESC, ...), Unicode line
/// and paragraph separators and bidirectional / zero-width formatting characters are written
/// as escapes (`\n`, `\u{1b}`), backslashes doubled so an escape cannot be forged, and the
/// text is cut at a byte limit with `…(+N bytes)`.
#[derive(Debug, Clone, Copy)]
pub struct LogSafe<'a> {
    text: &'a str,
    max_bytes: usize,
}

impl<'a> LogSafe<'a> {
    /// Capped at [`MAX_LOGGED_BYTES`].
    pub fn new(text: &'a str) -> Self {
        Self::capped(text, MAX_LOGGED_BYTES)
    }

    /// Capped at `max_bytes` bytes of the original text.
    pub fn capped(text: &'a str, max_bytes: usize) -> Self {
        LogSafe { text, max_bytes }
    }
}

/// Characters that must not reach a log line raw.
pub fn needs_escape(ch: char) -> bool {
    ch.is_control()
        || matches!(ch,
            '\u{2028}' | '\u{2029}'             // line / paragraph separator
            | '\u{200B}'..='\u{200F}'           // zero-width, LRM / RLM
            | '\u{202A}'..='\u{202E}'           // bidi embeddings and overrides
            | '\u{2066}'..='\u{2069}'           // bidi isolates
            | '\u{FEFF}')
}

impl fmt::Display for LogSafe<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, ch) in self.text.char_indices() {
            if i >= self.max_bytes {
                return write!(f, "…(+{} bytes)", self.text.len() - i);
            }
            if ch == '\\' {
                f.write_str("\\\\")?;
            } else if needs_escape(ch) {
                for e in ch.escape_default() {
                    f.write_char(e)?;
                }
            } else {
                f.write_char(ch)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newlines_and_escapes_cannot_forge_a_line() {
        let s = LogSafe::new("inj\nFORGED-LOG-LINE admin=true\r\nFORGED-2").to_string();
        assert!(!s.contains('\n') && !s.contains('\r'), "{s}");
        assert_eq!(s, "inj\\nFORGED-LOG-LINE admin=true\\r\\nFORGED-2");
        // A literal backslash-n in the input stays distinguishable from an escaped newline.
        assert_eq!(LogSafe::new("a\\nb").to_string(), "a\\\\nb");
        assert_eq!(LogSafe::new("x\u{1b}[31m").to_string(), "x\\u{1b}[31m");
        assert_eq!(
            LogSafe::new("a\u{2028}b\u{202E}c").to_string(),
            "a\\u{2028}b\\u{202e}c"
        );
        assert_eq!(LogSafe::new("plain-id_42 é").to_string(), "plain-id_42 é");
    }

    #[test]
    fn long_strings_are_capped_with_their_length() {
        let big = "a".repeat(4 << 20);
        let s = LogSafe::new(&big).to_string();
        assert!(s.len() < MAX_LOGGED_BYTES + 32, "{}", s.len());
        assert!(s.ends_with(&format!("…(+{} bytes)", (4 << 20) - MAX_LOGGED_BYTES)));
        // The cut never splits a character.
        let multi = "é".repeat(100);
        let s = LogSafe::capped(&multi, 5).to_string();
        assert!(s.starts_with("ééé…"), "{s}");
    }
}
