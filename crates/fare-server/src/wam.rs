//! The model engine `fare serve` runs: fare-wam's LingBot-VA transformer with fare-encoders'
//! Wan2.2 VAE (streaming) and umT5 text encoder, behind the [`Engine`] boundary.
//!
//! # Per-session state
//! [`WamSession`] holds the session's text conditioning, its committed KV cache (the
//! constructed chunks plus the predicted entries of the chunk last sent), the committed
//! VAE stream, and the chunk last sent (its full action chunk, and whether it was pinned).
//!
//! # One step (DESIGN.md §4)
//! - **Initial frame** (chunk 0): o_0 is encoded as the first frame of a fresh VAE stream
//!   and pinned as latent frame 0 of chunk 0 (action frame 0 pinned to zeros).
//! - **Chunk boundary** (chunk n ≥ 1): the keyframes captured while chunk n−1 ran are
//!   encoded on the session's stream (on a copy: nothing is committed yet) and cache
//!   construction writes them with the executed actions, on a snapshot of the cache: the
//!   [`WamBranch`]. Every hypothesis generates from that one branch:
//!   - `Continue`: the full branch cache;
//!   - `Prefix{anchor}`: the branch cache truncated to chunks `0..=anchor` (replayed from
//!     the chunk records where eviction made truncation inexact), then o_t, encoded as the
//!     first frame of a **restarted** VAE stream, pinned as latent frame 0 of the new chunk
//!     at the position right after the kept prefix (native positions are preserved);
//!   - `Reset`: an empty cache with o_t pinned the same way at frame 0 (the chunk-0 path).
//!
//!   On commit the chosen candidate's cache and VAE stream become the session's; the
//!   losers are dropped and leave no trace.
//! - **Noise** is keyed by the session seed and the [`NoiseKey`] the session asks for (chunk
//!   index and, with `fare.hypothesis_noise = "per_hypothesis"`, the hypothesis) through a
//!   stable hash ([`noise_seed`]), so committing the chosen candidate equals regenerating
//!   it, and no scheduling (speculation, concurrent sessions, hypothesis order) changes an
//!   output.
//! - **Scoring horizon**: with `fare.score_horizon = "common"` a candidate's
//!   `scored_steps` and its imagined horizon frame ([`scored_frames`]) cover what every
//!   hypothesis generates (F-1 latent frames after o_t), so Continue is not judged further
//!   out than Prefix and Reset.
//!
//! # Pinned chunks and the robot
//! A pinned chunk's latent frame 0 is the current observation and its first
//! `action_per_frame` action steps are pinned to zero in the model's normalised space: they
//! are no actions for the robot (their robot-unit values are the quantile mid-range). The
//! response therefore **leaves them out** and says so (`pinned_steps`); the robot executes
//! the rest and reports it, and cache construction puts the pinned steps back in front, as
//! the reference's client does (it skips latent frame 0's actions of the first chunk and
//! hands the model's whole chunk to cache construction). The observation after a pinned
//! chunk carries `(frame_chunk_size − 1) · 4` keyframes (RoboTwin: 4).
//!
//! # Verification frames
//! A candidate's imagined latents are decoded for verification: a pinned candidate's on a
//! fresh decoder stream (its latent frame 0 is o_t encoded as a first frame, so it decodes as
//! one reconstruction frame, then four frames per generated latent frame); Continue's
//! seeded with the last real latent frame (`DecodeSeed::Context`), so it decodes as the
//! continuation it was generated as. ô_{t,1} is the first decoded frame that the model
//! generated (for a pinned candidate the one after the o_t reconstruction), ô_{t,H} the last.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use candle_core::{Device, Tensor};
use fare_encoders::observation::{CameraLayout, ObsStreamState, ObservationEncoder};
use fare_encoders::{
    CachedTextEncoder, DecodeSeed, PrecomputedTextEncoder, TextEncoder, Umt5TextEncoder,
    VaeObservationEncoder,
};
use fare_proto::domain::{ActionChunk, FieldError, HypothesisKind, Keyframe, Observation};
use fare_wam::{ActionChunk as WamActions, WorldActionModel};
use fare_wam::{ChunkRequest, KvCache, NoiseRng, RunConfig, TextCond, WamError, WanConfig};
use image::RgbImage;

use crate::activity::{Activity, ActivitySink};
use crate::config::{Config, ConfigError, ModelSource, RunSettings, ScoreHorizon};
use crate::controller::{ControllerLayout, FareController};
use crate::engine::{
    CacheStats, CandidateSummary, Engine, EngineInfo, HypothesisPlan, ImaginedViews,
    NextObservation, NoiseKey, SessionSpec,
};
use crate::error::EngineError;

/// Instructions whose embeddings are kept (an LRU in front of the text encoder).
pub const TEXT_CACHE_ENTRIES: usize = 64;
/// The VAE's spatial compression: a latent pixel covers this many image pixels per side.
pub const VAE_SPATIAL_FACTOR: u32 = 16;
/// The negative prompt of classifier-free guidance (the reference's empty prompt).
pub const NEGATIVE_PROMPT: &str = "";
/// Instruction of the warm-up pass.
const WARM_UP_INSTRUCTION: &str = "warm up";
/// Grey level of the warm-up pass's synthetic first frame.
const WARM_UP_GREY: u8 = 128;

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_owned(),
        message: message.into(),
    }
}

/// fare-wam's run config from `[model.run]`: every key but `text_len` (the text encoder's)
/// is handed over, so a key fare-wam does not know is named in the error.
pub fn run_config(run: &RunSettings) -> Result<RunConfig, ConfigError> {
    let mut table = toml::Table::try_from(run)
        .map_err(|e| invalid("model.run", format!("cannot convert: {e}")))?;
    table.remove("text_len");
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| invalid("model.run", e.message()))
}

/// The encoder's camera layout for `[cameras]` and the model's latent canvas: the views are
/// resized (bilinearly, as the reference does) to the sizes that tile `lat_h × lat_w`
/// latents. The client sends the `[cameras]` sizes.
pub fn camera_layout(cfg: &Config) -> Result<CameraLayout, ConfigError> {
    let (lh, lw) = (cfg.model.run.lat_h, cfg.model.run.lat_w);
    let views = &cfg.cameras.views;
    let names: Vec<String> = views.iter().map(|v| v.name.clone()).collect();
    let f = VAE_SPATIAL_FACTOR as usize;
    match cfg.cameras.layout.as_str() {
        "robotwin" => {
            let [high, left, right]: [String; 3] = names.try_into().map_err(|n: Vec<String>| {
                invalid(
                    "cameras.views",
                    format!(
                        "the robotwin layout needs exactly 3 cameras (high, left wrist, right \
                         wrist), got {}",
                        n.len()
                    ),
                )
            })?;
            // cam_high is 2/3 of the canvas height; each wrist half its size, side by side.
            if lh % 3 != 0 || lw % 2 != 0 {
                return Err(invalid(
                    "model.run.lat_h",
                    format!(
                        "the robotwin layout needs lat_h divisible by 3 and lat_w even, got \
                         {lh} x {lw}"
                    ),
                ));
            }
            Ok(CameraLayout::RobotwinTShape {
                cameras: [high, left, right],
                height: lh as usize * 2 / 3 * f,
                width: lw as usize * f,
            })
        }
        "side_by_side" => {
            let n = names.len() as u32;
            if n == 0 || lw % n != 0 {
                return Err(invalid(
                    "model.run.lat_w",
                    format!("side_by_side needs lat_w ({lw}) divisible by the {n} cameras"),
                ));
            }
            Ok(CameraLayout::SideBySide {
                cameras: names,
                height: lh as usize * f,
                width: (lw / n) as usize * f,
            })
        }
        other => Err(invalid(
            "cameras.layout",
            format!("unknown layout {other:?}"),
        )),
    }
}

