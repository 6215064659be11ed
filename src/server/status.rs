//! Domain errors to gRPC statuses: the only place that decides which code a client sees.

use crate::error::Error;

/// The gRPC code an error is answered with. Only [`Error::InvalidArgument`] (built by
/// [`crate::api`] alone) blames the request; a server-side fault (a model, tokenizer or
/// template problem) is INTERNAL.
pub fn grpc_code(e: &Error) -> tonic::Code {
    match e {
        Error::InvalidArgument { .. } => tonic::Code::InvalidArgument,
        Error::ResourceExhausted(_) => tonic::Code::ResourceExhausted,
        Error::Unavailable(_) => tonic::Code::Unavailable,
        Error::DeadlineExceeded(_) => tonic::Code::DeadlineExceeded,
        Error::Planner(_) | Error::Config { .. } | Error::Internal(_) | Error::Io { .. } => {
            tonic::Code::Internal
        }
    }
}

impl From<Error> for tonic::Status {
    fn from(e: Error) -> Self {
        tonic::Status::new(grpc_code(&e), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_argument_names_the_field() {
        let s: tonic::Status = Error::invalid("bev.shape[1]", "must be > 0").into();
        assert_eq!(s.code(), tonic::Code::InvalidArgument);
        assert!(s.message().contains("bev.shape[1]"), "{}", s.message());
    }

    #[test]
    fn server_side_faults_are_internal() {
        for e in [
            Error::config("chat_template", "does not compile"),
            Error::Planner("model failed".into()),
            Error::Internal("bug".into()),
        ] {
            assert_eq!(grpc_code(&e), tonic::Code::Internal, "{e}");
        }
    }
}
