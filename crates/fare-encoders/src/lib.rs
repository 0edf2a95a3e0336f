//! Observation codec (Wan2.2 VAE, streaming) and text encoder (umT5 / precomputed) in candle.
//!
//! The server turns camera keyframes into the world model's latents with an
//! [`ObservationEncoder`] (streaming: the causal VAE's feature cache lives in an
//! [`ObsStreamState`] the caller keeps, clones at chunk boundaries and rolls back for Prefix
//! recovery), decodes imagined latents back to per-view images for verification, and turns
//! instructions into text conditioning with a [`TextEncoder`]. Both load the reference
//! checkpoint folders unchanged (`vae/`, `text_encoder/`, `tokenizer/`) and exist as
//! random-weight presets of the same architecture ([`presets`]).
//!
//! # Layout
//! - [`error`]: the crate's typed error.
//! - [`weights`]: named-tensor sources (safetensors files or in-memory presets).
//! - [`vae`]: the Wan2.2 VAE: config, layers, streaming encoder and decoder.
//! - [`text`]: the [`TextEncoder`] trait: umT5 (+ tokenizer), precomputed embeddings, LRU cache.
//! - [`presets`]: `tiny` / `small` random-weight checkpoints, in memory or written to disk.
//! - [`observation`]: camera layouts, resizing, and the [`ObservationEncoder`] trait the server calls.
mod config_util;
pub mod error;
pub mod observation;
pub mod presets;
pub mod text;
pub mod vae;
pub mod weights;

pub use error::{EncoderError, Result};
pub use observation::{
    CameraLayout, CameraSpec, DecodeSeed, ObsStreamState, ObservationEncoder, VaeObservationEncoder,
};
pub use presets::Preset;
pub use text::{CachedTextEncoder, PrecomputedTextEncoder, TextEncoder, Umt5TextEncoder};