/// A stable 64-bit mix (SplitMix64's finaliser): the same on every machine and release.
const fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The noise seed of one generation: a stable hash of the session seed, the chunk index and
/// the hypothesis kind. Same inputs, same noise, whatever runs around it.
pub fn noise_seed(session_seed: u64, key: NoiseKey) -> u64 {
    let kind = match key.hypothesis {
        HypothesisKind::Continue => 1,
        HypothesisKind::Prefix => 2,
        HypothesisKind::Reset => 3,
    };
    splitmix64(splitmix64(splitmix64(session_seed) ^ key.chunk_index) ^ kind)
}

/// Which decoded frames of an imagined chunk the verification uses: (the first generated
/// frame, for e_q; the frame at the scoring horizon, for p^_q), as indices into the `n`
/// decoded frames of which the first `first_generated` reconstruct o_t.
///
/// With [`ScoreHorizon::Common`] an unpinned candidate (Continue, F latent frames) is judged
/// at the end of its first F-1 latent frames' frames: where a pinned hypothesis, which spends
/// latent frame 0 on o_t, ends. A pinned candidate, and every candidate with
/// [`ScoreHorizon::Full`], is judged at its last frame.
pub fn scored_frames(
    n: usize,
    first_generated: usize,
    pinned: bool,
    frames_per_chunk: usize,
    horizon: ScoreHorizon,
) -> (usize, usize) {
    let generated = n.saturating_sub(first_generated).max(1);
    let f = frames_per_chunk.max(1);
    let scored = match horizon {
        ScoreHorizon::Full => generated,
        ScoreHorizon::Common if pinned || f == 1 => generated,
        ScoreHorizon::Common => (generated * (f - 1) / f).max(1),
    };
    (first_generated, first_generated + scored - 1)
}

/// Where the weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightsSource {
    /// Deterministic random weights of a preset (transformer, VAE, umT5), in memory.
    Preset {
        /// `tiny` or `small`.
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

/// Everything the engine needs from the configuration, resolved and checked.
#[derive(Debug, Clone)]
pub struct WamSettings {
    /// Weights.
    pub source: WeightsSource,
    /// `cpu` or `cuda:N`.
    pub device: String,
    /// fare-wam's chunk procedure.
    pub run: RunConfig,
    /// Padded text length.
    pub text_len: usize,
    /// The encoder's camera layout.
    pub layout: CameraLayout,
    /// Run one chunk through the whole pipeline before reporting SERVING.
    pub warm_up_chunk: bool,
    /// Arms and cameras the controller works with.
    pub controller: ControllerLayout,
    /// Bound on |x_norm| of executed actions (`actions.max_normalized_abs`).
    pub max_normalized_abs: f32,
}

impl WamSettings {
    /// Resolves `[model]`, `[cameras]` and `[actions]`.
    pub fn from_config(cfg: &Config) -> Result<Self, ConfigError> {
        let m = &cfg.model;
        let source = match m.source {
            ModelSource::Preset => WeightsSource::Preset {
                name: m.preset.clone(),
                seed: m.seed,
            },
            ModelSource::Dir => WeightsSource::Dir {
                dir: m.dir.clone(),
                text_embeddings: (!m.text_embeddings.as_os_str().is_empty())
                    .then(|| m.text_embeddings.clone()),
            },
        };
        Ok(Self {
            source,
            device: m.device.clone(),
            run: run_config(&m.run)?,
            text_len: m.run.text_len as usize,
            layout: camera_layout(cfg)?,
            warm_up_chunk: m.warm_up_chunk,
            controller: ControllerLayout::from_config(cfg),
            max_normalized_abs: cfg.actions.max_normalized_abs,
        })
    }

    /// The transformer's config, known before the weights load (preset tables, or the
    /// checkpoint's `transformer/config.json`).
    pub fn wan_config(&self) -> Result<WanConfig, ConfigError> {
        match &self.source {
            WeightsSource::Preset { name, .. } => Ok(wam_preset(name)?.config()),
            WeightsSource::Dir { dir, .. } => {
                let path = transformer_dir(dir).join("config.json");
                if !path.is_file() {
                    return Err(invalid(
                        "model.dir",
                        format!(
                            "{} has no transformer/config.json: expected a checkpoint in the \
                             reference layout (transformer/, vae/, text_encoder/, tokenizer/), \
                             e.g. one written by `fare init-tiny`",
                            dir.display()
                        ),
                    ));
                }
                WanConfig::from_file(&path).map_err(|e| invalid("model.dir", e.to_string()))
            }
        }
    }
}

fn wam_preset(name: &str) -> Result<fare_wam::Preset, ConfigError> {
    name.parse()
        .map_err(|e: WamError| invalid("model.preset", e.to_string()))
}

fn encoder_preset(name: &str) -> Result<fare_encoders::Preset, ConfigError> {
    name.parse()
        .map_err(|e: fare_encoders::EncoderError| invalid("model.preset", e.to_string()))
}

fn transformer_dir(dir: &Path) -> PathBuf {
    if dir.join("transformer").join("config.json").is_file() {
        dir.join("transformer")
    } else {
        dir.to_path_buf()
    }
}

/// Parses `cpu` / `cuda:N`.
pub fn device(name: &str) -> Result<Device, EngineError> {
    if name == "cpu" {
        return Ok(Device::Cpu);
    }
    let ordinal = name
        .strip_prefix("cuda:")
        .and_then(|n| n.parse::<usize>().ok())
        .ok_or_else(|| EngineError::Unavailable(format!("unknown device {name:?}")))?;
    Device::new_cuda(ordinal).map_err(|e| {
        EngineError::Unavailable(format!(
            "cannot open {name}: {e} (is this binary built with the `cuda` feature?)"
        ))
    })
}

/// What warm-up builds.
struct Loaded {
    model: WorldActionModel,
    encoder: VaeObservationEncoder,
    text: CachedTextEncoder<Box<dyn TextEncoder>>,
    negative: Tensor,
}

/// The `fare serve` engine. See the module docs.
pub struct WamEngine {
    info: EngineInfo,
    settings: WamSettings,
    wan: WanConfig,
    loaded: OnceLock<Loaded>,
    loading: Mutex<()>,
    activity: Option<Arc<dyn ActivitySink>>,
    /// Chunks' worth of tokens the cache holds (its attention window), rounded up.
    window_chunks: usize,
}

impl std::fmt::Debug for WamEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WamEngine")
            .field("source", &self.settings.source)
            .field("ready", &self.loaded.get().is_some())
            .finish_non_exhaustive()
    }
}

fn internal(what: &str) -> impl Fn(WamError) -> EngineError + '_ {
    move |e| EngineError::Internal(format!("{what}: {e}"))
}

fn enc_internal(what: &str) -> impl Fn(fare_encoders::EncoderError) -> EngineError + '_ {
    move |e| EngineError::Internal(format!("{what}: {e}"))
}

fn candle_internal(what: &str) -> impl Fn(candle_core::Error) -> EngineError + '_ {
    move |e| EngineError::Internal(format!("{what}: {e}"))
}

