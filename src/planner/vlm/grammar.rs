//! Grammar-constrained decoding of the waypoint text with `outlines-core`.
//!
//! The output format is a regular language (six `(x,y)` pairs with a fixed number of decimals
//! and bounded values), so a regex compiled against the tokenizer's vocabulary gives, for every
//! automaton state, the set of tokens that keep the text valid. That index is built once at
//! load; during decoding the per-step cost is one state transition and one mask over the logits.
//! Every finished output therefore parses into exactly six pairs inside the configured bounds
//! (bounds are enforced on the integer part: a value is at most `1 - 10^-decimals` outside).
//!
//! Why outlines-core: it is a maintained library built for exactly this (regex -> token-level
//! index) and its index is a plain state -> token -> state map, which is what we need;
//! `llguidance` handles full CFGs and JSON schemas we do not need, at a larger build cost.

use std::collections::HashMap;

use outlines_core::index::Index;
use outlines_core::vocabulary::Vocabulary;

use super::config::OutputFormat;
use crate::error::{Error, Result};

/// Regex for the decimal integers `0..=n`, without leading zeros.
fn uint_upto(n: u64) -> String {
    let s = n.to_string();
    let d: Vec<u8> = s.bytes().map(|b| b - b'0').collect();
    let k = d.len();
    let mut alts: Vec<String> = Vec::new();
    if k > 1 {
        alts.push("[0-9]".into());
        for m in 2..k {
            alts.push(format!("[1-9][0-9]{{{}}}", m - 1));
        }
    }
    for i in 0..k {
        let lo = if i == 0 && k > 1 { 1 } else { 0 };
        let di = d[i];
        if di > lo {
            let class = if di - 1 == lo {
                lo.to_string()
            } else {
                format!("[{lo}-{}]", di - 1)
            };
            let rest = k - i - 1;
            let tail = if rest > 0 {
                format!("[0-9]{{{rest}}}")
            } else {
                String::new()
            };
            alts.push(format!("{}{class}{tail}", &s[..i]));
        }
    }
    alts.push(s);
    format!("(?:{})", alts.join("|"))
}

/// Regex for a fixed-point number in `[lo, hi]` (integer-part resolution).
fn number(range: [f64; 2], decimals: u32) -> String {
    let frac = format!("\\.[0-9]{{{decimals}}}");
    let mut alts = Vec::new();
    if range[1] >= 0.0 {
        alts.push(format!("{}{frac}", uint_upto(range[1].trunc() as u64)));
    }
    if range[0] < 0.0 {
        alts.push(format!("-{}{frac}", uint_upto((-range[0]).trunc() as u64)));
    }
    format!("(?:{})", alts.join("|"))
}

/// The regex of the whole waypoint text, e.g. `[(1.00,0.00),...]` with six pairs.
pub fn waypoint_regex(fmt: &OutputFormat) -> String {
    let pair = format!(
        "\\({},{}\\)",
        number(fmt.x_range, fmt.decimals),
        number(fmt.y_range, fmt.decimals)
    );
    format!("\\[{pair}(?:,{pair}){{5}}\\]")
}

/// Every byte a text of [`waypoint_regex`] can contain.
const WAYPOINT_BYTES: &[u8] = b"0123456789.-,()[]";

/// Whether `raw` (a token as the vocabulary spells it) can be skipped without decoding it:
/// with a byte-level decoder each character stands for one byte and the printable ASCII
/// characters for themselves, so a token with any character outside [`WAYPOINT_BYTES`]
/// decodes to some byte outside them and the grammar never allows it. Skipping those keeps
/// the index the same (tested) and cuts its build from seconds to milliseconds on a
/// 151,936-token vocabulary, which is almost all words.
fn never_allowed(byte_level: bool, raw: &str) -> bool {
    byte_level && raw.bytes().any(|b| !WAYPOINT_BYTES.contains(&b))
}

/// Token-level index of the waypoint grammar for one tokenizer.
pub struct WaypointGrammar {
    index: Index,
    /// Allowed tokens per state, precomputed from the index.
    allowed: HashMap<u32, Vec<u32>>,
    stop_token: u32,
    vocab_size: usize,
}

