//! Model and run configuration.
//!
//! [`WanConfig`] mirrors the reference `transformer/config.json` of LingBot-VA's
//! `WanTransformer3DModel` field for field, so the released checkpoint's config loads unchanged.
//! [`RunConfig`] is the chunk layout and sampler settings of one deployment (the reference keeps
//! them in its Python job config); it lives in fare's TOML under `[model.run]`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Result, WamError};

/// The only model class this crate implements.
pub const MODEL_CLASS_NAME: &str = "WanTransformer3DModel";

/// `transformer/config.json` of the reference model (diffusers style).
///
/// Every field of the reference constructor is here. Fields that change the computation are
/// required; `rope_max_seq_len`, `pos_embed_seq_len` and `attn_mode` do not change the function
/// the model computes (RoPE frequencies are computed from positions directly, and every
/// attention mode computes the same SDPA), so they are optional and only recorded.
/// Unknown fields (for example diffusers' `_diffusers_version`) are ignored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WanConfig {
    /// Patch size over (frames, height, width) of the latent video; the reference uses [1, 2, 2].
    pub patch_size: [usize; 3],
    /// Number of attention heads.
    pub num_attention_heads: usize,
    /// Dimension of one head. Its integer third must be even (3D RoPE split, see [`RopeSplit`]).
    pub attention_head_dim: usize,
    /// Latent channels in (48 for the Wan2.2 VAE).
    pub in_channels: usize,
    /// Latent channels out.
    pub out_channels: usize,
    /// Canonical action channels (30 for LingBot-VA).
    pub action_dim: usize,
    /// Width of the text encoder's embeddings (4096 for umT5-XXL).
    pub text_dim: usize,
    /// Width of the sinusoidal timestep embedding.
    pub freq_dim: usize,
    /// Hidden width of the feed-forward layers.
    pub ffn_dim: usize,
    /// Number of transformer blocks.
    pub num_layers: usize,
    /// Whether the cross-attention input is layer-normalised (with affine) first.
    pub cross_attn_norm: bool,
    /// Epsilon of every LayerNorm and RMSNorm.
    pub eps: f64,
    /// Recorded only: the reference precomputes nothing from it.
    #[serde(default = "default_rope_max_seq_len")]
    pub rope_max_seq_len: usize,
    /// Recorded only: unused by the released model.
    #[serde(default)]
    pub pos_embed_seq_len: Option<usize>,
    /// Recorded only: which attention kernel the reference used ("torch", "flashattn", "flex").
    #[serde(default = "default_attn_mode")]
    pub attn_mode: String,
    /// diffusers' class tag; when present it must name [`MODEL_CLASS_NAME`].
    #[serde(
        rename = "_class_name",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    pub class_name: Option<String>,
}

fn default_rope_max_seq_len() -> usize {
    1024
}

fn default_attn_mode() -> String {
    "torch".to_string()
}

/// The number format of the transformer's linear-layer weights (`model.dtype`). f32 is the
/// default and the parity path; bf16 halves the weights' memory (see [`crate::model`] for what
/// runs in which format).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    /// 32-bit floats.
    #[default]
    F32,
    /// bfloat16 (8 exponent bits, 7 mantissa bits), the released checkpoint's format.
    Bf16,
}

impl Dtype {
    /// The names accepted in config and on the command line.
    pub const NAMES: [&'static str; 2] = ["f32", "bf16"];

    /// The name in config (`f32`, `bf16`).
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::Bf16 => "bf16",
        }
    }

    /// candle's dtype of the same format.
    pub fn candle(self) -> candle_core::DType {
        match self {
            Dtype::F32 => candle_core::DType::F32,
            Dtype::Bf16 => candle_core::DType::BF16,
        }
    }

    /// Bytes per value.
    pub fn size_in_bytes(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::Bf16 => 2,
        }
    }

    /// fare-kernels' storage type of the same format (the KV cache packed for the kernels).
    pub fn kv(self) -> fare_kernels::KvDtype {
        match self {
            Dtype::F32 => fare_kernels::KvDtype::F32,
            Dtype::Bf16 => fare_kernels::KvDtype::Bf16,
        }
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Dtype {
    type Err = WamError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "f32" => Ok(Dtype::F32),
            "bf16" => Ok(Dtype::Bf16),
            other => Err(WamError::invalid(
                "dtype",
                format!("`{other}` is not a dtype (expected f32 or bf16)"),
            )),
        }
    }
}