impl WamEngine {
    /// An engine for `cfg` (nothing loads until [`Engine::warm_up`]). Fails on a config the
    /// model cannot run (names the key), e.g. a run config that does not fit the checkpoint.
    pub fn new(cfg: &Config, activity: Option<Arc<dyn ActivitySink>>) -> Result<Self, ConfigError> {
        let settings = WamSettings::from_config(cfg)?;
        let wan = settings.wan_config()?;
        settings
            .run
            .validate(&wan)
            .map_err(|e| invalid("model.run", e.to_string()))?;
        let capacity = settings.run.cache_capacity_tokens(&wan);
        if capacity < settings.run.video_tokens_per_chunk(&wan) {
            return Err(invalid(
                "model.run.attn_window",
                format!("the cache ({capacity} tokens) cannot hold one chunk's video"),
            ));
        }
        if let WeightsSource::Preset { name, .. } = &settings.source {
            encoder_preset(name)?;
        }
        let mut info = EngineInfo::from_config(cfg);
        let run = &settings.run;
        let tokens = run.video_tokens_per_chunk(&wan) + run.action_tokens_per_chunk();
        info.model.layers = wan.num_layers as u32;
        info.model.width = wan.dim() as u32;
        info.model.heads = wan.num_attention_heads as u32;
        info.model.kv_bytes_per_chunk =
            (wan.num_layers * 2 * tokens * wan.dim() * 4 * run.cache_rows()) as u64;
        let window_chunks = settings
            .run
            .cache_capacity_tokens(&wan)
            .div_ceil(tokens.max(1));
        Ok(Self {
            info,
            settings,
            wan,
            loaded: OnceLock::new(),
            loading: Mutex::new(()),
            activity,
            window_chunks,
        })
    }

    /// Chunk records a session's cache keeps for Prefix replays: the anchors the controller
    /// can still choose (`fare.history_capacity` chunks back) plus one attention window
    /// before the oldest of them, so a replayed prefix starts with the context the model had.
    /// The rest is dropped: a session's memory is bounded however long the episode runs.
    pub fn record_limit(&self, history_capacity: u32) -> usize {
        history_capacity as usize + self.window_chunks
    }

    /// The resolved settings.
    pub fn settings(&self) -> &WamSettings {
        &self.settings
    }

    fn stage(&self, stage: String) {
        tracing::info!("{stage}");
        if let Some(a) = &self.activity {
            a.report(Activity::WarmUp { stage });
        }
    }

    fn loaded(&self) -> Result<&Loaded, EngineError> {
        self.loaded.get().ok_or_else(|| {
            EngineError::Unavailable("the model is not loaded yet (warming up)".into())
        })
    }

    /// The model, once loaded (benchmarks and tools).
    pub fn model(&self) -> Option<&WorldActionModel> {
        self.loaded.get().map(|l| &l.model)
    }

    fn load(&self) -> Result<Loaded, EngineError> {
        let dev = device(&self.settings.device)?;
        let s = &self.settings;
        let (model, encoder, text): (_, _, Box<dyn TextEncoder>) = match &s.source {
            WeightsSource::Preset { name, seed } => {
                let cfg_err = |e: ConfigError| EngineError::Unavailable(e.to_string());
                let wp = wam_preset(name).map_err(cfg_err)?;
                let ep = encoder_preset(name).map_err(cfg_err)?;
                self.stage(format!(
                    "generating transformer weights (preset {name}, seed {seed})"
                ));
                let t = fare_wam::preset::preset_transformer(wp, *seed, &dev)
                    .map_err(internal("transformer preset"))?;
                let model =
                    WorldActionModel::new(t, s.run.clone()).map_err(internal("run config"))?;
                self.stage(format!("generating VAE weights (preset {name})"));
                let (vae, _) = fare_encoders::presets::generate_vae(ep, *seed, &dev)
                    .map_err(enc_internal("VAE preset"))?;
                let encoder = VaeObservationEncoder::new(Arc::new(vae), s.layout.clone())
                    .map_err(enc_internal("camera layout"))?;
                self.stage(format!("generating umT5 text encoder (preset {name})"));
                let text = fare_encoders::presets::text_encoder(ep, *seed, s.text_len, &dev)
                    .map_err(enc_internal("text encoder preset"))?;
                (model, encoder, Box::new(text))
            }
            WeightsSource::Dir {
                dir,
                text_embeddings,
            } => {
                let unavailable = |what: &str, e: &dyn std::fmt::Display| {
                    EngineError::Unavailable(format!("cannot load {what}: {e}"))
                };
                self.stage(format!("loading transformer from {}", dir.display()));
                let model = WorldActionModel::load(dir, s.run.clone(), &dev)
                    .map_err(|e| unavailable("the transformer", &e))?;
                let vae_dir = dir.join("vae");
                self.stage(format!("loading VAE from {}", vae_dir.display()));
                let vae = fare_encoders::vae::WanVae::from_dir(&vae_dir, &dev)
                    .map_err(|e| unavailable("the VAE", &e))?;
                let encoder = VaeObservationEncoder::new(Arc::new(vae), s.layout.clone())
                    .map_err(|e| unavailable("the camera layout", &e))?;
                let text: Box<dyn TextEncoder> = match text_embeddings {
                    Some(path) => {
                        self.stage(format!(
                            "loading precomputed instruction embeddings from {}",
                            path.display()
                        ));
                        Box::new(
                            PrecomputedTextEncoder::from_file(path, s.text_len, &dev)
                                .map_err(|e| unavailable("the text embeddings", &e))?,
                        )
                    }
                    None => {
                        self.stage(format!(
                            "loading umT5 text encoder from {}",
                            dir.join("text_encoder").display()
                        ));
                        Box::new(
                            Umt5TextEncoder::from_checkpoint(dir, s.text_len, &dev)
                                .map_err(|e| unavailable("the text encoder", &e))?,
                        )
                    }
                };
                (model, encoder, text)
            }
        };
        if text.text_dim() != model.config().text_dim {
            return Err(EngineError::Unavailable(format!(
                "the text encoder gives {}-wide embeddings but the transformer's text_dim is {}",
                text.text_dim(),
                model.config().text_dim
            )));
        }
        let (lh, lw) = encoder.latent_size();
        if (lh, lw) != (model.run_config().lat_h, model.run_config().lat_w) {
            return Err(EngineError::Unavailable(format!(
                "the camera layout gives a {lh}x{lw} latent canvas but model.run is {}x{}",
                model.run_config().lat_h,
                model.run_config().lat_w
            )));
        }
        let text = CachedTextEncoder::new(text, TEXT_CACHE_ENTRIES);
        self.stage("encoding the negative prompt".into());
        let negative = text
            .encode(NEGATIVE_PROMPT)
            .map_err(enc_internal("negative prompt"))?;
        Ok(Loaded {
            model,
            encoder,
            text,
            negative,
        })
    }

    /// One chunk through encode, generation and decoding, on a throw-away session.
    fn warm_up_pass(&self) -> Result<(), EngineError> {
        let spec = SessionSpec {
            id: "warm-up".into(),
            instruction: WARM_UP_INSTRUCTION.into(),
            seed: 0,
            goal: None,
            fare: crate::config::Config::embedded()
                .map_err(|e| EngineError::Internal(e.to_string()))?
                .fare,
        };
        let session = self.open_session(&spec)?;
        let views = self
            .info
            .cameras
            .iter()
            .map(|c| RgbImage::from_pixel(c.width, c.height, image::Rgb([WARM_UP_GREY; 3])))
            .collect();
        let obs = Observation {
            keyframes: Arc::new(vec![Keyframe {
                views,
                capture_time_s: 0.0,
            }]),
            executed_actions: None,
            robot_state: None,
            client_progress: None,
            expected_chunk_index: None,
        };
        let branch = self.ingest(&session, &obs)?;
        let key = NoiseKey {
            chunk_index: 0,
            hypothesis: HypothesisKind::Continue,
        };
        let c = self.generate(&branch, HypothesisPlan::Continue, key)?;
        self.imagined_views(&c)?;
        Ok(())
    }

