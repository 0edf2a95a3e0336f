//! `AutoencoderKLWan` configuration, as in diffusers' `vae/config.json`.

use std::path::Path;

use serde_json::{json, Value};

use crate::config_util::{read_json, Fields};
use crate::error::{EncoderError, Result};

/// The diffusers class name written into generated configs.
pub const VAE_CLASS_NAME: &str = "AutoencoderKLWan";

/// Configuration of the Wan VAE (diffusers' `AutoencoderKLWan.__init__` arguments).
///
/// Only the Wan2.2 variant (`is_residual = true`: residual down/up blocks with the
/// average-down / duplicate-up shortcuts) is implemented; the config is rejected otherwise.
#[derive(Debug, Clone, PartialEq)]
pub struct VaeConfig {
    /// Encoder base width (`base_dim`, 160 in Wan2.2).
    pub base_dim: usize,
    /// Decoder base width (`decoder_base_dim`, 256 in Wan2.2; defaults to `base_dim`).
    pub decoder_base_dim: usize,
    /// Latent channels (`z_dim`, 48).
    pub z_dim: usize,
    /// Width multipliers per level (`dim_mult`, `[1, 2, 4, 4]`).
    pub dim_mult: Vec<usize>,
    /// Residual blocks per encoder level (`num_res_blocks`, 2; the decoder uses one more).
    pub num_res_blocks: usize,
    /// Temporal downsampling per level transition (`temperal_downsample`, `[false, true, true]`).
    pub temperal_downsample: Vec<bool>,
    /// Per-channel latent mean used to normalise encoder output (`latents_mean`).
    pub latents_mean: Vec<f32>,
    /// Per-channel latent standard deviation (`latents_std`).
    pub latents_std: Vec<f32>,
    /// Pixel channels in (`in_channels`, 12 = 3 x patch 2 x 2 in Wan2.2).
    pub in_channels: usize,
    /// Pixel channels out (`out_channels`, 12).
    pub out_channels: usize,
    /// Spatial patchify factor applied before the encoder (`patch_size`, 2; 1 = none).
    pub patch_size: usize,
    /// Frames per latent frame after the first (`scale_factor_temporal`, 4).
    pub scale_factor_temporal: usize,
    /// Pixels per latent pixel (`scale_factor_spatial`, 16).
    pub scale_factor_spatial: usize,
}