/// How the head dimension is split between the frame, height and width axes of 3D RoPE.
///
/// The reference splits d into f = d − 2·(d/3), h = w = d/3 (integer division) and rotates
/// adjacent pairs, so every part must be even.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RopeSplit {
    /// Dimensions rotated by the frame position.
    pub f: usize,
    /// Dimensions rotated by the height position.
    pub h: usize,
    /// Dimensions rotated by the width position.
    pub w: usize,
}

impl WanConfig {
    /// Parses a config from JSON text; `source_name` is used in error messages.
    pub fn from_json_str(text: &str, source_name: &str) -> Result<Self> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let cfg: WanConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            let inner = e.into_inner();
            // serde's "missing field `x`" errors are reported at the parent path.
            let msg = inner.to_string();
            let field = match msg.strip_prefix("missing field `") {
                Some(rest) => rest.split('`').next().unwrap_or(&field).to_string(),
                None => field,
            };
            WamError::config(source_name, field, msg)
        })?;
        cfg.validate(source_name)?;
        Ok(cfg)
    }

    /// Reads `config.json` from a file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| WamError::Checkpoint {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Checks the invariants the forward pass relies on.
    pub fn validate(&self, source_name: &str) -> Result<()> {
        let err = |field: &str, msg: String| Err(WamError::config(source_name, field, msg));
        if let Some(name) = &self.class_name {
            if name != MODEL_CLASS_NAME {
                return err(
                    "_class_name",
                    format!("expected {MODEL_CLASS_NAME}, got {name}"),
                );
            }
        }
        if self.patch_size[0] != 1 {
            return err(
                "patch_size[0]",
                format!(
                    "must be 1: the reference gives every latent frame its own timestep and \
                     frame position, got {}",
                    self.patch_size[0]
                ),
            );
        }
        for (i, p) in self.patch_size.iter().enumerate() {
            if *p == 0 {
                return err(&format!("patch_size[{i}]"), "must be at least 1".into());
            }
        }
        for (name, v) in [
            ("num_attention_heads", self.num_attention_heads),
            ("attention_head_dim", self.attention_head_dim),
            ("in_channels", self.in_channels),
            ("out_channels", self.out_channels),
            ("action_dim", self.action_dim),
            ("text_dim", self.text_dim),
            ("ffn_dim", self.ffn_dim),
            ("num_layers", self.num_layers),
        ] {
            if v == 0 {
                return err(name, "must be at least 1".into());
            }
        }
        if self.freq_dim < 2 || self.freq_dim % 2 != 0 {
            return err(
                "freq_dim",
                format!("must be even and at least 2, got {}", self.freq_dim),
            );
        }
        let d = self.attention_head_dim;
        let third = d / 3;
        if third % 2 != 0 || (d - 2 * third) % 2 != 0 || third == 0 {
            return err(
                "attention_head_dim",
                format!(
                    "{d} cannot be split for 3D RoPE: the reference rotates pairs within \
                     f = d - 2*(d/3) = {} and h = w = d/3 = {third} dims, which must all be even \
                     and non-zero (e.g. 24 or 128; 64 is undefined in the reference)",
                    d - 2 * third
                ),
            );
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return err(
                "eps",
                format!("must be a positive number, got {}", self.eps),
            );
        }
        Ok(())
    }

    /// Model width (heads × head dim).
    pub fn dim(&self) -> usize {
        self.num_attention_heads * self.attention_head_dim
    }

    /// Features of one video token before the patch embedding (c·p_f·p_h·p_w).
    pub fn patch_features(&self) -> usize {
        self.in_channels * self.patch_size.iter().product::<usize>()
    }

    /// Features of one video token after the output projection.
    pub fn out_features(&self) -> usize {
        self.out_channels * self.patch_size.iter().product::<usize>()
    }

    /// The 3D RoPE split of the head dimension.
    pub fn rope_split(&self) -> RopeSplit {
        let d = self.attention_head_dim;
        RopeSplit {
            f: d - 2 * (d / 3),
            h: d / 3,
            w: d / 3,
        }
    }
}