    fn frames(obs: &Observation) -> Vec<Vec<RgbImage>> {
        obs.keyframes.iter().map(|k| k.views.clone()).collect()
    }

    fn check_frames(&self, got: usize, want: usize, what: &str) -> Result<(), EngineError> {
        if got == want {
            Ok(())
        } else {
            Err(EngineError::Internal(format!(
                "{what}: expected {want} latent frames, the encoder gave {got}"
            )))
        }
    }
}

/// Rejects executed actions whose quantile-normalised value (the model's input, computed in
/// f32 by fare-wam) is not finite or lies outside `±bound`: a finite but huge value (1e38)
/// overflows the normalisation and would poison the session's cache with NaN. The error
/// names the wire field `observation.executed_actions.data[i]` with its step and channel.
pub fn check_executed_actions(
    run: &RunConfig,
    channels: &[crate::engine::ActionChannelInfo],
    executed: &ActionChunk,
    bound: f32,
) -> Result<(), FieldError> {
    for (i, &x) in executed.data.iter().enumerate() {
        let ch = i % executed.channels.max(1);
        let Some(&c) = run.used_action_channel_ids.get(ch) else {
            return Err(FieldError::new(
                "observation.executed_actions.channels",
                format!(
                    "expected {} channels, got {}",
                    run.used_action_channel_ids.len(),
                    executed.channels
                ),
            ));
        };
        let (q01, q99) = (run.norm_q01[c], run.norm_q99[c]);
        // The same arithmetic as fare-wam's ActionCodec::normalize, in f32.
        let range = q99 - q01 + fare_wam::actions::QUANTILE_EPS;
        let norm = (x - q01) / range * 2.0 - 1.0;
        if !(norm.is_finite() && norm.abs() <= bound) {
            let name = channels.get(ch).map_or("?", |c| c.name.as_str());
            return Err(FieldError::new(
                format!("observation.executed_actions.data[{i}]"),
                format!(
                    "step {}, channel {ch} ({name}): {x} normalises to {norm} with the model's \
                     quantiles (q01 {q01}, q99 {q99}); |normalised| must be <= {bound} \
                     (actions.max_normalized_abs)",
                    i / executed.channels.max(1)
                ),
            ));
        }
    }
    Ok(())
}

/// The chunk last sent to the robot, awaiting its observation.
#[derive(Debug, Clone)]
struct SentChunk {
    /// The whole generated chunk in robot units (pinned steps included).
    actions: WamActions,
    /// Whether latent frame 0 was pinned.
    pinned: bool,
}

/// A session's committed state.
pub struct WamSession {
    seed: u64,
    /// `fare.score_horizon`.
    horizon: ScoreHorizon,
    text: Arc<TextCond>,
    cache: KvCache,
    stream: ObsStreamState,
    sent: Option<SentChunk>,
}

impl std::fmt::Debug for WamSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WamSession")
            .field("chunks", &self.cache.num_chunks())
            .field("frame_st_id", &self.cache.frame_st_id())
            .finish_non_exhaustive()
    }
}

impl WamSession {
    /// The committed KV cache (tests check its shape against the decisions).
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }
}

/// o_t as the first frame of a restarted VAE stream.
type Restart = Result<(Tensor, ObsStreamState), EngineError>;

/// The session plus one ingested observation (immutable; hypotheses branch from it).
pub struct WamBranch {
    seed: u64,
    horizon: ScoreHorizon,
    text: Arc<TextCond>,
    /// The cache after cache construction of the executed chunk (empty on the first frame).
    cache: KvCache,
    /// The VAE stream after this observation.
    stream: ObsStreamState,
    /// o_t.
    current: Vec<RgbImage>,
    /// Chunk 0: o_0's latent, pinned by Continue.
    initial: Option<Tensor>,
    /// The last real latent frame (decode context of Continue's imagined frames).
    last_real: Option<Tensor>,
    /// o_t encoded as a first frame, made on first use by Prefix or Reset.
    restart: OnceLock<Restart>,
}

/// One generated hypothesis.
pub struct WamCandidate {
    summary: CandidateSummary,
    cache: KvCache,
    stream: ObsStreamState,
    pred_latents: Tensor,
    actions: WamActions,
    pinned: bool,
    decode_context: Option<Tensor>,
    horizon: ScoreHorizon,
}

impl WamCandidate {
    /// The candidate's cache (predicted entries of its chunk included).
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }
}

fn to_domain(a: &WamActions, skip_steps: usize) -> ActionChunk {
    let steps = a.steps.saturating_sub(skip_steps);
    ActionChunk {
        data: a.data[skip_steps * a.channels..].to_vec(),
        steps,
        channels: a.channels,
    }
}

impl Engine for WamEngine {
    type Session = WamSession;
    type Branch = WamBranch;
    type Candidate = WamCandidate;
    type Controller = FareController;

    fn info(&self) -> &EngineInfo {
        &self.info
    }

    fn warm_up(&self) -> Result<(), EngineError> {
        let _guard = self
            .loading
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if self.loaded.get().is_none() {
            let loaded = self.load();
            let loaded = match loaded {
                Ok(l) => l,
                Err(e) => {
                    if let Some(a) = &self.activity {
                        a.report(Activity::WarmUpDone);
                    }
                    return Err(e);
                }
            };
            let _ = self.loaded.set(loaded);
        }
        let result = if self.settings.warm_up_chunk {
            self.stage("warm-up pass: one chunk through encode, generate, decode".into());
            self.warm_up_pass()
        } else {
            Ok(())
        };
        if let Some(a) = &self.activity {
            a.report(Activity::WarmUpDone);
        }
        result
    }

    fn open_session(&self, spec: &SessionSpec) -> Result<WamSession, EngineError> {
        let l = self.loaded()?;
        let cond = l.text.encode(&spec.instruction).map_err(|e| {
            EngineError::Invalid(FieldError::new(
                "instruction",
                format!("the text encoder rejects it: {e}"),
            ))
        })?;
        let text = l
            .model
            .prepare_text(&cond, Some(&l.negative))
            .map_err(internal("text conditioning"))?;
        Ok(WamSession {
            seed: spec.seed,
            horizon: spec.fare.score_horizon,
            text: Arc::new(text),
            cache: l
                .model
                .new_cache()
                .with_record_limit(self.record_limit(spec.fare.history_capacity)),
            stream: l.encoder.new_stream(),
            sent: None,
        })
    }

    fn controller(&self, spec: &SessionSpec) -> Result<FareController, EngineError> {
        FareController::new(&spec.fare, &self.settings.controller)
    }

