//! Generated protobuf / gRPC types for `bevvlm.v1` (see `proto/bevvlm/v1/*.proto`).

#![allow(clippy::all, missing_docs)]

tonic::include_proto!("bevvlm.v1");

/// Encoded `FileDescriptorSet` of the API, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("bevvlm_descriptor");

/// HTTP/2 flow-control windows (bytes). A Plan request is megabytes; with HTTP/2's default
/// 64 KiB windows every one of them needs dozens of window updates, one round trip each, and
/// all calls on a connection share one window, so a large body holds up small calls (and
/// rejections) behind it. The server and the clients in this crate use these values.
pub const STREAM_WINDOW: u32 = 8 << 20;
pub const CONNECTION_WINDOW: u32 = 32 << 20;

/// Upper-snake gRPC code names, as in the gRPC spec.
pub fn code_name(c: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match c {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}
