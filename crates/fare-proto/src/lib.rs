//! The fare.v1 gRPC contract for Rust: generated messages and tonic client/server code
//! (from `proto/fare/v1/fare.proto`, compiled by protox at build time, no `protoc` needed),
//! the encoded file descriptor set for server reflection, and validated domain types with
//! conversions that name the offending field on bad input.
//!
//! # Layout
//! - [`v1`]: generated prost messages, `world_action_service_client` and
//!   `world_action_service_server`.
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors (with comments) for reflection.
//! - [`domain`]: validated types the server works with (decoded images, action chunks,
//!   FaRe overrides, decision records, timing).
//! - [`convert`]: wire -> domain validation and domain -> wire conversion.
//! - [`overrides`]: per-session FaRe overrides by key name (demo flags, websocket reset).

pub mod convert;
pub mod domain;
pub mod overrides;

/// Generated code of package `fare.v1`.
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("fare.v1");
}

/// The encoded `FileDescriptorSet` of `fare/v1/fare.proto`, for tonic-reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/fare_v1_descriptor.bin"));

/// Full name of the service, as reflection and health report it.
pub const SERVICE_NAME: &str = "fare.v1.WorldActionService";