    fn ingest(&self, s: &WamSession, obs: &Observation) -> Result<WamBranch, EngineError> {
        let l = self.loaded()?;
        let current = obs.current().views.clone();
        let frames = Self::frames(obs);
        match (&obs.executed_actions, &s.sent) {
            (None, None) => {
                // The initial frame: a fresh stream, o_0 pinned by chunk 0.
                let mut stream = l.encoder.new_stream();
                let latent = l
                    .encoder
                    .encode(&mut stream, &frames)
                    .map_err(enc_internal("encoding the first observation"))?;
                self.check_frames(latent.dim(2).unwrap_or(0), 1, "first observation")?;
                Ok(WamBranch {
                    seed: s.seed,
                    horizon: s.horizon,
                    text: s.text.clone(),
                    cache: s.cache.clone(),
                    stream,
                    current,
                    initial: Some(latent.clone()),
                    last_real: Some(latent),
                    restart: OnceLock::new(),
                })
            }
            (Some(executed), Some(sent)) => {
                let run = l.model.run_config();
                check_executed_actions(
                    run,
                    &self.info.channels,
                    executed,
                    self.settings.max_normalized_abs,
                )?;
                let mut stream = s.stream.clone();
                let real = l
                    .encoder
                    .encode(&mut stream, &frames)
                    .map_err(enc_internal("encoding the keyframes"))?;
                let f_real = real.dim(2).map_err(candle_internal("real latents"))?;
                let want = run.frame_chunk_size - usize::from(sent.pinned);
                self.check_frames(f_real, want, "keyframes")?;
                // A pinned chunk's pinned steps were never sent; cache construction gets the
                // model's values for them in front of what the robot executed.
                let pinned_steps = if sent.pinned { run.action_per_frame } else { 0 };
                let mut data = sent.actions.data[..pinned_steps * sent.actions.channels].to_vec();
                data.extend_from_slice(&executed.data);
                let executed =
                    WamActions::new(data, pinned_steps + executed.steps, executed.channels)
                        .map_err(|e| match e {
                            WamError::InvalidArgument { field, message } => EngineError::Invalid(
                                FieldError::new(format!("observation.executed_{field}"), message),
                            ),
                            e => EngineError::Internal(e.to_string()),
                        })?;
                let mut cache = s.cache.clone();
                l.model
                    .construct_cache(&mut cache, &s.text, &real, &executed)
                    .map_err(internal("cache construction"))?;
                let last_real = real
                    .narrow(2, f_real - 1, 1)
                    .map_err(candle_internal("last real latent"))?;
                Ok(WamBranch {
                    seed: s.seed,
                    horizon: s.horizon,
                    text: s.text.clone(),
                    cache,
                    stream,
                    current,
                    initial: None,
                    last_real: Some(last_real),
                    restart: OnceLock::new(),
                })
            }
            (None, Some(_)) => Err(EngineError::FailedPrecondition(
                "the session is past its initial frame: observations need executed_actions".into(),
            )),
            (Some(_), None) => Err(EngineError::FailedPrecondition(
                "the session has not started: the first observation is the initial frame".into(),
            )),
        }
    }

    fn generate(
        &self,
        b: &WamBranch,
        plan: HypothesisPlan,
        noise: NoiseKey,
    ) -> Result<WamCandidate, EngineError> {
        let l = self.loaded()?;
        let model = &l.model;
        let restart = || -> Result<(Tensor, ObsStreamState), EngineError> {
            if let Some(initial) = &b.initial {
                // Chunk 0: the stream already starts at o_0.
                return Ok((initial.clone(), b.stream.clone()));
            }
            b.restart
                .get_or_init(|| {
                    let mut stream = l.encoder.new_stream();
                    let latent = l
                        .encoder
                        .encode(&mut stream, std::slice::from_ref(&b.current))
                        .map_err(enc_internal("encoding o_t as a first frame"))?;
                    Ok((latent, stream))
                })
                .clone()
        };
        let (mut cache, first, stream) = match plan {
            HypothesisPlan::Continue => (b.cache.clone(), b.initial.clone(), b.stream.clone()),
            HypothesisPlan::Prefix { anchor } => {
                let n = b.cache.num_chunks();
                let keep = usize::try_from(anchor).unwrap_or(usize::MAX);
                if keep >= n {
                    return Err(EngineError::FailedPrecondition(format!(
                        "prefix anchor {anchor} is not in the cache ({n} chunks)"
                    )));
                }
                let first = b.cache.first_record_chunk();
                let cache = if b.cache.truncation_is_exact(keep) && keep >= first {
                    let mut c = b.cache.clone();
                    c.truncate(keep).map_err(internal("truncation"))?;
                    c
                } else {
                    // Tokens of the kept prefix were evicted: rebuild it natively from the
                    // records kept (all of them while the episode is shorter than the record
                    // limit; else from the oldest kept, at its native positions).
                    if keep < first {
                        return Err(EngineError::FailedPrecondition(format!(
                            "prefix anchor {anchor} is older than the records kept (from chunk \
                             {first} on; fare.history_capacity bounds them)"
                        )));
                    }
                    let records = &b.cache.records()[..=keep - first];
                    let mut c = b.cache.empty_at(first, records[0].frame_start);
                    for r in records {
                        model
                            .construct_cache(&mut c, &b.text, &r.latents, &r.executed)
                            .map_err(internal("prefix replay"))?;
                    }
                    c
                };
                let (latent, stream) = restart()?;
                (cache, Some(latent), stream)
            }
            HypothesisPlan::Reset => {
                let (latent, stream) = restart()?;
                let cache = model.new_cache().with_record_limit(b.cache.record_limit());
                (cache, Some(latent), stream)
            }
        };
        let kept_chunks = cache.num_chunks() as u64;
        let mut rng = NoiseRng::new(noise_seed(b.seed, noise));
        let chunk_noise = model.sample_noise(&mut rng).map_err(internal("noise"))?;
        let out = model
            .generate_chunk(
                &mut cache,
                &b.text,
                ChunkRequest {
                    first_frame: first.as_ref(),
                    noise: &chunk_noise,
                },
            )
            .map_err(internal("generation"))?;
        let pinned = first.is_some();
        let run = model.run_config();
        let pinned_steps = if pinned { run.action_per_frame } else { 0 };
        let actions = to_domain(&out.actions, pinned_steps);
        let pinned_actions = out.actions.data[..pinned_steps * out.actions.channels].to_vec();
        // m_q's steps: with the common horizon, those of the F-1 latent frames a pinned
        // hypothesis generates (the first steps of an unpinned Continue).
        let scored_steps = match b.horizon {
            ScoreHorizon::Full => actions.steps,
            ScoreHorizon::Common => {
                let common = run.frame_chunk_size.saturating_sub(1).max(1) * run.action_per_frame;
                actions.steps.min(common)
            }
        };
        Ok(WamCandidate {
            summary: CandidateSummary {
                plan,
                actions,
                kept_chunks,
                pinned_steps: pinned_steps as u32,
                scored_steps: scored_steps as u32,
                pinned_actions,
            },
            cache,
            stream,
            pred_latents: out.pred_latents,
            actions: out.actions,
            pinned,
            decode_context: if pinned { None } else { b.last_real.clone() },
            horizon: b.horizon,
        })
    }

    fn summary<'c>(&self, c: &'c WamCandidate) -> &'c CandidateSummary {
        &c.summary
    }

    fn imagined_views(&self, c: &WamCandidate) -> Result<ImaginedViews, EngineError> {
        let l = self.loaded()?;
        let seed = match &c.decode_context {
            Some(ctx) => DecodeSeed::Context(ctx),
            None => DecodeSeed::Fresh,
        };
        let mut frames = l
            .encoder
            .decode(&c.pred_latents, seed)
            .map_err(enc_internal("decoding imagined frames"))?;
        // A pinned candidate's first decoded frame reconstructs o_t itself.
        let first_generated = usize::from(c.pinned && c.decode_context.is_none());
        if frames.len() <= first_generated {
            return Err(EngineError::Internal(format!(
                "the decoder gave {} frames for the imagined chunk",
                frames.len()
            )));
        }
        let f = l.model.run_config().frame_chunk_size;
        let (first, horizon) = scored_frames(frames.len(), first_generated, c.pinned, f, c.horizon);
        let horizon = frames[horizon].clone();
        let first = frames.swap_remove(first);
        Ok(ImaginedViews { first, horizon })
    }

    fn commit(
        &self,
        s: &mut WamSession,
        _branch: Arc<WamBranch>,
        c: WamCandidate,
    ) -> Result<CacheStats, EngineError> {
        s.cache = c.cache;
        s.stream = c.stream;
        s.sent = Some(SentChunk {
            actions: c.actions,
            pinned: c.pinned,
        });
        Ok(self.cache_stats(s))
    }

    fn cache_stats(&self, s: &WamSession) -> CacheStats {
        // What the cache holds (the chunk last sent included, by its predicted entries), not
        // how many chunks the episode has had.
        CacheStats {
            chunks: s.cache.held_chunks() as u64,
            bytes: s.cache.bytes() as u64,
        }
    }

    fn next_observation(&self, s: &WamSession) -> NextObservation {
        match &s.sent {
            None => NextObservation::INITIAL,
            Some(sent) => self.info.next_after(sent.pinned),
        }
    }
}

