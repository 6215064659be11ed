//! The crate's one error type: domain errors, free of any transport.
//!
//! Every failure a request can meet is a variant here; the server maps them to gRPC status
//! codes in one place ([`crate::server::status`]).

/// Errors a request can end with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request is malformed; `field` is the proto path of the offending field
    /// (e.g. `bev.shape[2]`, `map_elements[3].points`).
    #[error("invalid argument `{field}`: {reason}")]
    InvalidArgument { field: String, reason: String },
    /// Over a configured limit or the queue is full; retry later or elsewhere.
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// Not ready yet or shutting down.
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The request's deadline passed or cannot be met.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// The planner or model failed for a reason that is not the request's fault.
    #[error("planner failed: {0}")]
    Planner(String),
    /// A model, tokenizer, chat template, dataset or configuration file is unusable. Found at
    /// load time (the CLI reports it), or a server-side fault at request time: never the
    /// client's fault, so never INVALID_ARGUMENT.
    #[error("{what}: {reason}")]
    Config { what: String, reason: String },
    /// Reading or writing a file failed (CLI, model and dataset loading).
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
    /// Anything else that is a bug or an environment problem.
    #[error("internal error: {0}")]
    Internal(String),
}

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`Error::Config`].
    pub fn config(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config {
            what: what.into(),
            reason: reason.into(),
        }
    }

    /// Wraps an I/O error with what was being done.
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            context: context.into(),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_argument_names_the_field() {
        let e = Error::invalid("bev.shape[1]", "must be > 0");
        assert!(e.to_string().contains("bev.shape[1]"), "{e}");
    }
}
