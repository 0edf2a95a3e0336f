//! Conversions between wire messages (`crate::v1`) and domain types (`crate::domain`).
//!
//! Wire -> domain validates everything and names the offending field in the error; it never
//! panics on any input. Domain -> wire is infallible.
//!
//! # Layout
//! - `images`: one JPEG, PNG or raw RGB8 view decoded and checked against its camera, under
//!   decoder limits that refuse decompression bombs; a decoded image back to raw RGB8.
//! - `observation`: keyframes, action chunks (executed actions, robot state) and whole
//!   observations from the wire; a keyframe back to the wire.
//! - `session`: a CreateSession request, hypotheses and FaRe overrides, both ways.
//! - `record`: the step output (actions, decision record, timing) to the wire.
//!
//! Every public item is re-exported here, so each is reached as `convert::<name>`.

use crate::domain::FieldError;

mod images;
mod observation;
mod record;
mod session;
#[cfg(test)]
mod tests;

pub use images::{
    decode_alloc_limit, decode_image, decode_view, rgb8_to_proto, DECODE_ALLOC_PER_RGB8_BYTE,
    DECODE_ALLOC_SLACK_BYTES, MAX_RESIZED_VIEW_SIDE,
};
pub use observation::{
    actions_from_proto, keyframe_from_proto, keyframe_from_proto_sized, keyframe_to_proto,
    observation_from_proto,
};
pub use session::{
    fare_from_proto, fare_to_proto, hypothesis_from_proto, hypothesis_to_proto, session_from_proto,
    MAX_INSTRUCTION_BYTES,
};

type Result<T> = std::result::Result<T, FieldError>;