impl WamEngine {
    /// The transformer config (known before loading).
    pub fn wan_config(&self) -> &WanConfig {
        &self.wan
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{HypothesisNoise, ServeArgs};

    /// `config/tiny.toml` over the embedded default.
    fn tiny_config() -> Config {
        Config::from_layers(
            Some(("tiny.toml", include_str!("../../../config/tiny.toml"))),
            &ServeArgs::default(),
        )
        .unwrap()
    }

    fn spec(cfg: &Config, seed: u64) -> SessionSpec {
        SessionSpec {
            id: "t".into(),
            instruction: "put the red block on the green pad".into(),
            seed,
            goal: None,
            fare: cfg.fare.clone(),
        }
    }

    fn keyframe(info: &EngineInfo, v: u8) -> Keyframe {
        Keyframe {
            views: info
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| {
                    RgbImage::from_fn(c.width, c.height, |x, y| {
                        image::Rgb([v, (x * 4) as u8, (y * 4 + i as u32 * 40) as u8])
                    })
                })
                .collect(),
            capture_time_s: 0.0,
        }
    }

    /// An observation asking for what `next` says, views shaded `v`.
    fn obs(info: &EngineInfo, next: NextObservation, v: u8) -> Observation {
        let channels = info.channels.len();
        Observation {
            keyframes: Arc::new(
                (0..next.keyframes)
                    .map(|i| keyframe(info, v + i as u8))
                    .collect(),
            ),
            executed_actions: (next.action_steps > 0).then(|| ActionChunk {
                data: vec![0.05; next.action_steps * channels],
                steps: next.action_steps,
                channels,
            }),
            robot_state: None,
            client_progress: None,
            expected_chunk_index: None,
        }
    }

    fn key(chunk_index: u64, hypothesis: HypothesisKind) -> NoiseKey {
        NoiseKey {
            chunk_index,
            hypothesis,
        }
    }

    fn warm_tiny() -> (Config, WamEngine) {
        let cfg = tiny_config();
        let e = WamEngine::new(&cfg, None).unwrap();
        e.warm_up().unwrap();
        (cfg, e)
    }

    /// Runs `n` Continue chunks; returns the session.
    fn run_continue(e: &WamEngine, s: &mut WamSession, from: u64, n: u64) {
        for k in from..from + n {
            let next = e.next_observation(s);
            let b = Arc::new(e.ingest(s, &obs(e.info(), next, 10 + k as u8)).unwrap());
            let c = e
                .generate(
                    &b,
                    HypothesisPlan::Continue,
                    key(k, HypothesisKind::Continue),
                )
                .unwrap();
            e.commit(s, b, c).unwrap();
        }
    }

    #[test]
    fn chunk_zero_is_pinned_and_later_chunks_are_full() {
        let (cfg, e) = warm_tiny();
        let info = e.info().clone();
        let mut s = e.open_session(&spec(&cfg, 1)).unwrap();
        assert_eq!(e.next_observation(&s), NextObservation::INITIAL);
        assert_eq!(e.cache_stats(&s).chunks, 0);
        let b = Arc::new(
            e.ingest(&s, &obs(&info, NextObservation::INITIAL, 0))
                .unwrap(),
        );
        let c = e
            .generate(
                &b,
                HypothesisPlan::Continue,
                key(0, HypothesisKind::Continue),
            )
            .unwrap();
        // Tiny: 2 latent frames x 4 actions; the pinned frame's 4 steps are left out.
        let sum = e.summary(&c).clone();
        assert_eq!((sum.pinned_steps, sum.actions.steps), (4, 4));
        assert_eq!(sum.actions.channels, 16);
        assert!(sum.actions.data.iter().all(|v| v.is_finite()));
        assert_eq!(sum.kept_chunks, 0);
        let stats = e.commit(&mut s, b, c).unwrap();
        assert_eq!(stats.chunks, 1);
        // After a pinned chunk: one latent frame of keyframes (4) and of actions (4).
        let next = e.next_observation(&s);
        assert_eq!(
            next,
            NextObservation {
                keyframes: 4,
                action_steps: 4
            }
        );
        assert_eq!(info.next_after(true), next);
        let b = Arc::new(e.ingest(&s, &obs(&info, next, 1)).unwrap());
        assert_eq!(b.cache.num_chunks(), 1);
        // Cache construction wrote the pinned frame plus one real latent frame.
        assert_eq!(b.cache.frame_st_id(), 2);
        assert_eq!(b.cache.records()[0].executed.steps, 8);
        // The session itself is untouched by ingest.
        assert_eq!(s.cache().num_chunks(), 0);
        let c = e
            .generate(
                &b,
                HypothesisPlan::Continue,
                key(1, HypothesisKind::Continue),
            )
            .unwrap();
        let sum = e.summary(&c).clone();
        assert_eq!(
            (sum.pinned_steps, sum.actions.steps, sum.kept_chunks),
            (0, 8, 1)
        );
        e.commit(&mut s, b, c).unwrap();
        assert_eq!(
            e.next_observation(&s),
            NextObservation {
                keyframes: 8,
                action_steps: 8
            }
        );
        assert_eq!(e.cache_stats(&s).chunks, 2);
        assert!(e.cache_stats(&s).bytes > 0);
        // A wrong keyframe count never reaches the VAE unnoticed.
        let bad = obs(
            &info,
            NextObservation {
                keyframes: 4,
                action_steps: 8,
            },
            3,
        );
        assert!(matches!(e.ingest(&s, &bad), Err(EngineError::Internal(_))));
    }

