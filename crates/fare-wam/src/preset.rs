//! Model presets with deterministic random weights, and checkpoint writing in the reference
//! folder layout (`transformer/config.json` + `transformer/diffusion_pytorch_model.safetensors`).
//!
//! - `tiny`: about the parity fixture's size, for tests (2 heads × 24, 2 layers).
//! - `small`: the embedded default. RoboTwin layout (3 cameras on a 24×20 latent canvas),
//!   chunk of 2 latent frames × 16 actions, 25 video / 50 action steps, guidance 5, width 256 =
//!   2 heads × head dim 128 (the real head dim, so the real RoPE split 44/42/42 is exercised),
//!   4 layers, FFN 1024, text_dim 256.
//! - `bench`: the size `training/train.py` trains on this machine: T-shape canvas
//!   96x64 pixels (latent 6x4), chunk of 2 latent frames x 16 actions, width 144 = 3 heads x 48
//!   (RoPE split 16/16/16), 4 layers, FFN 576, text_dim 64 (8 tokens), 8 video / 10 action steps,
//!   no guidance (one instruction), a cache of 24 chunks. Its random weights are for tests; the
//!   trained weights come as a checkpoint folder (`training/README.md`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{Dtype, RunConfig, WanConfig, MODEL_CLASS_NAME};
use crate::error::{Result, WamError};
use crate::model::{Backend, Transformer};
use crate::weights::TensorSource;

/// File name of the transformer weights in a diffusers folder.
pub const WEIGHTS_FILE: &str = "diffusion_pytorch_model.safetensors";

/// A named model size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Test size (about the parity fixture's).
    Tiny,
    /// The embedded default: real chunk layout, small width.
    Small,
    /// The size the bench model is trained at (`training/train.py`).
    Bench,
    /// The released LingBot-VA's sizes (docs/design/spec.md §2: 30 layers, width 3072, FFN
    /// 14336, text 4096 x 512) with random weights: about 5.3 B parameters, 21 GB in f32. For
    /// timing on a GPU (`fare bench --preset full --device cuda:0 --model-only`,
    /// scripts/gpu-check.sh); the server has no encoders of this size and refuses it as a preset.
    Full,
}

impl std::str::FromStr for Preset {
    type Err = WamError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "small" => Ok(Preset::Small),
            "bench" => Ok(Preset::Bench),
            "full" => Ok(Preset::Full),
            other => Err(WamError::invalid(
                "preset",
                format!("unknown preset `{other}` (expected tiny, small, bench or full)"),
            )),
        }
    }
}

impl Preset {
    /// The preset's model config.
    pub fn config(self) -> WanConfig {
        let (heads, head_dim, text_dim, freq_dim, ffn, layers) = match self {
            Preset::Tiny => (2, 24, 32, 32, 96, 2),
            Preset::Small => (2, 128, 256, 256, 1024, 4),
            Preset::Bench => (3, 48, 64, 64, 576, 4),
            Preset::Full => (24, 128, 4096, 256, 14336, 30),
        };
        WanConfig {
            patch_size: [1, 2, 2],
            num_attention_heads: heads,
            attention_head_dim: head_dim,
            in_channels: 48,
            out_channels: 48,
            action_dim: 30,
            text_dim,
            freq_dim,
            ffn_dim: ffn,
            num_layers: layers,
            cross_attn_norm: true,
            eps: 1e-6,
            rope_max_seq_len: 1024,
            pos_embed_seq_len: None,
            attn_mode: "torch".into(),
            class_name: Some(MODEL_CLASS_NAME.into()),
        }
    }

    /// The preset's run config.
    pub fn run_config(self) -> RunConfig {
        match self {
            Preset::Tiny => RunConfig {
                lat_h: 6,
                lat_w: 4,
                frame_chunk_size: 2,
                action_per_frame: 4,
                video_steps: 4,
                action_steps: 5,
                attn_window: 20,
                text_len: 8,
                ..RunConfig::default()
            },
            Preset::Small => RunConfig {
                text_len: 64,
                ..RunConfig::default()
            },
            Preset::Full => RunConfig::default(),
            Preset::Bench => RunConfig {
                lat_h: 6,
                lat_w: 4,
                frame_chunk_size: 2,
                action_per_frame: 16,
                video_steps: 8,
                action_steps: 10,
                guidance: 1.0,
                action_guidance: 1.0,
                attn_window: 48,
                text_len: 8,
                ..RunConfig::default()
            },
        }
    }

    /// Text embedding length the preset is meant to be fed (the real model uses 512).
    pub fn text_len(self) -> usize {
        self.run_config().text_len
    }
}

