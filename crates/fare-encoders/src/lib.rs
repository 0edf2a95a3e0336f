//! Observation codec (Wan2.2 VAE, streaming) and text encoder (umT5 / precomputed) in candle.
//!
//! # Layout
//! - [`error`]: the crate's typed error.
//! - [`weights`]: named-tensor sources (safetensors files or in-memory presets).
//! - [`vae`]: the Wan2.2 VAE: config, layers, streaming encoder and decoder.
//! - [`observation`]: camera layouts, resizing, and the [`ObservationEncoder`] trait the server calls.
mod config_util;
pub mod error;
pub mod observation;
pub mod vae;
pub mod weights;

pub use error::{EncoderError, Result};
pub use observation::{
    CameraLayout, CameraSpec, DecodeSeed, ObsStreamState, ObservationEncoder, VaeObservationEncoder,
};
