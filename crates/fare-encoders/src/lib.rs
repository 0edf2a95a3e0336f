//! Observation codec (Wan2.2 VAE, streaming) and text encoder (umT5 / precomputed) in candle (issue 3).
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