/// Chunk layout and sampler settings of a deployment.
///
/// Field names follow the parity fixtures' `case_config.json`. Defaults are LingBot-VA's
/// RoboTwin settings (docs/design/spec.md §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Latent canvas height (latent units, before patching). RoboTwin T-shape: 24.
    pub lat_h: usize,
    /// Latent canvas width. RoboTwin: 20.
    pub lat_w: usize,
    /// Latent frames per chunk (each covers 4 video frames). RoboTwin: 2.
    pub frame_chunk_size: usize,
    /// Actions per latent frame. RoboTwin: 16 (32 per chunk).
    pub action_per_frame: usize,
    /// Euler steps of the video loop.
    pub video_steps: usize,
    /// Timestep shift of the video schedule.
    pub video_shift: f64,
    /// Euler steps of the action loop.
    pub action_steps: usize,
    /// Timestep shift of the action schedule.
    pub action_shift: f64,
    /// Classifier-free guidance scale of the video loop (batch [cond, uncond] when > 1).
    pub guidance: f64,
    /// Guidance scale of the action loop.
    pub action_guidance: f64,
    /// Attention window in the reference's units: the cache holds `attn_window / 2` chunks.
    pub attn_window: usize,
    /// Canonical channels the robot uses, in the robot's channel order.
    pub used_action_channel_ids: Vec<usize>,
    /// Per canonical channel 1% quantile of the training actions.
    pub norm_q01: Vec<f32>,
    /// Per canonical channel 99% quantile.
    pub norm_q99: Vec<f32>,
    /// Tokens of the instruction embedding the transformer cross-attends to: the text encoder
    /// pads or truncates every instruction to it. LingBot-VA: 512.
    pub text_len: usize,
}

/// RoboTwin's used channels: left arm xyz+quaternion (0..7), left gripper (28), right arm
/// (7..14), right gripper (29).
pub const ROBOTWIN_USED_ACTION_CHANNELS: [usize; 16] =
    [0, 1, 2, 3, 4, 5, 6, 28, 7, 8, 9, 10, 11, 12, 13, 29];

/// RoboTwin's action quantile statistics (q01 of the 30 canonical channels), as published
/// (Python floats; converted to f32 like the reference's `torch.tensor(..., dtype=float32)`).
#[allow(clippy::excessive_precision)]
pub const ROBOTWIN_Q01: [f64; 30] = [
    -0.06172713458538055,
    -3.6716461181640625e-05,
    -0.08783501386642456,
    -1.0,
    -1.0,
    -1.0,
    -1.0,
    -0.3547105032205582,
    -1.3113021850585938e-06,
    -0.11975435614585876,
    -1.0,
    -1.0,
    -1.0,
    -1.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
];

/// RoboTwin's action quantile statistics (q99 of the 30 canonical channels).
#[allow(clippy::excessive_precision)]
pub const ROBOTWIN_Q99: [f64; 30] = [
    0.3462600058317184,
    0.39966784834861746,
    0.14745532035827624,
    1.0,
    1.0,
    1.0,
    1.0,
    0.034201726913452024,
    0.39142737388610793,
    0.1792279863357542,
    1.0,
    1.0,
    1.0,
    1.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    1.0,
    1.0,
];

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            lat_h: 24,
            lat_w: 20,
            frame_chunk_size: 2,
            action_per_frame: 16,
            video_steps: 25,
            video_shift: 5.0,
            action_steps: 50,
            action_shift: 1.0,
            guidance: 5.0,
            action_guidance: 1.0,
            attn_window: 72,
            used_action_channel_ids: ROBOTWIN_USED_ACTION_CHANNELS.to_vec(),
            norm_q01: ROBOTWIN_Q01.iter().map(|&v| v as f32).collect(),
            norm_q99: ROBOTWIN_Q99.iter().map(|&v| v as f32).collect(),
            text_len: 512,
        }
    }
}