/// Builds the preset's transformer from its seed, in memory.
pub fn preset_transformer(preset: Preset, seed: u64, device: &Device) -> Result<Transformer> {
    preset_transformer_with(preset, seed, device, Backend::default_for(device))
}

/// [`preset_transformer`] for a chosen backend.
pub fn preset_transformer_with(
    preset: Preset,
    seed: u64,
    device: &Device,
    backend: Backend,
) -> Result<Transformer> {
    preset_transformer_as(preset, seed, device, backend, Dtype::F32)
}

/// [`preset_transformer_with`] with the linear layers' weights in `dtype` (the f32 weights of
/// the seed, rounded).
pub fn preset_transformer_as(
    preset: Preset,
    seed: u64,
    device: &Device,
    backend: Backend,
    dtype: Dtype,
) -> Result<Transformer> {
    let src = TensorSource::random(seed);
    Transformer::load_as(&preset.config(), &src, device, backend, dtype)
}

/// The preset's tensors by reference name, as the checkpoint writer stores them. Besides what
/// the forward pass reads, this includes `condition_embedder_action.text_embedder.*` (the
/// reference module is a deep copy of `condition_embedder`, so the released checkpoint has it
/// although only `condition_embedder.text_embedder` is used): a copy, so reference loaders find
/// every tensor they expect.
pub fn preset_tensors(preset: Preset, seed: u64) -> Result<HashMap<String, Tensor>> {
    let src = TensorSource::random(seed);
    // only to record the tensors: candle's backend holds them as they are, nothing is packed
    Transformer::load_with(&preset.config(), &src, &Device::Cpu, Backend::Candle)?;
    let mut map: HashMap<String, Tensor> = src.take_recorded().into_iter().collect();
    let copies: Vec<(String, Tensor)> = map
        .iter()
        .filter(|(k, _)| k.starts_with("condition_embedder.text_embedder."))
        .map(|(k, v)| {
            (
                k.replacen("condition_embedder.", "condition_embedder_action.", 1),
                v.clone(),
            )
        })
        .collect();
    map.extend(copies);
    Ok(map)
}

/// Writes `dir/transformer/config.json` and the weights for a preset.
pub fn write_preset_checkpoint(preset: Preset, seed: u64, dir: &Path) -> Result<()> {
    let tdir = dir.join("transformer");
    std::fs::create_dir_all(&tdir)?;
    let cfg = preset.config();
    let json = serde_json::to_string_pretty(&cfg).map_err(|e| WamError::Checkpoint {
        path: tdir.display().to_string(),
        message: e.to_string(),
    })?;
    std::fs::write(tdir.join("config.json"), json)?;
    let tensors = preset_tensors(preset, seed)?;
    candle_core::safetensors::save(&tensors, tdir.join(WEIGHTS_FILE))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_preset_has_the_trained_layout() {
        let (cfg, run) = (Preset::Bench.config(), Preset::Bench.run_config());
        cfg.validate("bench").unwrap();
        run.validate(&cfg).unwrap();
        assert_eq!("bench".parse::<Preset>().unwrap(), Preset::Bench);
        assert_eq!((cfg.dim(), cfg.num_layers, cfg.text_dim), (144, 4, 64));
        let split = cfg.rope_split();
        assert_eq!((split.f, split.h, split.w), (16, 16, 16));
        // 2 latent frames of 3x2 tokens, and 2 x 16 actions.
        assert_eq!(run.video_tokens_per_chunk(&cfg), 12);
        assert_eq!(run.action_tokens_per_chunk(), 32);
        assert_eq!(run.cache_capacity_tokens(&cfg), 24 * 44);
        assert_eq!(run.cache_rows(), 1);
    }

    #[test]
    fn full_preset_has_the_released_sizes() {
        let (cfg, run) = (Preset::Full.config(), Preset::Full.run_config());
        cfg.validate("full").unwrap();
        run.validate(&cfg).unwrap();
        assert_eq!("full".parse::<Preset>().unwrap(), Preset::Full);
        // docs/design/spec.md §2: 30 layers, 24 heads x 128, FFN 14336, text 4096 x 512, freq 256.
        assert_eq!(
            (
                cfg.dim(),
                cfg.num_layers,
                cfg.ffn_dim,
                cfg.text_dim,
                cfg.freq_dim
            ),
            (3072, 30, 14336, 4096, 256)
        );
        assert_eq!(Preset::Full.text_len(), 512);
        // The RoboTwin chunk layout: 24x20 latents, 2 frames, 2 x 16 actions.
        assert_eq!(run.video_tokens_per_chunk(&cfg), 240);
        assert_eq!(run.action_tokens_per_chunk(), 32);
    }
}
