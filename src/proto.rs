//! Generated protobuf / gRPC types for `bevvlm.v1` (see `proto/bevvlm/v1/*.proto`).

#![allow(clippy::all, missing_docs)]

tonic::include_proto!("bevvlm.v1");

/// Encoded `FileDescriptorSet` of the API, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("bevvlm_descriptor");
