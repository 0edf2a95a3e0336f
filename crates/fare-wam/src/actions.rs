//! Action chunks in robot units, and the mapping to and from the model's normalised,
//! canonical-channel action tensor.
//!
//! The model works on `action_dim` (30) canonical channels, quantile-normalised
//! `(x − q01) / (q99 − q01 + 1e-6) · 2 − 1`, with unused channels zeroed. The robot sends and
//! receives only its used channels (`used_action_channel_ids`, in its own order), time-major.
//! The arithmetic is f32 in the reference's order, so round trips match it bit for bit.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::error::{Result, WamError};

/// Added to the quantile range before dividing, as the reference does.
pub const QUANTILE_EPS: f32 = 1e-6;

/// A time-major action chunk in robot units: `data[step * channels + channel]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// The values, `steps × channels`, time-major.
    pub data: Vec<f32>,
    /// Time steps (actions) in the chunk.
    pub steps: usize,
    /// Channels per step (the robot's used channels).
    pub channels: usize,
}

impl ActionChunk {
    /// Builds a chunk, checking that `data` has `steps × channels` finite values.
    pub fn new(data: Vec<f32>, steps: usize, channels: usize) -> Result<Self> {
        if data.len() != steps * channels {
            return Err(WamError::invalid(
                "actions",
                format!(
                    "shape [{steps}, {channels}] needs {} values, got {}",
                    steps * channels,
                    data.len()
                ),
            ));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(WamError::invalid(
                format!("actions[{}][{}]", i / channels.max(1), i % channels.max(1)),
                "must be finite",
            ));
        }
        Ok(ActionChunk {
            data,
            steps,
            channels,
        })
    }

    /// Value of `channel` at `step`.
    pub fn get(&self, step: usize, channel: usize) -> f32 {
        self.data[step * self.channels + channel]
    }

    /// Converts a channel-major `[channels, frames, per_frame]` array (the reference's layout)
    /// into a time-major chunk.
    pub fn from_channel_major(cfa: &[f32], channels: usize, steps: usize) -> Self {
        let mut data = vec![0.0; channels * steps];
        for c in 0..channels {
            for s in 0..steps {
                data[s * channels + c] = cfa[c * steps + s];
            }
        }
        ActionChunk {
            data,
            steps,
            channels,
        }
    }

    /// The reference's channel-major layout `[channels, steps]` (= `[C, F, A]` flattened).
    pub fn to_channel_major(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.data.len()];
        for s in 0..self.steps {
            for c in 0..self.channels {
                out[c * self.steps + s] = self.data[s * self.channels + c];
            }
        }
        out
    }
}

/// Quantile normalisation and the used-channel map of one run config.
#[derive(Debug, Clone)]
pub struct ActionCodec {
    action_dim: usize,
    used: Vec<usize>,
    q01: Vec<f32>,
    q99: Vec<f32>,
    mask: Vec<bool>,
}

impl ActionCodec {
    /// Builds the codec (the run config must already be validated).
    pub fn new(run: &RunConfig, action_dim: usize) -> Self {
        let mut mask = vec![false; action_dim];
        for &c in &run.used_action_channel_ids {
            mask[c] = true;
        }
        ActionCodec {
            action_dim,
            used: run.used_action_channel_ids.clone(),
            q01: run.norm_q01.clone(),
            q99: run.norm_q99.clone(),
            mask,
        }
    }

    /// The robot's channel count.
    pub fn channels(&self) -> usize {
        self.used.len()
    }

    /// Whether canonical channel `c` is used.
    pub fn is_used(&self, c: usize) -> bool {
        self.mask[c]
    }