impl WaypointGrammar {
    /// Builds the index. `stop_token` (e.g. `<|im_end|>`) is the only token allowed once the
    /// text is complete. Tokens are taken by their decoded text; special tokens and tokens that
    /// do not decode to clean UTF-8 are never allowed.
    pub fn new(
        tokenizer: &tokenizers::Tokenizer,
        fmt: &OutputFormat,
        stop_token: u32,
        vocab_size: usize,
    ) -> Result<Self> {
        Self::build(tokenizer, fmt, stop_token, vocab_size, true)
    }

    /// [`Self::new`], skipping the tokens the grammar cannot allow before decoding them
    /// (`prefilter`, see [`never_allowed`]) or not (tests compare the two).
    fn build(
        tokenizer: &tokenizers::Tokenizer,
        fmt: &OutputFormat,
        stop_token: u32,
        vocab_size: usize,
        prefilter: bool,
    ) -> Result<Self> {
        let byte_level = prefilter
            && matches!(
                tokenizer.get_decoder(),
                Some(tokenizers::DecoderWrapper::ByteLevel(_))
            );
        let mut vocab = Vocabulary::new(stop_token);
        let special: std::collections::HashSet<u32> = tokenizer
            .get_added_tokens_decoder()
            .iter()
            .filter(|(_, t)| t.special)
            .map(|(id, _)| *id)
            .collect();
        for id in 0..tokenizer.get_vocab_size(true) as u32 {
            if id == stop_token || special.contains(&id) || id as usize >= vocab_size {
                continue;
            }
            if tokenizer
                .id_to_token(id)
                .is_some_and(|raw| never_allowed(byte_level, &raw))
            {
                continue;
            }
            let Ok(text) = tokenizer.decode(&[id], false) else {
                continue;
            };
            if text.is_empty() || text.contains('\u{FFFD}') {
                continue;
            }
            vocab
                .try_insert(text.into_bytes(), id)
                .map_err(|e| Error::config("tokenizer.json", format!("grammar vocabulary: {e}")))?;
        }
        let regex = waypoint_regex(fmt);
        let index = Index::new(&regex, &vocab).map_err(|e| {
            Error::config(
                "tokenizer.json",
                format!("the tokenizer cannot express the waypoint grammar {regex}: {e}"),
            )
        })?;
        let allowed = index
            .transitions()
            .iter()
            .map(|(s, t)| {
                let mut v: Vec<u32> = t.keys().copied().collect();
                v.sort_unstable();
                (*s, v)
            })
            .collect();
        Ok(WaypointGrammar {
            index,
            allowed,
            stop_token,
            vocab_size,
        })
    }

    /// Number of automaton states with outgoing tokens.
    pub fn num_states(&self) -> usize {
        self.allowed.len()
    }

    /// A fresh per-request decoding state.
    pub fn start(&self) -> GrammarState<'_> {
        GrammarState {
            grammar: self,
            state: Some(self.index.initial_state()),
            consumed: 0,
            scratch: Vec::new(),
        }
    }
}

/// One request's position in the grammar; implements the model's logits hook.
pub struct GrammarState<'g> {
    grammar: &'g WaypointGrammar,
    /// `None` after the stop token (or an impossible transition).
    state: Option<u32>,
    consumed: usize,
    scratch: Vec<f32>,
}

impl GrammarState<'_> {
    /// Advances over the tokens generated since the last call.
    fn advance(&mut self, generated: &[u32]) {
        for &tok in &generated[self.consumed.min(generated.len())..] {
            self.state = self
                .state
                .and_then(|s| self.grammar.index.next_state(&s, &tok));
        }
        self.consumed = generated.len();
    }

    /// Whether the text so far is a complete waypoint list.
    pub fn is_complete(&self) -> bool {
        self.state
            .is_some_and(|s| self.grammar.index.is_final_state(&s))
    }

    /// The tokens allowed next, sorted: the state's outgoing tokens, or only the stop token
    /// once the state has none (after the stop token, or an impossible transition).
    pub fn allowed_ids(&mut self, generated: &[u32]) -> &[u32] {
        self.advance(generated);
        match self.state.and_then(|s| self.grammar.allowed.get(&s)) {
            Some(ids) => ids,
            None => std::slice::from_ref(&self.grammar.stop_token),
        }
    }

    /// Masks `logits` to the tokens allowed next (only the stop token once complete).
    pub fn mask(&mut self, generated: &[u32], logits: &mut [f32]) {
        self.advance(generated);
        let n = logits.len().min(self.grammar.vocab_size);
        let allowed = self.state.and_then(|s| self.grammar.allowed.get(&s));
        self.scratch.clear();
        self.scratch.resize(logits.len(), f32::NEG_INFINITY);
        match allowed {
            Some(ids) => {
                for &id in ids {
                    if (id as usize) < n {
                        self.scratch[id as usize] = logits[id as usize];
                    }
                }
            }
            None => {
                let stop = self.grammar.stop_token as usize;
                if stop < n {
                    self.scratch[stop] = 0.0;
                }
            }
        }
        logits.copy_from_slice(&self.scratch);
    }
}

