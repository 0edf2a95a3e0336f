//! LingBot-VA world-action transformer in candle, with a snapshot-able chunked KV cache and the
//! flow-matching chunk procedure, computing what the reference inference code computes.
//!
//! The model ([`WorldActionModel`]) is immutable and shared (`&self`); each session passes its
//! own [`KvCache`] and [`TextCond`] explicitly. A chunk is generated with
//! [`WorldActionModel::generate_chunk`], and after the robot executed it
//! [`WorldActionModel::construct_cache`] writes what was really observed and done.
//!
//! # Layout
//! - [`config`]: `WanConfig` (the reference `transformer/config.json`) and `RunConfig` (chunk
//!   layout, sampler, guidance, window, action statistics).
//! - [`weights`]: safetensors loading by reference name (single file or sharded; bf16/f16/f32).
//! - [`model`]: the transformer and its forward pass; [`tokens`]: patchify and the other token
//!   layouts.
//! - [`model`]: also [`Backend`], chosen at load: the CPU kernels (the default on CPU, weights
//!   packed once) or candle's ops (any device); a model holds each weight in one form.
//! - `prologue`: the embeddings, time embedding and output head, written once for both
//!   backends.
//! - [`ops`]: the forward pass's primitives in candle ops (any device).
//! - [`cpu`]: the same forward pass on the CPU over f32 buffers with fare-kernels (the default
//!   on CPU: vectorised, no concatenation of the cache, no per-token gathers).
//! - [`rope`]: 3D interleaved RoPE tables and token positions.
//! - [`cache`]: the KV cache of immutable reference-counted segments, eviction, truncation.
//! - [`sampler`]: flow-matching schedule, guidance, the chunk procedure, cache construction,
//!   replay.
//! - [`actions`]: action chunks in robot units and the quantile normalisation / channel map.
//! - [`noise`]: per-session seeded noise.
//! - [`preset`]: `tiny` / `small` presets with deterministic random weights, checkpoint writer.
//! - [`parity`]: the parity runner over a fixture folder.

pub mod actions;
pub mod cache;
pub mod config;
pub mod cpu;
pub mod error;
pub mod model;
pub mod noise;
pub mod ops;
pub mod parity;
pub mod preset;
pub(crate) mod prologue;
pub mod rope;
pub mod sampler;
pub mod tokens;
pub mod weights;

use std::path::Path;

use candle_core::{Device, Tensor};

pub use actions::{ActionChunk, ActionCodec};
pub use cache::{ChunkRecord, EntryKind, KvCache, KvStore, Modality};
pub use config::{Dtype, RunConfig, WanConfig};
pub use error::{Result, WamError};
pub use model::{Backend, TextCond, Transformer};
pub use noise::{chunk_seed, ChunkNoise, NoiseRng};
pub use parity::{check_parity, check_parity_as, check_parity_on, ParityReport, TensorError};
pub use preset::{write_preset_checkpoint, Preset};
pub use sampler::{ChunkOutput, ChunkRequest};

/// The transformer folder of a checkpoint: `dir/transformer` when it holds a `config.json`
/// (a diffusers model folder), else `dir` itself (the `transformer/` folder given directly).
pub fn transformer_dir(dir: &Path) -> std::path::PathBuf {
    if dir.join("transformer").join("config.json").is_file() {
        dir.join("transformer")
    } else {
        dir.to_path_buf()
    }
}

/// The world-action model: transformer weights, run config and action codec. Shared by all
/// sessions.
#[derive(Debug, Clone)]
pub struct WorldActionModel {
    pub(crate) transformer: Transformer,
    pub(crate) run: RunConfig,
    pub(crate) codec: ActionCodec,
}

impl WorldActionModel {
    /// Wraps a loaded transformer with a run config (validated against the model config).
    pub fn new(transformer: Transformer, run: RunConfig) -> Result<Self> {
        run.validate(transformer.config())?;
        let capacity = run.cache_capacity_tokens(transformer.config());
        let largest = run.video_tokens_per_chunk(transformer.config());
        if capacity < largest {
            return Err(WamError::config(
                "run config",
                "attn_window",
                format!(
                    "the cache ({capacity} tokens) cannot hold one chunk's video ({largest} tokens)"
                ),
            ));
        }
        let codec = ActionCodec::new(&run, transformer.config().action_dim);
        Ok(WorldActionModel {
            transformer,
            run,
            codec,
        })
    }