    /// Normalises a robot chunk of `frames × per_frame` steps into the model's input tensor
    /// `[1, action_dim, frames, per_frame, 1]` (unused channels zero).
    pub fn normalize(
        &self,
        chunk: &ActionChunk,
        frames: usize,
        per_frame: usize,
        device: &Device,
    ) -> Result<Tensor> {
        if chunk.channels != self.used.len() {
            return Err(WamError::invalid(
                "executed_actions.shape[1]",
                format!(
                    "expected {} channels (used_action_channel_ids), got {}",
                    self.used.len(),
                    chunk.channels
                ),
            ));
        }
        if chunk.steps != frames * per_frame {
            return Err(WamError::invalid(
                "executed_actions.shape[0]",
                format!(
                    "expected {} steps ({frames} latent frames × {per_frame}), got {}",
                    frames * per_frame,
                    chunk.steps
                ),
            ));
        }
        let steps = chunk.steps;
        let mut out = vec![0f32; self.action_dim * steps];
        for (i, &c) in self.used.iter().enumerate() {
            let range = self.q99[c] - self.q01[c] + QUANTILE_EPS;
            for s in 0..steps {
                let x = chunk.data[s * chunk.channels + i];
                out[c * steps + s] = (x - self.q01[c]) / range * 2.0 - 1.0;
            }
        }
        Ok(Tensor::from_vec(
            out,
            (1, self.action_dim, frames, per_frame, 1),
            device,
        )?)
    }

    /// De-normalises the model's action tensor `[1, action_dim, F, A, 1]` into a robot chunk.
    pub fn denormalize(&self, t: &Tensor) -> Result<ActionChunk> {
        let dims = t.dims();
        if dims.len() != 5 || dims[0] != 1 || dims[1] != self.action_dim || dims[4] != 1 {
            return Err(WamError::invalid(
                "actions",
                format!("expected [1, {}, F, A, 1], got {dims:?}", self.action_dim),
            ));
        }
        let steps = dims[2] * dims[3];
        let flat: Vec<f32> = t.flatten_all()?.to_vec1()?;
        let mut data = vec![0f32; steps * self.used.len()];
        for (i, &c) in self.used.iter().enumerate() {
            let range = self.q99[c] - self.q01[c] + QUANTILE_EPS;
            for s in 0..steps {
                let a = flat[c * steps + s];
                data[s * self.used.len() + i] = (a + 1.0) / 2.0 * range + self.q01[c];
            }
        }
        Ok(ActionChunk {
            data,
            steps,
            channels: self.used.len(),
        })
    }

    /// A `[1, action_dim, 1, 1, 1]` mask with 1 on used channels, to zero the others.
    pub fn mask_tensor(&self, device: &Device) -> Result<Tensor> {
        let m: Vec<f32> = self
            .mask
            .iter()
            .map(|&u| if u { 1.0 } else { 0.0 })
            .collect();
        Ok(Tensor::from_vec(m, (1, self.action_dim, 1, 1, 1), device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_through_the_model_layout() {
        let run = RunConfig::default();
        let codec = ActionCodec::new(&run, 30);
        let data: Vec<f32> = (0..32 * 16)
            .map(|i| ((i % 17) as f32) * 0.01 - 0.05)
            .collect();
        let chunk = ActionChunk::new(data, 32, 16).unwrap();
        let t = codec.normalize(&chunk, 2, 16, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 30, 2, 16, 1]);
        // unused canonical channels are zero
        let flat: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        assert!(flat[14 * 32..28 * 32].iter().all(|&v| v == 0.0));
        let back = codec.denormalize(&t).unwrap();
        for (a, b) in back.data.iter().zip(&chunk.data) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn layout_conversions_are_inverse() {
        let cfa: Vec<f32> = (0..3 * 8).map(|i| i as f32).collect();
        let c = ActionChunk::from_channel_major(&cfa, 3, 8);
        assert_eq!(c.get(2, 1), cfa[8 + 2]);
        assert_eq!(c.to_channel_major(), cfa);
    }

    #[test]
    fn bad_shapes_are_named() {
        assert!(ActionChunk::new(vec![0.0; 5], 2, 3).is_err());
        let e = ActionChunk::new(vec![0.0, f32::NAN], 1, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("actions[0][1]"), "{e}");
        let codec = ActionCodec::new(&RunConfig::default(), 30);
        let chunk = ActionChunk::new(vec![0.0; 32 * 15], 32, 15).unwrap();
        let e = codec
            .normalize(&chunk, 2, 16, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("shape[1]"), "{e}");
    }
}
