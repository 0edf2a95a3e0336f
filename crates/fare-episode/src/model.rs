//! The loaded model an episode runs on: fare-wam's transformer, fare-encoders' Wan2.2 VAE
//! (streaming) and the instruction encoder, checked against each other once at load.

use std::path::PathBuf;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use fare_encoders::observation::{CameraLayout, ObservationEncoder};
use fare_encoders::{
    CachedTextEncoder, PrecomputedTextEncoder, TextEncoder, Umt5TextEncoder, VaeObservationEncoder,
};
use fare_wam::{Backend, Dtype, RunConfig, WamError, WanConfig, WorldActionModel};

use crate::error::{internal, EpisodeError, Result};

/// Instructions whose embeddings are kept (an LRU in front of the text encoder).
pub const TEXT_CACHE_ENTRIES: usize = 64;
/// The negative prompt of classifier-free guidance (the reference's empty prompt).
pub const NEGATIVE_PROMPT: &str = "";

/// Where the weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Weights {
    /// Deterministic random weights of a preset (transformer, VAE, umT5), in memory.
    Preset {
        /// `tiny`, `small` or `bench`.
        name: String,
        /// Seed of the weights.
        seed: u64,
    },
    /// A checkpoint folder in the reference layout.
    Dir {
        /// The folder (holding `transformer/`, `vae/`, `text_encoder/`, `tokenizer/`).
        dir: PathBuf,
        /// Precomputed instruction embeddings instead of umT5 (safetensors), if set.
        text_embeddings: Option<PathBuf>,
    },
}

/// Everything needed to load a model for episodes.
#[derive(Debug, Clone)]
pub struct ModelSpec {
    /// Weights.
    pub weights: Weights,
    /// `cpu` or `cuda:N`.
    pub device: String,
    /// The number format of the transformer's linear-layer weights.
    pub dtype: Dtype,
    /// fare-wam's chunk procedure (its `text_len` is the padded instruction length).
    pub run: RunConfig,
    /// How the camera views tile the latent canvas.
    pub layout: CameraLayout,
    /// The action channels' names, in order (for error messages).
    pub channel_names: Vec<String>,
    /// Bound on |x_norm| of executed actions (see [`crate::Episode`]'s ingest).
    pub max_normalized_abs: f32,
}

impl ModelSpec {
    /// The transformer's config, known before the weights load (the preset's table, or the
    /// checkpoint's `transformer/config.json`), with the run config checked against it.
    pub fn wan_config(&self) -> Result<WanConfig> {
        let wan = match &self.weights {
            Weights::Preset { name, .. } => {
                encoder_preset(name)?;
                wam_preset(name)?.config()
            }
            Weights::Dir { dir, .. } => {
                let path = fare_wam::transformer_dir(dir).join("config.json");
                if !path.is_file() {
                    return Err(EpisodeError::setting(
                        "dir",
                        format!(
                            "{} has no transformer/config.json: expected a checkpoint in the \
                             reference layout (transformer/, vae/, text_encoder/, tokenizer/), \
                             e.g. one written by `fare init-tiny`",
                            dir.display()
                        ),
                    ));
                }
                WanConfig::from_file(&path)
                    .map_err(|e| EpisodeError::setting("dir", e.to_string()))?
            }
        };
        self.run
            .validate(&wan)
            .map_err(|e| EpisodeError::setting("run", e.to_string()))?;
        Ok(wan)
    }
}

fn wam_preset(name: &str) -> Result<fare_wam::Preset> {
    name.parse()
        .map_err(|e: WamError| EpisodeError::setting("preset", e.to_string()))
}

fn encoder_preset(name: &str) -> Result<fare_encoders::Preset> {
    name.parse()
        .map_err(|e: fare_encoders::EncoderError| EpisodeError::setting("preset", e.to_string()))
}

/// Parses `cpu` / `cuda:N` and opens the device.
pub fn device(name: &str) -> Result<Device> {
    if name == "cpu" {
        return Ok(Device::Cpu);
    }
    let ordinal = name
        .strip_prefix("cuda:")
        .and_then(|n| n.parse::<usize>().ok())
        .ok_or_else(|| EpisodeError::Unavailable(format!("unknown device {name:?}")))?;
    let hint = if cfg!(feature = "cuda") {
        "is there a GPU with that ordinal, and its driver's libcuda.so.1?"
    } else {
        "this binary is built without the `cuda` feature: see scripts/cuda-build.sh"
    };
    Device::new_cuda(ordinal)
        .map_err(|e| EpisodeError::Unavailable(format!("cannot open {name}: {e} ({hint})")))
}

/// The model every episode of a server shares: transformer, observation codec, instruction
/// encoder and the encoded negative prompt. Immutable once loaded; episodes hold their own
/// state ([`crate::Episode`]).
pub struct EpisodeModel {
    pub(crate) model: WorldActionModel,
    pub(crate) encoder: VaeObservationEncoder,
    pub(crate) text: CachedTextEncoder<Arc<dyn TextEncoder>>,
    pub(crate) negative: Tensor,
    pub(crate) channel_names: Vec<String>,
    pub(crate) max_normalized_abs: f32,
    /// Chunks' worth of tokens the cache holds (its attention window), rounded up.
    pub(crate) window_chunks: usize,
}