    /// Loads a checkpoint: `dir` is either a diffusers model folder holding `transformer/`, or
    /// the `transformer/` folder itself.
    pub fn load(dir: &Path, run: RunConfig, device: &Device) -> Result<Self> {
        Self::load_with_backend(dir, run, device, Backend::default_for(device))
    }

    /// [`WorldActionModel::load`] for a chosen backend (e.g. [`Backend::Candle`] on the CPU,
    /// to cross-check the kernels).
    pub fn load_with_backend(
        dir: &Path,
        run: RunConfig,
        device: &Device,
        backend: Backend,
    ) -> Result<Self> {
        Self::load_as(dir, run, device, backend, Dtype::F32)
    }

    /// [`WorldActionModel::load_with_backend`] with the linear layers' weights in `dtype`
    /// (a bf16 checkpoint's weights are kept as stored).
    pub fn load_as(
        dir: &Path,
        run: RunConfig,
        device: &Device,
        backend: Backend,
        dtype: Dtype,
    ) -> Result<Self> {
        let tdir = transformer_dir(dir);
        let cfg = WanConfig::from_file(&tdir.join("config.json"))?;
        let src = weights::TensorSource::from_dir(&tdir)?;
        Self::new(
            Transformer::load_as(&cfg, &src, device, backend, dtype)?,
            run,
        )
    }

    /// A preset with deterministic random weights generated in memory from `seed`.
    pub fn from_preset(preset: Preset, seed: u64, device: &Device) -> Result<Self> {
        Self::from_preset_with_backend(preset, seed, device, Backend::default_for(device))
    }

    /// [`WorldActionModel::from_preset`] with the linear layers' weights in `dtype` (the
    /// device's default backend).
    pub fn from_preset_as(
        preset: Preset,
        seed: u64,
        device: &Device,
        dtype: Dtype,
    ) -> Result<Self> {
        Self::new(
            preset::preset_transformer_as(
                preset,
                seed,
                device,
                Backend::default_for(device),
                dtype,
            )?,
            preset.run_config(),
        )
    }

    /// [`WorldActionModel::from_preset`] for a chosen backend.
    pub fn from_preset_with_backend(
        preset: Preset,
        seed: u64,
        device: &Device,
        backend: Backend,
    ) -> Result<Self> {
        Self::new(
            preset::preset_transformer_with(preset, seed, device, backend)?,
            preset.run_config(),
        )
    }

    /// The model config.
    pub fn config(&self) -> &WanConfig {
        self.transformer.config()
    }

    /// The run config.
    pub fn run_config(&self) -> &RunConfig {
        &self.run
    }

    /// The transformer.
    pub fn transformer(&self) -> &Transformer {
        &self.transformer
    }

    /// The backend chosen at load.
    pub fn backend(&self) -> Backend {
        self.transformer.backend()
    }

    /// The action codec (normalisation, channel map).
    pub fn codec(&self) -> &ActionCodec {
        &self.codec
    }

    /// The device the model runs on.
    pub fn device(&self) -> &Device {
        self.transformer.device()
    }

    /// An empty cache with the reference's capacity.
    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.run.cache_capacity_tokens(self.config()))
    }

    /// Prepares a session's text conditioning from the encoded instruction and, when guidance
    /// is on, the encoded negative (empty) prompt, both `[1, text_len, text_dim]`.
    pub fn prepare_text(&self, cond: &Tensor, uncond: Option<&Tensor>) -> Result<TextCond> {
        if self.run.use_cfg() && uncond.is_none() {
            return Err(WamError::invalid(
                "negative_text_emb",
                "guidance is on, so the negative prompt embedding is required",
            ));
        }
        let uncond = if self.run.use_cfg() { uncond } else { None };
        self.transformer.prepare_text(cond, uncond)
    }

    /// Bytes of K/V one completed chunk adds to a cache, in the model's dtype
    /// ([`RunConfig::kv_bytes_per_chunk`]: half in bf16).
    pub fn kv_bytes_per_chunk(&self) -> usize {
        self.run
            .kv_bytes_per_chunk(self.config(), self.transformer.dtype())
    }
}
