//! 3D rotary position embedding (interleaved pairs), as the reference computes it.
//!
//! The head dimension d is split into f = d − 2·(d/3) frame dims and h = w = d/3 height and
//! width dims. Each part rotates adjacent pairs (x₀, x₁) as a complex number by
//! `pos_axis · base_axis[j]`, with `base[j] = 1 / 10000^(2j / part)` computed in f64. The
//! reference casts the angles to f32 before `torch.polar`, so cos and sin are those of the f32
//! angle; we do the same (and evaluate them in f64 before rounding, which is what a correctly
//! rounded f32 cos gives). Positions are per token and may be fractional (action tokens sit
//! between video frames) or −1 (action tokens have no spatial position).

use candle_core::{Device, Tensor};

use crate::config::RopeSplit;
use crate::error::Result;

/// RoPE base of every axis.
pub const ROPE_THETA: f64 = 10000.0;

/// Per-token cos/sin tables, `[tokens, d/2]` each, f32.
#[derive(Debug, Clone)]
pub struct RopeTable {
    /// cos of every (token, pair) angle.
    pub cos: Tensor,
    /// sin of every (token, pair) angle.
    pub sin: Tensor,
    /// The same values on the host, for the CPU kernels.
    pub cos_host: Vec<f32>,
    /// The same values on the host, for the CPU kernels.
    pub sin_host: Vec<f32>,
}

fn axis_bases(dim: usize) -> Vec<f64> {
    (0..dim / 2)
        .map(|j| 1.0 / ROPE_THETA.powf((2 * j) as f64 / dim as f64))
        .collect()
}

impl RopeTable {
    /// Builds the tables for `positions` (frame, height, width per token).
    pub fn new(split: RopeSplit, positions: &[[f64; 3]], device: &Device) -> Result<Self> {
        let bases = [
            axis_bases(split.f),
            axis_bases(split.h),
            axis_bases(split.w),
        ];
        let half = (split.f + split.h + split.w) / 2;
        let mut cos = Vec::with_capacity(positions.len() * half);
        let mut sin = Vec::with_capacity(positions.len() * half);
        for pos in positions {
            for (axis, base) in bases.iter().enumerate() {
                for b in base {
                    let angle = (pos[axis] * b) as f32 as f64;
                    cos.push(angle.cos() as f32);
                    sin.push(angle.sin() as f32);
                }
            }
        }
        let n = positions.len();
        Ok(RopeTable {
            cos: Tensor::from_slice(&cos, (n, half), device)?,
            sin: Tensor::from_slice(&sin, (n, half), device)?,
            cos_host: cos,
            sin_host: sin,
        })
    }
}

/// Positions of the video tokens of `frames` latent frames starting at `frame_start`:
/// (frame_start + f, i, j) over the patch grid, frame-major as the tokens are laid out.
pub fn video_positions(
    frames: usize,
    grid_h: usize,
    grid_w: usize,
    frame_start: usize,
) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(frames * grid_h * grid_w);
    for f in 0..frames {
        for i in 0..grid_h {
            for j in 0..grid_w {
                out.push([(frame_start + f) as f64, i as f64, j as f64]);
            }
        }
    }
    out
}

/// Positions of the action tokens: action k = 1..A of latent frame f sits at
/// (frame_start + f + k/(A+1), −1, −1).
pub fn action_positions(frames: usize, per_frame: usize, frame_start: usize) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(frames * per_frame);
    for f in 0..frames {
        for k in 1..=per_frame {
            let t = (frame_start + f) as f64 + k as f64 / (per_frame + 1) as f64;
            out.push([t, -1.0, -1.0]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_follow_the_reference_layout() {
        let v = video_positions(2, 3, 2, 4);
        assert_eq!(v.len(), 12);
        assert_eq!(v[0], [4.0, 0.0, 0.0]);
        assert_eq!(v[1], [4.0, 0.0, 1.0]);
        assert_eq!(v[6], [5.0, 0.0, 0.0]);
        let a = action_positions(2, 4, 2);
        assert_eq!(a.len(), 8);
        assert!((a[0][0] - 2.2).abs() < 1e-12);
        assert!((a[7][0] - 3.8).abs() < 1e-12);
        assert_eq!(a[3][1], -1.0);
    }

    #[test]
    fn table_matches_the_formula() {
        let split = RopeSplit { f: 8, h: 8, w: 8 };
        let t = RopeTable::new(split, &[[2.0, 1.0, -1.0]], &Device::Cpu).unwrap();
        assert_eq!(t.cos_host.len(), 12);
        // pair 1 of the frame axis: angle 2 * 10000^(-2/8)
        let a = 2.0 * 10000f64.powf(-0.25);
        assert!((t.cos_host[1] as f64 - a.cos()).abs() < 1e-6);
        // first pair of the width axis: angle -1 * 1
        assert!((t.sin_host[8] as f64 - (-1f64).sin()).abs() < 1e-7);
    }
}