impl std::fmt::Debug for EpisodeModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeModel")
            .field("layers", &self.model.config().num_layers)
            .field("width", &self.model.config().dim())
            .finish_non_exhaustive()
    }
}

impl EpisodeModel {
    /// Loads (or generates) the weights of `spec` and checks the parts against each other.
    /// `stage` hears what is being done, for a progress display.
    pub fn load(spec: &ModelSpec, stage: &dyn Fn(String)) -> Result<Self> {
        let wan = spec.wan_config()?;
        let dev = device(&spec.device)?;
        let s = spec;
        let (model, encoder, text): (_, _, Arc<dyn TextEncoder>) = match &s.weights {
            Weights::Preset { name, seed } => {
                let wp = wam_preset(name)?;
                let ep = encoder_preset(name)?;
                stage(format!(
                    "generating transformer weights (preset {name}, seed {seed}, {})",
                    s.dtype
                ));
                let t = fare_wam::preset::preset_transformer_as(
                    wp,
                    *seed,
                    &dev,
                    Backend::default_for(&dev),
                    s.dtype,
                )
                .map_err(internal("transformer preset"))?;
                let model =
                    WorldActionModel::new(t, s.run.clone()).map_err(internal("run config"))?;
                stage(format!("generating VAE weights (preset {name})"));
                let (vae, _) = fare_encoders::presets::generate_vae(ep, *seed, &dev)
                    .map_err(internal("VAE preset"))?;
                let encoder = VaeObservationEncoder::new(Arc::new(vae), s.layout.clone())
                    .map_err(internal("camera layout"))?;
                stage(format!("generating umT5 text encoder (preset {name})"));
                let text = fare_encoders::presets::text_encoder(ep, *seed, s.run.text_len, &dev)
                    .map_err(internal("text encoder preset"))?;
                (model, encoder, Arc::new(text))
            }
            Weights::Dir {
                dir,
                text_embeddings,
            } => {
                let unavailable = |what: &str, e: &dyn std::fmt::Display| {
                    EpisodeError::Unavailable(format!("cannot load {what}: {e}"))
                };
                stage(format!(
                    "loading transformer from {} ({})",
                    dir.display(),
                    s.dtype
                ));
                let model = WorldActionModel::load_as(
                    dir,
                    s.run.clone(),
                    &dev,
                    Backend::default_for(&dev),
                    s.dtype,
                )
                .map_err(|e| unavailable("the transformer", &e))?;
                let vae_dir = dir.join("vae");
                stage(format!("loading VAE from {}", vae_dir.display()));
                let vae = fare_encoders::vae::WanVae::from_dir(&vae_dir, &dev)
                    .map_err(|e| unavailable("the VAE", &e))?;
                let encoder = VaeObservationEncoder::new(Arc::new(vae), s.layout.clone())
                    .map_err(|e| unavailable("the camera layout", &e))?;
                let text: Arc<dyn TextEncoder> = match text_embeddings {
                    Some(path) => {
                        stage(format!(
                            "loading precomputed instruction embeddings from {}",
                            path.display()
                        ));
                        Arc::new(
                            PrecomputedTextEncoder::from_file(path, s.run.text_len, &dev)
                                .map_err(|e| unavailable("the text embeddings", &e))?,
                        )
                    }
                    None => {
                        stage(format!(
                            "loading umT5 text encoder from {}",
                            dir.join("text_encoder").display()
                        ));
                        Arc::new(
                            Umt5TextEncoder::from_checkpoint(dir, s.run.text_len, &dev)
                                .map_err(|e| unavailable("the text encoder", &e))?,
                        )
                    }
                };
                (model, encoder, text)
            }
        };
        if text.text_dim() != model.config().text_dim {
            return Err(EpisodeError::Unavailable(format!(
                "the text encoder gives {}-wide embeddings but the transformer's text_dim is {}",
                text.text_dim(),
                model.config().text_dim
            )));
        }
        let (lh, lw) = encoder.latent_size();
        if (lh, lw) != (model.run_config().lat_h, model.run_config().lat_w) {
            return Err(EpisodeError::Unavailable(format!(
                "the camera layout gives a {lh}x{lw} latent canvas but model.run is {}x{}",
                model.run_config().lat_h,
                model.run_config().lat_w
            )));
        }
        let text = CachedTextEncoder::new(text, TEXT_CACHE_ENTRIES);
        stage("encoding the negative prompt".into());
        let negative = text
            .encode(NEGATIVE_PROMPT)
            .map_err(internal("negative prompt"))?;
        Ok(Self {
            window_chunks: s.run.window_chunks(&wan),
            model,
            encoder,
            text,
            negative,
            channel_names: s.channel_names.clone(),
            max_normalized_abs: s.max_normalized_abs,
        })
    }

    /// Chunk records an episode's cache keeps for Prefix replays: the anchors the controller
    /// can still choose (`history_capacity` chunks back) plus one attention window before the
    /// oldest of them, so a replayed prefix starts with the context the model had. The rest
    /// is dropped: an episode's memory is bounded however long it runs.
    pub fn record_limit(&self, history_capacity: usize) -> usize {
        history_capacity + self.window_chunks
    }
}