impl crate::runtime::LogitsProcessor for GrammarState<'_> {
    fn process(&mut self, generated: &[u32], logits: &mut [f32]) {
        self.mask(generated, logits);
    }

    /// The grammar is a pure mask: on a GPU only the allowed logits leave the device.
    fn allowed(&mut self, generated: &[u32]) -> Option<crate::runtime::Allowed<'_>> {
        Some(crate::runtime::Allowed::Only(self.allowed_ids(generated)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::vlm::format::parse_waypoints;

    fn regex_matches(re: &str, s: &str) -> bool {
        regex_automata::meta::Regex::new(&format!("^(?:{re})$"))
            .unwrap()
            .is_match(s)
    }

    #[test]
    fn integer_ranges() {
        for n in [0u64, 5, 9, 10, 19, 80, 99, 100, 123, 999] {
            let re = uint_upto(n);
            for v in 0..=1100u64 {
                assert_eq!(
                    regex_matches(&re, &v.to_string()),
                    v <= n,
                    "n={n} v={v} re={re}"
                );
            }
            assert!(!regex_matches(&re, "01"), "leading zero accepted by {re}");
        }
    }

    #[test]
    fn waypoint_regex_accepts_the_format_and_rejects_the_rest() {
        let fmt = OutputFormat {
            decimals: 2,
            x_range: [-10.0, 80.0],
            y_range: [-40.0, 40.0],
        };
        let re = waypoint_regex(&fmt);
        let ok = "[(1.00,0.00),(2.50,-0.10),(3.75,0.10),(5.00,0.25),(6.25,-1.50),(80.99,40.00)]";
        assert!(regex_matches(&re, ok));
        assert!(!regex_matches(&re, "[(1.00,0.00)]"), "too few pairs");
        assert!(
            !regex_matches(&re, &ok.replace("80.99", "81.00")),
            "x over bound"
        );
        assert!(
            !regex_matches(&re, &ok.replace("-1.50", "-41.50")),
            "y under bound"
        );
        assert!(
            !regex_matches(&re, &ok.replace("5.00", "5.0")),
            "wrong decimals"
        );
    }

    /// Skipping the tokens with a byte outside the grammar's before decoding them builds the
    /// same index as decoding every token (Qwen2-style byte-level tokenizers: a transformers
    /// fixture's and the embedded model's), and the waypoint text uses no other byte.
    #[test]
    fn the_prefilter_keeps_the_index() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let fmt = OutputFormat {
            decimals: 2,
            x_range: [-10.0, 80.0],
            y_range: [-40.0, 40.0],
        };
        for dir in ["tests/fixtures/qwen/tied", "models/default"] {
            let tok =
                tokenizers::Tokenizer::from_file(root.join(dir).join("tokenizer.json")).unwrap();
            assert!(matches!(
                tok.get_decoder(),
                Some(tokenizers::DecoderWrapper::ByteLevel(_))
            ));
            let stop = tok.token_to_id("<|im_end|>").unwrap();
            let vocab = tok.get_vocab_size(true);
            let fast = WaypointGrammar::build(&tok, &fmt, stop, vocab, true).unwrap();
            let slow = WaypointGrammar::build(&tok, &fmt, stop, vocab, false).unwrap();
            assert_eq!(fast.index.transitions(), slow.index.transitions(), "{dir}");
            assert_eq!(fast.allowed, slow.allowed, "{dir}");
            let allowed: usize = slow.allowed.values().map(Vec::len).sum();
            assert!(allowed > 20, "{dir}: {allowed} allowed transitions");
        }
        let text = "[(1.00,0.00),(-2.50,-0.10),(3.75,0.10),(5.00,0.25),(6.25,-1.50),(80.99,40.00)]";
        assert!(regex_matches(&waypoint_regex(&fmt), text));
        assert!(text.bytes().all(|b| WAYPOINT_BYTES.contains(&b)));
    }

    /// `allowed_ids` (the device form) lets through exactly the tokens `mask` keeps finite, and
    /// picking among them gives the token picked from the masked row.
    #[test]
    fn allowed_ids_match_the_mask() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied");
        let tok = tokenizers::Tokenizer::from_file(dir.join("tokenizer.json")).unwrap();
        let stop = tok.token_to_id("<|im_end|>").unwrap();
        let vocab = tok.get_vocab_size(true);
        let fmt = OutputFormat {
            decimals: 1,
            x_range: [-5.0, 40.0],
            y_range: [-20.0, 20.0],
        };
        let g = WaypointGrammar::new(&tok, &fmt, stop, vocab).unwrap();
        let mut rng = crate::runtime::generation::Rng::new(11);
        let (mut a, mut b) = (g.start(), g.start());
        let mut out: Vec<u32> = Vec::new();
        for _ in 0..120 {
            let raw: Vec<f32> = (0..vocab).map(|_| rng.next_f64() as f32).collect();
            let mut masked = raw.clone();
            a.mask(&out, &mut masked);
            let ids = b.allowed_ids(&out).to_vec();
            assert!(ids.windows(2).all(|w| w[0] < w[1]), "sorted, unique");
            let finite: Vec<u32> = (0..vocab as u32)
                .filter(|&i| masked[i as usize].is_finite())
                .collect();
            assert_eq!(finite, ids);
            let sub: Vec<f32> = ids.iter().map(|&i| raw[i as usize]).collect();
            let picked = ids[crate::runtime::generation::argmax(&sub) as usize];
            assert_eq!(picked, crate::runtime::generation::argmax(&masked));
            out.push(picked);
            if picked == stop {
                break;
            }
        }
        assert_eq!(*out.last().unwrap(), stop);
        // After the stop token: only the stop token.
        assert_eq!(b.allowed_ids(&out), &[stop]);
    }

    /// With arbitrary (seeded random) logits, constrained decoding still always yields a
    /// parseable six-point trajectory inside the bounds.
    #[test]
    fn any_logits_decode_to_a_valid_trajectory() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied");
        let tok = tokenizers::Tokenizer::from_file(dir.join("tokenizer.json")).unwrap();
        let stop = tok.token_to_id("<|im_end|>").unwrap();
        let vocab = tok.get_vocab_size(true);
        let fmt = OutputFormat {
            decimals: 2,
            x_range: [-10.0, 80.0],
            y_range: [-40.0, 40.0],
        };
        let t = std::time::Instant::now();
        let g = WaypointGrammar::new(&tok, &fmt, stop, vocab).unwrap();
        eprintln!("index: {} states in {:?}", g.num_states(), t.elapsed());
        let mut rng = crate::runtime::generation::Rng::new(7);
        for _ in 0..50 {
            let mut st = g.start();
            let mut out: Vec<u32> = Vec::new();
            for _ in 0..200 {
                let mut logits: Vec<f32> = (0..vocab).map(|_| rng.next_f64() as f32).collect();
                st.mask(&out, &mut logits);
                let next = crate::runtime::generation::argmax(&logits);
                out.push(next);
                if next == stop {
                    break;
                }
            }
            assert_eq!(*out.last().unwrap(), stop, "did not finish");
            let text = tok.decode(&out[..out.len() - 1], false).unwrap();
            let traj = parse_waypoints(&text).unwrap_or_else(|e| panic!("{text:?}: {e}"));
            for w in traj {
                assert!(
                    (-11.0..81.0).contains(&w.x) && (-41.0..41.0).contains(&w.y),
                    "{text}"
                );
            }
        }
    }
}