    #[test]
    fn huge_executed_actions_are_rejected_naming_the_field_and_change_nothing() {
        let (cfg, e) = warm_tiny();
        let info = e.info().clone();
        let mut s = e.open_session(&spec(&cfg, 4)).unwrap();
        run_continue(&e, &mut s, 0, 1);
        let next = e.next_observation(&s);
        let stats = e.cache_stats(&s);
        for (i, bad) in [(5usize, 1e38f32), (17, -1e38), (2, 100.0)] {
            let mut o = obs(&info, next, 30);
            o.executed_actions.as_mut().unwrap().data[i] = bad;
            match e.ingest(&s, &o) {
                Err(EngineError::Invalid(f)) => {
                    assert_eq!(f.field, format!("observation.executed_actions.data[{i}]"));
                    let (step, ch) = (i / 16, i % 16);
                    assert!(
                        f.message
                            .starts_with(&format!("step {step}, channel {ch} (")),
                        "{}",
                        f.message
                    );
                    assert!(
                        f.message.contains("actions.max_normalized_abs"),
                        "{}",
                        f.message
                    );
                }
                Err(other) => panic!("{other:?}"),
                Ok(_) => panic!("{bad} at data[{i}] was accepted"),
            }
        }
        assert_eq!(e.cache_stats(&s), stats);
        // In range (inside 10x the quantile span): accepted, and the session goes on finite.
        let mut o = obs(&info, next, 30);
        o.executed_actions.as_mut().unwrap().data[2] = 0.5;
        let b = Arc::new(e.ingest(&s, &o).unwrap());
        let c = e
            .generate(
                &b,
                HypothesisPlan::Continue,
                key(1, HypothesisKind::Continue),
            )
            .unwrap();
        assert!(c.summary.actions.data.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn hypotheses_branch_from_one_snapshot_and_are_deterministic() {
        let (cfg, e) = warm_tiny();
        let mut s = e.open_session(&spec(&cfg, 5)).unwrap();
        run_continue(&e, &mut s, 0, 3);
        let next = e.next_observation(&s);
        let b = Arc::new(e.ingest(&s, &obs(e.info(), next, 90)).unwrap());
        assert_eq!(b.cache.num_chunks(), 3);
        let cont = e
            .generate(
                &b,
                HypothesisPlan::Continue,
                key(3, HypothesisKind::Continue),
            )
            .unwrap();
        let prefix = e
            .generate(
                &b,
                HypothesisPlan::Prefix { anchor: 0 },
                key(3, HypothesisKind::Prefix),
            )
            .unwrap();
        let reset = e
            .generate(&b, HypothesisPlan::Reset, key(3, HypothesisKind::Reset))
            .unwrap();
        // The branch is shared and unchanged.
        assert_eq!(b.cache.num_chunks(), 3);
        assert_eq!(
            [
                cont.summary.kept_chunks,
                prefix.summary.kept_chunks,
                reset.summary.kept_chunks
            ],
            [3, 1, 0]
        );
        assert_eq!(
            [
                cont.summary.pinned_steps,
                prefix.summary.pinned_steps,
                reset.summary.pinned_steps
            ],
            [0, 4, 4]
        );
        assert_ne!(cont.summary.actions, reset.summary.actions);
        assert_ne!(prefix.summary.actions, reset.summary.actions);
        // Same branch, same key: the same chunk (commit-without-regeneration is exact).
        let again = e
            .generate(&b, HypothesisPlan::Reset, key(3, HypothesisKind::Reset))
            .unwrap();
        assert_eq!(again.summary.actions, reset.summary.actions);
        // Imagined frames come at the layout's camera sizes.
        for c in [&cont, &prefix, &reset] {
            let v = e.imagined_views(c).unwrap();
            let sizes: Vec<(u32, u32)> = v.first.iter().map(|i| i.dimensions()).collect();
            assert_eq!(sizes, vec![(64, 64), (32, 32), (32, 32)]);
            assert_eq!(v.horizon.len(), 3);
        }
        // The common scoring horizon: m_q over the steps every hypothesis sends (the
        // pinned ones send one latent frame's steps, Continue two).
        assert_eq!(cont.summary.actions.steps, 8);
        assert_eq!(prefix.summary.actions.steps, 4);
        for c in [&cont, &prefix, &reset] {
            assert_eq!(c.summary.scored_steps, 4);
        }
        let scored = cont.summary.scored_actions();
        assert_eq!(scored.steps, 4);
        assert_eq!(
            scored.data[..],
            cont.summary.actions.data[..4 * scored.channels]
        );
        // Committing the Prefix: chunks 0..=0 kept, then the new pinned chunk.
        let stats = e.commit(&mut s, b, prefix).unwrap();
        assert_eq!(stats.chunks, 2);
        assert_eq!(e.next_observation(&s), e.info().next_after(true));
        // The episode goes on from the revised history, on the restarted VAE stream.
        let next = e.next_observation(&s);
        let b = Arc::new(e.ingest(&s, &obs(e.info(), next, 120)).unwrap());
        assert_eq!(b.cache.num_chunks(), 2);
        let c = e
            .generate(
                &b,
                HypothesisPlan::Continue,
                key(4, HypothesisKind::Continue),
            )
            .unwrap();
        assert_eq!(e.commit(&mut s, b, c).unwrap().chunks, 3);
        // An anchor beyond the history is a precondition failure, not a panic.
        let next = e.next_observation(&s);
        let b = e.ingest(&s, &obs(e.info(), next, 130)).unwrap();
        assert!(matches!(
            e.generate(
                &b,
                HypothesisPlan::Prefix { anchor: 9 },
                key(5, HypothesisKind::Prefix)
            ),
            Err(EngineError::FailedPrecondition(_))
        ));
    }

    #[test]
    fn same_seed_same_session_outputs() {
        let (cfg, e) = warm_tiny();
        let run = |seed| {
            let mut s = e.open_session(&spec(&cfg, seed)).unwrap();
            run_continue(&e, &mut s, 0, 2);
            let next = e.next_observation(&s);
            let b = e.ingest(&s, &obs(e.info(), next, 50)).unwrap();
            e.generate(
                &b,
                HypothesisPlan::Continue,
                key(2, HypothesisKind::Continue),
            )
            .unwrap()
            .summary
            .actions
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }

    #[test]
    fn prefix_after_eviction_rebuilds_the_prefix_by_replay() {
        let (cfg, e) = warm_tiny();
        let mut s = e.open_session(&spec(&cfg, 2)).unwrap();
        // Tiny's cache holds 10 chunks' worth of tokens: 12 chunks evict the oldest.
        run_continue(&e, &mut s, 0, 12);
        let next = e.next_observation(&s);
        let b = e.ingest(&s, &obs(e.info(), next, 200)).unwrap();
        assert!(!b.cache.truncation_is_exact(1));
        let c = e
            .generate(
                &b,
                HypothesisPlan::Prefix { anchor: 1 },
                key(12, HypothesisKind::Prefix),
            )
            .unwrap();
        assert_eq!(c.summary.kept_chunks, 2);
        assert_eq!(c.cache().num_chunks(), 2);
        assert!(c.summary.actions.data.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn chunk_records_are_bounded_by_what_prefix_can_use() {
        let (cfg, e) = warm_tiny();
        let mut sp = spec(&cfg, 6);
        sp.fare.history_capacity = 2;
        // Tiny's cache holds 10 chunks' worth of tokens: 2 + 10 records are kept.
        let limit = e.record_limit(2);
        assert_eq!(limit, 12);
        let mut s = e.open_session(&sp).unwrap();
        run_continue(&e, &mut s, 0, 15);
        // 15 chunks sent, 14 constructed (the last one awaits its observation).
        let c = s.cache();
        assert_eq!(c.num_chunks(), 14);
        assert_eq!(c.records().len(), limit);
        assert_eq!(c.first_record_chunk(), 14 - limit);
        // cache_chunks is what the cache holds (at most its window plus the chunk sent), not
        // the 15 chunks of the episode.
        let held = e.cache_stats(&s).chunks;
        assert_eq!(held, c.held_chunks() as u64);
        assert!((1..=11).contains(&held), "{held}");
        let next = e.next_observation(&s);
        let b = e.ingest(&s, &obs(e.info(), next, 77)).unwrap();
        assert_eq!(b.cache.records().len(), limit);
        // The oldest anchor the controller can still choose (history_capacity chunks back)
        // replays from the records kept, with finite actions.
        assert_eq!(b.cache.num_chunks(), 15);
        let anchor = 15 - 2;
        assert!(!b.cache.truncation_is_exact(anchor as usize));
        let p = e
            .generate(
                &b,
                HypothesisPlan::Prefix { anchor },
                key(15, HypothesisKind::Prefix),
            )
            .unwrap();
        assert_eq!(p.summary.kept_chunks, anchor + 1);
        assert!(p.summary.actions.data.iter().all(|v| v.is_finite()));
        // An anchor older than the records kept is a precondition failure.
        let first = b.cache.first_record_chunk() as u64;
        assert!(matches!(
            e.generate(
                &b,
                HypothesisPlan::Prefix { anchor: first - 1 },
                key(15, HypothesisKind::Prefix)
            ),
            Err(EngineError::FailedPrecondition(_))
        ));
        // Committing the replayed prefix keeps the bound.
        e.commit(&mut s, Arc::new(b), p).unwrap();
        run_continue(&e, &mut s, 16, 3);
        assert!(s.cache().records().len() <= limit);
    }

    #[test]
    fn hypotheses_are_scored_at_the_common_horizon() {
        // Decoded frames of a chunk with two latent frames and 4 frames per latent frame.
        // Continue decoded with context: 8 generated frames [g1..g8]; its common horizon is
        // g4 (the end of latent frame 1), its full horizon g8.
        assert_eq!(scored_frames(8, 0, false, 2, ScoreHorizon::Common), (0, 3));
        assert_eq!(scored_frames(8, 0, false, 2, ScoreHorizon::Full), (0, 7));
        // Prefix / Reset: o_t reconstructed, then g1..g4: both horizons are g4 (index 4),
        // e_q's frame is g1 (index 1), never the reconstruction of o_t.
        for h in [ScoreHorizon::Common, ScoreHorizon::Full] {
            assert_eq!(scored_frames(5, 1, true, 2, h), (1, 4));
        }
        // The same generated frame count from o_t for every hypothesis: g4.
        let (_, c) = scored_frames(8, 0, false, 2, ScoreHorizon::Common);
        let (_, p) = scored_frames(5, 1, true, 2, ScoreHorizon::Common);
        assert_eq!(c + 1, p);
        // Three latent frames per chunk: Continue 12 frames, common horizon g8.
        assert_eq!(scored_frames(12, 0, false, 3, ScoreHorizon::Common), (0, 7));
        // One latent frame per chunk: nothing to shorten.
        assert_eq!(scored_frames(4, 0, false, 1, ScoreHorizon::Common), (0, 3));
    }

    #[test]
    fn shared_noise_keys_every_hypothesis_alike() {
        for h in [
            HypothesisKind::Continue,
            HypothesisKind::Prefix,
            HypothesisKind::Reset,
        ] {
            assert_eq!(
                HypothesisNoise::Shared.key(5, h),
                HypothesisNoise::Shared.key(5, HypothesisKind::Continue)
            );
            assert_eq!(HypothesisNoise::PerHypothesis.key(5, h).hypothesis, h);
        }
        // Continue's noise is the same under both policies (steps without recovery are
        // unchanged by the choice).
        assert_eq!(
            HypothesisNoise::Shared.key(5, HypothesisKind::Continue),
            HypothesisNoise::PerHypothesis.key(5, HypothesisKind::Continue)
        );
        assert_ne!(
            HypothesisNoise::Shared.key(5, HypothesisKind::Prefix),
            HypothesisNoise::Shared.key(6, HypothesisKind::Prefix)
        );
    }

    #[test]
    fn noise_seeds_are_stable_and_distinct() {
        let k = |c, h| NoiseKey {
            chunk_index: c,
            hypothesis: h,
        };
        let a = noise_seed(7, k(3, HypothesisKind::Continue));
        assert_eq!(a, noise_seed(7, k(3, HypothesisKind::Continue)));
        // Pinned value: the hash must never change between releases (recorded seeds).
        assert_eq!(
            noise_seed(0, k(0, HypothesisKind::Continue)),
            splitmix64(splitmix64(splitmix64(0)) ^ 1)
        );
        let all = [
            a,
            noise_seed(7, k(3, HypothesisKind::Prefix)),
            noise_seed(7, k(3, HypothesisKind::Reset)),
            noise_seed(7, k(4, HypothesisKind::Continue)),
            noise_seed(8, k(3, HypothesisKind::Continue)),
        ];
        for i in 0..all.len() {
            for j in 0..i {
                assert_ne!(all[i], all[j]);
            }
        }
    }

    #[test]
    fn robotwin_layout_tiles_the_latent_canvas() {
        let cfg = Config::embedded().unwrap();
        match camera_layout(&cfg).unwrap() {
            CameraLayout::RobotwinTShape {
                cameras,
                height,
                width,
            } => {
                assert_eq!(cameras[0], "cam_high");
                assert_eq!((height, width), (256, 320));
            }
            other => panic!("{other:?}"),
        }
        let mut bad = cfg.clone();
        bad.model.run.lat_h = 25;
        assert!(camera_layout(&bad)
            .unwrap_err()
            .to_string()
            .starts_with("config key model.run.lat_h:"));
        bad = cfg.clone();
        bad.cameras.views.pop();
        assert!(camera_layout(&bad)
            .unwrap_err()
            .to_string()
            .starts_with("config key cameras.views:"));
        bad = cfg;
        bad.cameras.layout = "side_by_side".into();
        bad.model.run.lat_w = 20;
        assert!(camera_layout(&bad)
            .unwrap_err()
            .to_string()
            .starts_with("config key model.run.lat_w:"));
    }

    #[test]
    fn run_config_hands_every_key_over_and_names_unknown_ones() {
        let cfg = Config::embedded().unwrap();
        let run = run_config(&cfg.model.run).unwrap();
        assert_eq!(run, RunConfig::default());
        let mut settings = cfg.model.run.clone();
        settings
            .extra
            .insert("attn_windw".into(), toml::Value::Integer(3));
        let e = run_config(&settings).unwrap_err().to_string();
        assert!(
            e.starts_with("config key model.run:") && e.contains("attn_windw"),
            "{e}"
        );
    }

    #[test]
    fn a_missing_checkpoint_fails_at_construction_naming_the_key() {
        let text = include_str!("../../../config/lingbot-va-robotwin.toml");
        let mut cfg = Config::from_layers(Some(("robotwin", text)), &ServeArgs::default()).unwrap();
        cfg.model.dir = "/nonexistent/lingbot-va".into();
        let e = WamEngine::new(&cfg, None).unwrap_err().to_string();
        assert!(e.starts_with("config key model.dir:"), "{e}");
        assert!(e.contains("/nonexistent/lingbot-va"), "{e}");
        // A run config the preset cannot take is named too.
        let mut cfg = tiny_config();
        cfg.model.run.attn_window = 1;
        let e = WamEngine::new(&cfg, None).unwrap_err().to_string();
        assert!(
            e.starts_with("config key model.run:") && e.contains("attn_window"),
            "{e}"
        );
    }

    #[test]
    fn small_preset_engine_describes_the_model_before_loading() {
        let cfg = Config::embedded().unwrap();
        let e = WamEngine::new(&cfg, None).unwrap();
        let m = &e.info().model;
        assert_eq!((m.layers, m.width, m.heads), (4, 256, 2));
        assert_eq!(m.source, "preset:small");
        // 4 layers x K,V x (240 video + 32 action tokens) x 256 x 4 B x 2 rows (guidance 5).
        assert_eq!(m.kv_bytes_per_chunk, 4 * 2 * 272 * 256 * 4 * 2);
        assert!(matches!(
            e.open_session(&SessionSpec {
                id: "x".into(),
                instruction: "x".into(),
                seed: 0,
                goal: None,
                fare: cfg.fare.clone(),
            }),
            Err(EngineError::Unavailable(_))
        ));
    }
}
