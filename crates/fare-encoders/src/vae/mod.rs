//! The Wan2.2 VAE (diffusers `AutoencoderKLWan`, residual variant) in candle.

pub mod config;
pub mod direct;
pub mod layers;
pub mod model;

pub use config::VaeConfig;
pub use layers::{conv_impl, set_conv_impl, ConvImpl};
pub use model::{VaeStreamState, WanVae};
