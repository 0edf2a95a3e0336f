//! Random-weight presets of the real architectures, deterministic from a seed: generated in
//! memory (the server's embedded default) or written in the reference folder layout
//! (`vae/`, `text_encoder/`, `tokenizer/`), which then loads through the ordinary loaders.
//!
//! | preset | VAE (enc/dec base, res blocks) | camera layout | umT5 (width, layers, heads x d_kv, ff) | text_len |
//! |---|---|---|---|---|
//! | `tiny` | 4 / 4, 1 | T-shape 64x64 (+2x 32x32), latent 6x4 | 32, 2, 4x8, 64 | 8 |
//! | `small` | 4 / 4, 2 | RoboTwin 256x320 (+2x 128x160), latent 24x20 | 256, 2, 4x64, 512 | 64 |
//! | `bench` | 8 / 12, 1 | T-shape 64x64 (+2x 32x32), latent 6x4 | 64, 2, 4x16, 128 | 8 |
//!
//! Both keep z_dim 48, patch 2, dim_mult [1,2,4,4], temporal downsampling [false,true,true]
//! (16x spatial, 4x temporal), so the model sees exactly the real latent geometry. `small`
//! uses the narrowest widths the architecture allows cheaply (4): at RoboTwin resolution
//! the cost is dominated by the full-resolution levels, so wider levels cost seconds per
//! chunk on two cores (see the crate README for measurements). `tiny` text widths match fare-wam's tiny
//! transformer (text_dim 32, 8 tokens), `small`'s its small transformer (text_dim 256), `bench`'s
//! its bench transformer (text_dim 64, 8 tokens). `bench` is the size `training/train.py` trains
//! the VAE at; the trained model ships precomputed text embeddings instead of a umT5.

use std::collections::HashMap;
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;

use candle_core::{Device, Tensor};

use crate::error::{EncoderError, Result};
use crate::observation::{CameraLayout, VaeObservationEncoder};
use crate::text::tokenizer::{preset_tokenizer_config, preset_tokenizer_json, preset_vocab_len};
use crate::text::{Umt5Config, Umt5Encoder, Umt5TextEncoder, Umt5Tokenizer};
use crate::vae::{VaeConfig, WanVae};
use crate::weights::TensorStore;

/// Latent channels of every preset (the transformer's 48).
pub const PRESET_Z_DIM: usize = 48;
/// Vocabulary rows of the preset umT5 models (covers the generated tokenizer's pieces).
pub const PRESET_VOCAB_SIZE: usize = 256;
/// Added to the seed for the text encoder, so VAE and text weights differ.
const TEXT_SEED_OFFSET: u64 = 0x7e57;

/// A named preset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Very small, for tests.
    Tiny,
    /// The embedded default: RoboTwin canvas, small widths.
    Small,
    /// The size the bench model is trained at (`training/train.py`).
    Bench,
}

impl FromStr for Preset {
    type Err = EncoderError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "tiny" => Ok(Self::Tiny),
            "small" => Ok(Self::Small),
            "bench" => Ok(Self::Bench),
            other => Err(EncoderError::UnknownPreset(other.to_string())),
        }
    }
}

impl Preset {
    /// The VAE configuration of the preset.
    pub fn vae_config(self) -> VaeConfig {
        let (base, dec, res) = match self {
            Self::Tiny => (4, 4, 1),
            Self::Small => (4, 4, 2),
            Self::Bench => (8, 12, 1),
        };
        // Deterministic, non-trivial latent statistics so normalisation is exercised.
        let latents_mean = (0..PRESET_Z_DIM)
            .map(|i| 0.2 * (i as f32 * 0.7).sin())
            .collect();
        let latents_std = (0..PRESET_Z_DIM)
            .map(|i| 1.0 + 0.5 * (i as f32 * 0.3).cos().abs())
            .collect();
        VaeConfig {
            base_dim: base,
            decoder_base_dim: dec,
            z_dim: PRESET_Z_DIM,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: res,
            temperal_downsample: vec![false, true, true],
            latents_mean,
            latents_std,
            in_channels: 12,
            out_channels: 12,
            patch_size: 2,
            scale_factor_temporal: 4,
            scale_factor_spatial: 16,
        }
    }

    /// The camera layout of the preset.
    pub fn camera_layout(self) -> CameraLayout {
        match self {
            Self::Tiny | Self::Bench => CameraLayout::RobotwinTShape {
                cameras: ["cam_high", "cam_left_wrist", "cam_right_wrist"].map(String::from),
                height: 64,
                width: 64,
            },
            Self::Small => CameraLayout::robotwin(),
        }
    }

