//! The Wan2.2 VAE (diffusers `AutoencoderKLWan`, residual variant) in candle.

pub mod config;
pub mod layers;
pub mod model;

pub use config::VaeConfig;
pub use model::{VaeStreamState, WanVae};