impl RunConfig {
    /// Checks what the run config says on its own, before a model is known: counts at least
    /// 1, finite positive shifts, non-negative guidance, a window of at least one chunk, and
    /// channel ids that are distinct and inside the quantile tables. Errors name the field
    /// (`video_steps`, `norm_q99`, `used_action_channel_ids[3]`) under `source_name`.
    pub fn validate_fields(&self, source_name: &str) -> Result<()> {
        let err = |field: &str, msg: String| Err(WamError::config(source_name, field, msg));
        for (name, v) in [
            ("lat_h", self.lat_h),
            ("lat_w", self.lat_w),
            ("frame_chunk_size", self.frame_chunk_size),
            ("action_per_frame", self.action_per_frame),
            ("video_steps", self.video_steps),
            ("action_steps", self.action_steps),
            ("text_len", self.text_len),
        ] {
            if v == 0 {
                return err(name, "must be at least 1".into());
            }
        }
        if self.frame_chunk_size < 2 {
            // Chunk 0, and the chunk a Prefix or Reset generates, spend latent frame 0 on the
            // pinned observation: a chunk needs another frame to generate anything.
            return err(
                "frame_chunk_size",
                format!(
                    "must be at least 2 (a pinned chunk spends its first latent frame on the \
                     observation), got {}",
                    self.frame_chunk_size
                ),
            );
        }
        for (name, v) in [
            ("video_shift", self.video_shift),
            ("action_shift", self.action_shift),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(name, format!("must be a positive number, got {v}"));
            }
        }
        for (name, v) in [
            ("guidance", self.guidance),
            ("action_guidance", self.action_guidance),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return err(name, format!("must be a non-negative number, got {v}"));
            }
        }
        if self.attn_window < 2 {
            return err(
                "attn_window",
                format!(
                    "must be at least 2 (the cache holds attn_window/2 chunks), got {}",
                    self.attn_window
                ),
            );
        }
        if self.norm_q01.len() != self.norm_q99.len() {
            return err(
                "norm_q99",
                format!(
                    "has {} entries but norm_q01 has {}",
                    self.norm_q99.len(),
                    self.norm_q01.len()
                ),
            );
        }
        for (name, q) in [("norm_q01", &self.norm_q01), ("norm_q99", &self.norm_q99)] {
            if let Some(i) = q.iter().position(|v| !v.is_finite()) {
                return err(&format!("{name}[{i}]"), "must be finite".into());
            }
        }
        if self.used_action_channel_ids.is_empty() {
            return err("used_action_channel_ids", "must not be empty".into());
        }
        let channels = self.norm_q01.len();
        let mut seen = vec![false; channels];
        for (i, &c) in self.used_action_channel_ids.iter().enumerate() {
            if c >= channels {
                return err(
                    &format!("used_action_channel_ids[{i}]"),
                    format!("channel {c} is outside the {channels} canonical channels of norm_q01"),
                );
            }
            if std::mem::replace(&mut seen[c], true) {
                return err(
                    &format!("used_action_channel_ids[{i}]"),
                    format!("channel {c} is listed twice"),
                );
            }
        }
        Ok(())
    }

    /// Checks the run config against the model config: [`RunConfig::validate_fields`], then
    /// the canvas and chunk against the patch size and the quantile tables against the
    /// model's action dimension.
    pub fn validate(&self, model: &WanConfig) -> Result<()> {
        let src = "run config";
        self.validate_fields(src)?;
        let err = |field: &str, msg: String| Err(WamError::config(src, field, msg));
        let [pf, ph, pw] = model.patch_size;
        if self.lat_h % ph != 0 {
            return err(
                "lat_h",
                format!(
                    "must be a positive multiple of patch height {ph}, got {}",
                    self.lat_h
                ),
            );
        }
        if self.lat_w % pw != 0 {
            return err(
                "lat_w",
                format!(
                    "must be a positive multiple of patch width {pw}, got {}",
                    self.lat_w
                ),
            );
        }
        if self.frame_chunk_size % pf != 0 {
            return err(
                "frame_chunk_size",
                format!(
                    "must be a positive multiple of patch frames {pf}, got {}",
                    self.frame_chunk_size
                ),
            );
        }
        let ad = model.action_dim;
        if self.norm_q01.len() != ad {
            // norm_q99 has the same length (validate_fields).
            return err(
                "norm_q01",
                format!(
                    "needs {ad} values (action_dim), got {}",
                    self.norm_q01.len()
                ),
            );
        }
        Ok(())
    }

    /// Whether the batch carries an unconditional row (reference: `use_cfg`).
    pub fn use_cfg(&self) -> bool {
        self.guidance > 1.0 || self.action_guidance > 1.0
    }

    /// Cache batch rows: 2 with guidance ([cond, uncond]), else 1.
    pub fn cache_rows(&self) -> usize {
        if self.use_cfg() {
            2
        } else {
            1
        }
    }

    /// Video tokens of one latent frame.
    pub fn tokens_per_frame(&self, model: &WanConfig) -> usize {
        (self.lat_h / model.patch_size[1]) * (self.lat_w / model.patch_size[2])
    }

    /// Video tokens of one chunk.
    pub fn video_tokens_per_chunk(&self, model: &WanConfig) -> usize {
        self.frame_chunk_size / model.patch_size[0] * self.tokens_per_frame(model)
    }

    /// Action tokens of one chunk.
    pub fn action_tokens_per_chunk(&self) -> usize {
        self.frame_chunk_size * self.action_per_frame
    }

    /// Cache capacity in tokens, as the reference sizes its slot pool:
    /// (attn_window / 2) · (video + action tokens per chunk).
    pub fn cache_capacity_tokens(&self, model: &WanConfig) -> usize {
        (self.attn_window / 2)
            * (self.video_tokens_per_chunk(model) + self.action_tokens_per_chunk())
    }

    /// Actions per chunk returned to the robot.
    pub fn actions_per_chunk(&self) -> usize {
        self.frame_chunk_size * self.action_per_frame
    }

    /// Bytes of K/V one completed chunk adds to the cache of a model in `dtype` (the cache
    /// stores its K/V in the model's dtype): layers × 2 (K and V) × tokens × width × bytes
    /// per value (4 in f32, 2 in bf16) × batch rows. Packed for the CPU kernels, each layer's
    /// segment of a row holds a little more (key groups padded to 8, one cache line of
    /// alignment per buffer).
    pub fn kv_bytes_per_chunk(&self, model: &WanConfig, dtype: Dtype) -> usize {
        let tokens = self.video_tokens_per_chunk(model) + self.action_tokens_per_chunk();
        model.num_layers * 2 * tokens * model.dim() * dtype.size_in_bytes() * self.cache_rows()
    }

    /// Chunks' worth of tokens the cache holds (its attention window), rounded up.
    pub fn window_chunks(&self, model: &WanConfig) -> usize {
        let tokens = self.video_tokens_per_chunk(model) + self.action_tokens_per_chunk();
        self.cache_capacity_tokens(model).div_ceil(tokens.max(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FIXTURE_CONFIG: &str = r#"{
      "patch_size": [1, 2, 2], "num_attention_heads": 2, "attention_head_dim": 24,
      "in_channels": 48, "out_channels": 48, "action_dim": 30, "text_dim": 32, "freq_dim": 32,
      "ffn_dim": 96, "num_layers": 2, "cross_attn_norm": true, "eps": 1e-06,
      "rope_max_seq_len": 1024, "pos_embed_seq_len": null, "attn_mode": "torch",
      "_class_name": "WanTransformer3DModel", "_diffusers_version": "0.35.0"
    }"#;

    #[test]
    fn parses_reference_config_and_ignores_extra_fields() {
        let cfg = WanConfig::from_json_str(FIXTURE_CONFIG, "t").unwrap();
        assert_eq!(cfg.dim(), 48);
        assert_eq!(cfg.patch_features(), 192);
        assert_eq!(cfg.rope_split(), RopeSplit { f: 8, h: 8, w: 8 });
    }

    #[test]
    fn real_head_dim_split() {
        let mut cfg = WanConfig::from_json_str(FIXTURE_CONFIG, "t").unwrap();
        cfg.attention_head_dim = 128;
        cfg.validate("t").unwrap();
        assert_eq!(
            cfg.rope_split(),
            RopeSplit {
                f: 44,
                h: 42,
                w: 42
            }
        );
    }

    #[test]
    fn missing_field_is_named() {
        let text = FIXTURE_CONFIG.replace("\"num_layers\": 2,", "");
        let e = WanConfig::from_json_str(&text, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("num_layers"), "{e}");
    }

    #[test]
    fn invalid_field_is_named() {
        let text = FIXTURE_CONFIG.replace("\"ffn_dim\": 96", "\"ffn_dim\": \"wide\"");
        let e = WanConfig::from_json_str(&text, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("ffn_dim"), "{e}");
        let text = FIXTURE_CONFIG.replace("[1, 2, 2]", "[1, 2]");
        let e = WanConfig::from_json_str(&text, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("patch_size"), "{e}");
    }

    #[test]
    fn head_dim_64_is_rejected() {
        let text =
            FIXTURE_CONFIG.replace("\"attention_head_dim\": 24", "\"attention_head_dim\": 64");
        let e = WanConfig::from_json_str(&text, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("attention_head_dim") && e.contains("64"), "{e}");
    }

    #[test]
    fn wrong_class_is_rejected() {
        let text = FIXTURE_CONFIG.replace("WanTransformer3DModel", "UNet2DModel");
        let e = WanConfig::from_json_str(&text, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("_class_name"), "{e}");
    }

    #[test]
    fn run_config_defaults_are_robotwin_and_valid() {
        let cfg = WanConfig::from_json_str(FIXTURE_CONFIG, "t").unwrap();
        let run = RunConfig::default();
        run.validate(&cfg).unwrap();
        assert_eq!(run.video_tokens_per_chunk(&cfg), 240);
        assert_eq!(run.action_tokens_per_chunk(), 32);
        assert_eq!(run.cache_capacity_tokens(&cfg), 36 * 272);
        assert_eq!(run.cache_rows(), 2);
    }

    #[test]
    fn run_config_errors_name_the_field() {
        let cfg = WanConfig::from_json_str(FIXTURE_CONFIG, "t").unwrap();
        let run = RunConfig {
            lat_h: 5,
            ..RunConfig::default()
        };
        assert!(run
            .validate(&cfg)
            .unwrap_err()
            .to_string()
            .contains("lat_h"));
        let mut run = RunConfig::default();
        run.used_action_channel_ids[3] = 0;
        let e = run.validate(&cfg).unwrap_err().to_string();
        assert!(e.contains("used_action_channel_ids[3]"), "{e}");
        let run = RunConfig {
            frame_chunk_size: 1,
            ..RunConfig::default()
        };
        let e = run.validate(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("frame_chunk_size") && e.contains("at least 2"),
            "{e}"
        );
        let mut run = RunConfig::default();
        run.norm_q99.pop();
        assert!(run
            .validate(&cfg)
            .unwrap_err()
            .to_string()
            .contains("norm_q99"));
    }
}