impl VaeConfig {
    /// Reads `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let v = read_json(path)?;
        Self::from_value(&v, &path.display().to_string())
    }

    /// Parses a config object; `origin` is used in error messages.
    pub fn from_value(v: &Value, origin: &str) -> Result<Self> {
        let f = Fields::new(v, origin)?;
        let base_dim = f.usize_or("base_dim", 96)?;
        let z_dim = f.usize_or("z_dim", 16)?;
        let cfg = Self {
            base_dim,
            decoder_base_dim: f.opt_usize("decoder_base_dim")?.unwrap_or(base_dim),
            z_dim,
            dim_mult: f.usize_vec_or("dim_mult", &[1, 2, 4, 4])?,
            num_res_blocks: f.usize_or("num_res_blocks", 2)?,
            temperal_downsample: f.bool_vec_or("temperal_downsample", &[false, true, true])?,
            latents_mean: f.f32_vec_or("latents_mean", &[])?,
            latents_std: f.f32_vec_or("latents_std", &[])?,
            in_channels: f.usize_or("in_channels", 3)?,
            out_channels: f.usize_or("out_channels", 3)?,
            patch_size: f.opt_usize("patch_size")?.unwrap_or(1),
            scale_factor_temporal: f.opt_usize("scale_factor_temporal")?.unwrap_or(4),
            scale_factor_spatial: f.opt_usize("scale_factor_spatial")?.unwrap_or(8),
        };
        let is_residual = f.bool_or("is_residual", false)?;
        f.check(
            is_residual,
            "is_residual",
            "only the Wan2.2 residual VAE (is_residual = true) is implemented",
        )?;
        let attn = f.obj.get("attn_scales").and_then(|a| a.as_array());
        f.check(
            attn.is_none_or(|a| a.is_empty()),
            "attn_scales",
            "the residual VAE has no attention in its down/up blocks; expected []",
        )?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// Checks internal consistency; every failure names its field.
    pub fn validate(&self, origin: &str) -> Result<()> {
        let e = |field: &str, reason: String| Err(EncoderError::config(origin, field, reason));
        for (name, v) in [
            ("base_dim", self.base_dim),
            ("decoder_base_dim", self.decoder_base_dim),
            ("z_dim", self.z_dim),
            ("num_res_blocks", self.num_res_blocks),
            ("patch_size", self.patch_size),
        ] {
            if v == 0 {
                return e(name, "must be positive".into());
            }
        }
        if self.dim_mult.len() < 2 || self.dim_mult.contains(&0) {
            return e(
                "dim_mult",
                format!("need >= 2 positive entries, got {:?}", self.dim_mult),
            );
        }
        if self.temperal_downsample.len() != self.dim_mult.len() - 1 {
            return e(
                "temperal_downsample",
                format!(
                    "need {} entries (one per level transition), got {}",
                    self.dim_mult.len() - 1,
                    self.temperal_downsample.len()
                ),
            );
        }
        let rgb = 3 * self.patch_size * self.patch_size;
        if self.in_channels != rgb {
            return e(
                "in_channels",
                format!(
                    "expected 3 x patch_size^2 = {rgb}, got {}",
                    self.in_channels
                ),
            );
        }
        if self.out_channels != rgb {
            return e(
                "out_channels",
                format!(
                    "expected 3 x patch_size^2 = {rgb}, got {}",
                    self.out_channels
                ),
            );
        }
        if self.latents_mean.len() != self.z_dim {
            return e(
                "latents_mean",
                format!(
                    "expected {} values (z_dim), got {}",
                    self.z_dim,
                    self.latents_mean.len()
                ),
            );
        }
        if self.latents_std.len() != self.z_dim {
            return e(
                "latents_std",
                format!(
                    "expected {} values (z_dim), got {}",
                    self.z_dim,
                    self.latents_std.len()
                ),
            );
        }
        if self
            .latents_std
            .iter()
            .any(|s| !(s.is_finite() && *s > 0.0))
        {
            return e("latents_std", "values must be finite and positive".into());
        }
        if self.scale_factor_spatial != self.spatial_factor() {
            return e(
                "scale_factor_spatial",
                format!(
                    "the architecture gives {}, config says {}",
                    self.spatial_factor(),
                    self.scale_factor_spatial
                ),
            );
        }
        if self.scale_factor_temporal != self.temporal_factor() {
            return e(
                "scale_factor_temporal",
                format!(
                    "the architecture gives {}, config says {}",
                    self.temporal_factor(),
                    self.scale_factor_temporal
                ),
            );
        }
        Ok(())
    }

    /// Pixels per latent pixel implied by the architecture (patch x 2^(levels-1)).
    pub fn spatial_factor(&self) -> usize {
        self.patch_size << (self.dim_mult.len() - 1)
    }

    /// Frames per latent frame (after the first) implied by the architecture.
    pub fn temporal_factor(&self) -> usize {
        1 << self.temperal_downsample.iter().filter(|t| **t).count()
    }

    /// The diffusers `config.json` for this configuration.
    pub fn to_json(&self) -> Value {
        json!({
            "_class_name": VAE_CLASS_NAME,
            "_diffusers_version": "0.35.0",
            "attn_scales": [],
            "base_dim": self.base_dim,
            "decoder_base_dim": self.decoder_base_dim,
            "dim_mult": self.dim_mult,
            "dropout": 0.0,
            "in_channels": self.in_channels,
            "is_residual": true,
            "latents_mean": self.latents_mean,
            "latents_std": self.latents_std,
            "num_res_blocks": self.num_res_blocks,
            "out_channels": self.out_channels,
            "patch_size": self.patch_size,
            "scale_factor_spatial": self.scale_factor_spatial,
            "scale_factor_temporal": self.scale_factor_temporal,
            "temperal_downsample": self.temperal_downsample,
            "z_dim": self.z_dim,
        })
    }
}