    /// The umT5 configuration of the preset.
    pub fn umt5_config(self) -> Umt5Config {
        let (d_model, layers, heads, d_kv, d_ff) = match self {
            Self::Tiny => (32, 2, 4, 8, 64),
            Self::Small => (256, 2, 4, 64, 512),
            Self::Bench => (64, 2, 4, 16, 128),
        };
        debug_assert!(preset_vocab_len() <= PRESET_VOCAB_SIZE);
        Umt5Config {
            vocab_size: PRESET_VOCAB_SIZE,
            d_model,
            d_kv,
            d_ff,
            num_layers: layers,
            num_heads: heads,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: "gated-gelu".to_string(),
        }
    }

    /// Default padded text length (the real model uses 512).
    pub fn default_text_len(self) -> usize {
        match self {
            Self::Tiny | Self::Bench => 8,
            Self::Small => 64,
        }
    }
}

/// Generates the preset VAE in memory; also returns its tensors under the reference names.
pub fn generate_vae(
    preset: Preset,
    seed: u64,
    device: &Device,
) -> Result<(WanVae, HashMap<String, Tensor>)> {
    let store = TensorStore::generating(seed, device);
    let vae = WanVae::new(preset.vae_config(), &store)?;
    Ok((vae, store.generated()))
}

/// Generates the preset umT5 encoder in memory; also returns its tensors.
pub fn generate_umt5(
    preset: Preset,
    seed: u64,
    device: &Device,
) -> Result<(Umt5Encoder, HashMap<String, Tensor>)> {
    let store = TensorStore::generating(seed.wrapping_add(TEXT_SEED_OFFSET), device);
    let model = Umt5Encoder::new(preset.umt5_config(), &store)?;
    Ok((model, store.generated()))
}

/// The preset's observation encoder, generated in memory (no files).
pub fn observation_encoder(
    preset: Preset,
    seed: u64,
    device: &Device,
) -> Result<VaeObservationEncoder> {
    let (vae, _) = generate_vae(preset, seed, device)?;
    VaeObservationEncoder::new(Arc::new(vae), preset.camera_layout())
}

/// The preset's text encoder with the generated tokenizer, in memory (no files).
pub fn text_encoder(
    preset: Preset,
    seed: u64,
    text_len: usize,
    device: &Device,
) -> Result<Umt5TextEncoder> {
    let (model, _) = generate_umt5(preset, seed, device)?;
    Umt5TextEncoder::new(Umt5Tokenizer::preset()?, model, text_len)
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).expect("JSON values always serialise");
    std::fs::write(path, text + "\n").map_err(|e| EncoderError::io(path, e))
}

fn mkdir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| EncoderError::io(path, e))
}

fn save(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| EncoderError::Safetensors {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// Writes the generated tokenizer: `dir/tokenizer.json` (+ `tokenizer_config.json`).
pub fn write_tokenizer(dir: &Path, text_len: usize) -> Result<()> {
    mkdir(dir)?;
    write_json(&dir.join("tokenizer.json"), &preset_tokenizer_json())?;
    write_json(
        &dir.join("tokenizer_config.json"),
        &preset_tokenizer_config(text_len),
    )
}

/// Writes `root/vae/`, `root/text_encoder/` and `root/tokenizer/` for the preset (weights in f32),
/// beside whatever else `root` holds (fare-wam writes `transformer/`).
pub fn write_checkpoint(preset: Preset, seed: u64, root: &Path) -> Result<()> {
    let cpu = Device::Cpu;
    let vae_dir = root.join("vae");
    mkdir(&vae_dir)?;
    let (vae, tensors) = generate_vae(preset, seed, &cpu)?;
    write_json(&vae_dir.join("config.json"), &vae.config().to_json())?;
    save(
        &tensors,
        &vae_dir.join("diffusion_pytorch_model.safetensors"),
    )?;

    let te_dir = root.join("text_encoder");
    mkdir(&te_dir)?;
    let (model, tensors) = generate_umt5(preset, seed, &cpu)?;
    write_json(&te_dir.join("config.json"), &model.config().to_json())?;
    save(&tensors, &te_dir.join("model.safetensors"))?;

    write_tokenizer(&root.join("tokenizer"), preset.default_text_len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::ObservationEncoder;

    #[test]
    fn bench_preset_tiles_a_6x4_latent_canvas() {
        let enc = observation_encoder(Preset::Bench, 0, &Device::Cpu).unwrap();
        assert_eq!(enc.latent_size(), (6, 4));
        assert_eq!(enc.latent_channels(), PRESET_Z_DIM);
        let cfg = Preset::Bench.vae_config();
        assert_eq!(
            (cfg.base_dim, cfg.decoder_base_dim, cfg.num_res_blocks),
            (8, 12, 1)
        );
        assert_eq!("bench".parse::<Preset>().unwrap(), Preset::Bench);
        assert_eq!(Preset::Bench.umt5_config().d_model, 64);
    }
}
