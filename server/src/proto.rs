//! The generated gRPC types of `proto/nursebot/v1/` (package `nursebot.v1`) and the descriptor set
//! the reflection service serves.

#![allow(missing_docs, clippy::all)]

tonic::include_proto!("nursebot.v1");

/// The encoded `FileDescriptorSet` of the API, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/nursebot_descriptor.bin"));
