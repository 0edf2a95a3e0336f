//! Seeded Gaussian noise for the samplers.
//!
//! Every generation draws from its own [`NoiseRng`], seeded by [`chunk_seed`]: a stable hash
//! of the session's seed, the chunk index and a stream id (the server gives each hypothesis
//! kind its own id when hypotheses do not share noise). A chunk draws its video noise, then
//! its action noise ([`crate::WorldActionModel::sample_noise`]). So an output depends only
//! on the session seed, the chunk index, the stream and the inputs: not on other sessions,
//! on the order hypotheses run in, on thread counts or on timing, and committing a candidate
//! equals regenerating it. ChaCha8 and SplitMix64 are portable, so the noise is the same on
//! every machine and release.

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::Result;

/// One generation's noise stream.
#[derive(Debug, Clone)]
pub struct NoiseRng(ChaCha8Rng);

/// A stable 64-bit mix (SplitMix64's finaliser): the same on every machine and release.
const fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of one chunk's noise: a stable hash of the session seed, the chunk index and a
/// stream id. Same inputs, same noise, whatever runs around it.
pub const fn chunk_seed(session_seed: u64, chunk_index: u64, stream: u64) -> u64 {
    splitmix64(splitmix64(splitmix64(session_seed) ^ chunk_index) ^ stream)
}

impl NoiseRng {
    /// A stream seeded from `seed`.
    pub fn new(seed: u64) -> Self {
        NoiseRng(ChaCha8Rng::seed_from_u64(seed))
    }

    /// The stream of one chunk's generation ([`chunk_seed`]).
    pub fn for_chunk(session_seed: u64, chunk_index: u64, stream: u64) -> Self {
        Self::new(chunk_seed(session_seed, chunk_index, stream))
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

    #[test]
    fn chunk_seeds_are_pinned_and_distinct() {
        // Pinned values (computed apart, in Python): recorded seeds and traces depend on them, so the hash must never
        // change between releases.
        assert_eq!(chunk_seed(0, 0, 1), 0x2f32_a784_96c6_7c60);
        assert_eq!(chunk_seed(7, 3, 2), 0x0947_3a69_3c47_3a79);
        let all = [
            chunk_seed(7, 3, 1),
            chunk_seed(7, 3, 2),
            chunk_seed(7, 3, 3),
            chunk_seed(7, 4, 1),
            chunk_seed(8, 3, 1),
        ];
        for i in 0..all.len() {
            for j in 0..i {
                assert_ne!(all[i], all[j]);
            }
        }
        // The stream is the seed's.
        let a = NoiseRng::for_chunk(7, 3, 1).normal(4);
        assert_eq!(a, NoiseRng::new(chunk_seed(7, 3, 1)).normal(4));
        assert_ne!(a, NoiseRng::for_chunk(7, 3, 2).normal(4));
    }
}
