//! Seeded Gaussian noise for the samplers.
//!
//! Each session owns a [`NoiseRng`] seeded from its seed; every chunk draws its video noise
//! and then its action noise from it, so a session's outputs depend only on its seed and inputs
//! (not on other sessions, thread counts or timing). ChaCha8 is portable, so the stream is the
//! same on every machine.

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::Result;

/// A session's noise stream.
#[derive(Debug, Clone)]
pub struct NoiseRng(ChaCha8Rng);

impl NoiseRng {
    /// A stream seeded from `seed`.
    pub fn new(seed: u64) -> Self {
        NoiseRng(ChaCha8Rng::seed_from_u64(seed))
    }

    /// `n` standard-normal f32 samples.
    pub fn normal(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| StandardNormal.sample(&mut self.0)).collect()
    }

    /// A standard-normal tensor of `shape`.
    pub fn tensor(&mut self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n = shape.iter().product();
        Ok(Tensor::from_vec(self.normal(n), shape, device)?)
    }
}

/// The initial noise of one chunk.
#[derive(Debug, Clone)]
pub struct ChunkNoise {
    /// `[1, in_channels, frame_chunk_size, lat_h, lat_w]`.
    pub video: Tensor,
    /// `[1, action_dim, frame_chunk_size, action_per_frame, 1]`.
    pub action: Tensor,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream() {
        let a = NoiseRng::new(7).normal(100);
        let b = NoiseRng::new(7).normal(100);
        let c = NoiseRng::new(8).normal(100);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mean: f32 = a.iter().sum::<f32>() / 100.0;
        assert!(mean.abs() < 0.4);
    }
}
