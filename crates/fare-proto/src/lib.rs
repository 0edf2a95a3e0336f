//! Generated fare.v1 gRPC code and conversions to domain types (issue 6).
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
