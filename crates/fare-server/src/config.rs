//! Configuration: serde structs for `config/*.toml`, the clap flags of `fare serve`, and the
//! layering default < file < env < flags.
//!
//! The embedded default is `config/default.toml` (compiled in with `include_str!`). A config
//! file given with `--config` (or `FARE_CONFIG`) may set any subset of its keys: it is merged
//! key by key over the default. Then every flag of [`ServeArgs`] that was given, on the
//! command line or through its `FARE_*` environment variable (clap's `env`, so a flag beats
//! its variable), overrides its key. [`Config::validate`] runs last and names the bad key.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use fare_proto::domain::{
    CameraSpec, CounterPolicy, DisplacementMeasure, FareOverrides, GripperMeasure, HypothesisKind,
    PeakPolicy, PrefixProgressPolicy, ResetProgressPolicy,
};
use serde::{Deserialize, Serialize};

/// The embedded default configuration (`config/default.toml`).
pub const DEFAULT_TOML: &str = include_str!("../../../config/default.toml");

/// A configuration error, naming the key or file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A file could not be read.
    #[error("cannot read config file {}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A file is not valid TOML or does not match the schema.
    #[error("config {origin}: {message}")]
    Parse {
        /// Where the text came from (a path or "embedded default").
        origin: String,
        /// The parser's message (it names the key and line).
        message: String,
    },
    /// A value is out of range or inconsistent.
    #[error("config key {key}: {message}")]
    Invalid {
        /// Dotted key, e.g. `server.max_sessions`.
        key: String,
        /// What is wrong.
        message: String,
    },
}

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_owned(),
        message: message.into(),
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// gRPC server, sessions, queues.
    pub server: ServerSection,
    /// Prometheus exporter.
    pub metrics: MetricsSection,
    /// The websocket front end.
    pub websocket: WebsocketSection,
    /// Per-session traces.
    pub trace: TraceSection,
    /// The model and its chunk procedure.
    pub model: ModelSection,
    /// Cameras and their layout on the latent canvas.
    pub cameras: CamerasSection,
    /// Action layout (arms and channels).
    pub actions: ActionsSection,
    /// Progress backends.
    pub progress: ProgressSection,
    /// FaRe controller settings new sessions start from.
    pub fare: FareSettings,
}

/// `[server]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerSection {
    /// Listen address.
    pub bind: SocketAddr,
    /// Most sessions at once.
    pub max_sessions: usize,
    /// Idle seconds before the server closes a session (0: never).
    pub session_idle_timeout_s: u64,
    /// Requests waiting per session.
    pub session_queue_depth: usize,
    /// Blocking engine jobs running at once.
    pub engine_workers: usize,
    /// Steps admitted to the engine beyond the running ones.
    pub engine_queue_depth: usize,
    /// Largest request in bytes.
    pub max_message_bytes: usize,
    /// Grace period on shutdown, seconds.
    pub shutdown_grace_s: u64,
    /// Generate Continue while the progress estimate is in flight.
    pub speculative_continue: bool,
    /// Progress estimates slower than this are invalid for the step.
    pub progress_timeout_ms: u64,
    /// Environment variable holding the API key (auth on when set and non-empty).
    pub api_key_env: String,
    /// `[server.tls]`: TLS for the gRPC listener (off unless both paths are set).
    #[serde(default)]
    pub tls: TlsSection,
    /// `[server.decode]`: bounds on image decoding in request handlers.
    #[serde(default)]
    pub decode: DecodeSection,
}

/// `[server.tls]`: PEM files of the server's certificate chain and private key. Both empty
/// (the default): plaintext gRPC.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsSection {
    /// Certificate chain (PEM), leaf first.
    #[serde(default)]
    pub cert: PathBuf,
    /// Private key (PEM: PKCS#8, PKCS#1 or SEC1).
    #[serde(default)]
    pub key: PathBuf,
}

impl TlsSection {
    /// Whether TLS is on.
    pub fn enabled(&self) -> bool {
        !self.cert.as_os_str().is_empty() || !self.key.as_os_str().is_empty()
    }
}

/// The default of `server.decode.max_concurrent`.
pub const DEFAULT_MAX_CONCURRENT_DECODES: usize = 2;

/// `[server.decode]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecodeSection {
    /// CreateSession goal-image decodes running at once, server-wide; more wait (after
    /// admission, so a refused request decodes nothing).
    #[serde(default = "default_max_concurrent_decodes")]
    pub max_concurrent: usize,
}

fn default_max_concurrent_decodes() -> usize {
    DEFAULT_MAX_CONCURRENT_DECODES
}

impl Default for DecodeSection {
    fn default() -> Self {
        Self {
            max_concurrent: DEFAULT_MAX_CONCURRENT_DECODES,
        }
    }
}

/// `[websocket]`: the LingBot-VA / openpi front end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebsocketSection {
    /// Listen address; empty: off.
    pub bind: String,
    /// Largest message (and frame) accepted, bytes.
    pub max_message_bytes: usize,
}

impl WebsocketSection {
    /// The listen address when the front end is on; the error names the key.
    pub fn addr(&self) -> Result<Option<SocketAddr>, ConfigError> {
        if self.bind.trim().is_empty() {
            return Ok(None);
        }
        self.bind.trim().parse().map(Some).map_err(|e| {
            invalid(
                "websocket.bind",
                format!("{:?} is not host:port: {e}", self.bind),
            )
        })
    }
}

/// `[metrics]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsSection {
    /// Exporter on.
    pub enabled: bool,
    /// Exporter address (HTTP, `/metrics`).
    pub bind: SocketAddr,
}

/// How trace files store camera views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TraceImages {
    /// Each distinct view once as `<sha256>.png`.
    Png,
    /// Only the SHA-256 of the raw RGB8 bytes.
    Hash,
}

/// `[trace]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TraceSection {
    /// Trace folder; empty: tracing off.
    pub dir: PathBuf,
    /// Image storage.
    pub images: TraceImages,
    /// Records buffered per session.
    pub queue_depth: usize,
    /// Size cap of the trace folder in bytes (0: no cap). Beyond it the folders of the oldest
    /// closed sessions are deleted, oldest first, when a session opens or closes; a session
    /// still open is never deleted.
    pub max_bytes: u64,
}

impl TraceSection {
    /// The trace folder when tracing is on.
    pub fn dir(&self) -> Option<&Path> {
        (!self.dir.as_os_str().is_empty()).then_some(self.dir.as_path())
    }
}

/// Where the model weights come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelSource {
    /// Generated in memory from a preset and a seed.
    Preset,
    /// Loaded from a checkpoint folder.
    Dir,
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// Preset or folder.
    pub source: ModelSource,
    /// Preset name (`small`, `tiny` or `bench`).
    pub preset: String,
    /// Seed of the preset's weights.
    pub seed: u64,
    /// Checkpoint folder (for `source = "dir"`).
    pub dir: PathBuf,
    /// `cpu` or `cuda:N`.
    pub device: String,
    /// Precomputed instruction embeddings (safetensors keyed by instruction, `""` the
    /// negative prompt) used instead of the checkpoint's umT5; empty: umT5.
    pub text_embeddings: PathBuf,
    /// Run one chunk through encode, generate and decode before reporting SERVING.
    pub warm_up_chunk: bool,
    /// The chunk procedure.
    pub run: RunSettings,
}

impl ModelSection {
    /// "preset:small", "dir:/models/x": how GetServerInfo names the model source.
    pub fn source_label(&self) -> String {
        match self.source {
            ModelSource::Preset => format!("preset:{}", self.preset),
            ModelSource::Dir => format!("dir:{}", self.dir.display()),
        }
    }
}

/// The smallest trace cap accepted (1 MiB): below it a single session's header and a few
/// chunks would not fit.
pub const MIN_TRACE_BYTES: u64 = 1 << 20;

/// The config file a trained checkpoint folder carries (see [`Config::layered`]).
pub const CHECKPOINT_CONFIG: &str = "fare.toml";

/// The presets fare-wam provides.
pub const PRESETS: [&str; 3] = ["tiny", "small", "bench"];

/// `[model.run]`: the chunk procedure. The fields the server itself needs are typed; the
/// table as a whole is fare-wam's `RunConfig` (any further keys are kept in `extra` and
/// handed over unchanged).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    /// Latent canvas height (latent units).
    pub lat_h: u32,
    /// Latent canvas width.
    pub lat_w: u32,
    /// Latent frames per chunk.
    pub frame_chunk_size: u32,
    /// Actions per latent frame.
    pub action_per_frame: u32,
    /// Video denoising steps.
    pub video_steps: u32,
    /// Video schedule shift.
    pub video_shift: f32,
    /// Action denoising steps.
    pub action_steps: u32,
    /// Action schedule shift.
    pub action_shift: f32,
    /// Video guidance scale.
    pub guidance: f32,
    /// Action guidance scale.
    pub action_guidance: f32,
    /// Attention window (chunks' worth of tokens times two).
    pub attn_window: u32,
    /// Text length in tokens.
    pub text_len: u32,
    /// Canonical channel of each used action channel, in robot order.
    pub used_action_channel_ids: Vec<u32>,
    /// Quantile statistics (30 canonical channels).
    pub norm_q01: Vec<f32>,
    /// Quantile statistics (30 canonical channels).
    pub norm_q99: Vec<f32>,
    /// Keys for fare-wam this crate does not interpret.
    #[serde(flatten)]
    pub extra: toml::Table,
}

impl RunSettings {
    /// Actions per chunk (T).
    pub fn actions_per_chunk(&self) -> usize {
        self.frame_chunk_size as usize * self.action_per_frame as usize
    }
}

/// `[cameras]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CamerasSection {
    /// Canvas layout: `robotwin` or `side_by_side`.
    pub layout: String,
    /// Video frames per latent frame.
    pub temporal_compression: u32,
    /// Cameras in order with their sizes.
    pub views: Vec<CameraSpec>,
}

/// The camera layouts fare-encoders provides.
pub const CAMERA_LAYOUTS: [&str; 2] = ["robotwin", "side_by_side"];

/// One arm's channels in the action layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmLayout {
    /// Arm name.
    pub name: String,
    /// xyz channels.
    pub position: [usize; 3],
    /// Quaternion channels.
    pub quaternion: [usize; 4],
    /// Gripper channel.
    pub gripper: usize,
}

/// `[actions]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionsSection {
    /// Channels per action step (C).
    pub channels: usize,
    /// The arms.
    pub arms: Vec<ArmLayout>,
    /// Bound on |x_norm| of every executed action after the model's quantile normalisation
    /// `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1` (the q01..q99 range is -1..1). An observation
    /// with a value beyond it is INVALID_ARGUMENT.
    pub max_normalized_abs: f32,
    /// The frame of the action channels (reported, not interpreted): how the checkpoint was
    /// trained, e.g. `offset_from_initial_pose` (LingBot-VA RoboTwin) or `absolute`.
    pub frame: String,
}

/// A progress backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgressBackend {
    /// OpenAI-compatible endpoint (GRM on vLLM).
    Openai,
    /// Goal-image distance (sessions with a goal observation).
    Goal,
    /// The observation carries p_t (executed role only).
    Client,
    /// No progress: no recovery.
    None,
}

impl ProgressBackend {
    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Openai => "openai",
            Self::Goal => "goal",
            Self::Client => "client",
            Self::None => "none",
        }
    }
}

/// `[progress]`. The `openai` and `goal` tables belong to fare-progress: the keys the server
/// reports are typed, the rest is kept and handed over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressSection {
    /// Backend for executed chunks.
    pub executed: ProgressBackend,
    /// Backend for imagined futures.
    pub imagined: ProgressBackend,
    /// OpenAI-compatible client settings.
    pub openai: OpenAiSection,
    /// Goal-distance settings.
    pub goal: toml::Table,
}

/// `[progress.openai]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpenAiSection {
    /// Base URL, e.g. `http://127.0.0.1:8000/v1`.
    pub base_url: String,
    /// Served model name.
    pub model: String,
    /// Further keys for fare-progress (api_key_env, temperature, timeouts, ...).
    #[serde(flatten)]
    pub extra: toml::Table,
}

/// Over which frames and action steps the hypotheses of a step are scored (`fare.score_horizon`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoreHorizon {
    /// The horizon every hypothesis has (paper §III-C: they differ only in their history):
    /// p^_q judges the frame at the end of the frames all of them generate, m_q the action
    /// steps all of them send. A pinned hypothesis (Prefix, Reset) spends latent frame 0 on
    /// o_t, so with F latent frames per chunk that is F-1 latent frames of Continue's F.
    #[default]
    Common,
    /// Each hypothesis' own last frame and all of its steps.
    Full,
}

/// Whether the hypotheses of one step draw the same noise (`fare.hypothesis_noise`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HypothesisNoise {
    /// One noise per (session seed, chunk index): common random numbers across hypotheses.
    /// It is the noise Continue always draws, so a step without recovery is unchanged.
    #[default]
    Shared,
    /// Noise keyed by the hypothesis as well.
    PerHypothesis,
}

/// `[fare]`: the FaRe settings with every field set (paper defaults in the embedded config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FareSettings {
    /// Master switch.
    pub enabled: bool,
    /// Trigger on (false: recover every step).
    pub trigger: bool,
    /// Prefix hypothesis on.
    pub prefix: bool,
    /// Verification on.
    pub verification: bool,
    /// Hypothesis set.
    pub hypotheses: Vec<HypothesisKind>,
    /// Score term p^.
    pub score_progress: bool,
    /// Score term lambda_c e.
    pub score_visual: bool,
    /// Score term lambda_m [tau_m - m]_+ / tau_m.
    pub score_motion: bool,
    /// epsilon_p (0.03): a chunk whose progress p_t is at most this is a stalled one; it
    /// also bounds beta_t, the last chunk that made progress (§III-A, §III-B).
    pub epsilon_p: f32,
    /// N_s (2): consecutive stalled chunks (s_t) that fire the trigger.
    pub n_s: u32,
    /// N_k (3): consecutive chunks without a new peak P* (k_t) that fire the trigger.
    pub n_k: u32,
    /// tau_a (1e-4, robot units): an arm moved more than this over the executed chunk (or
    /// the measured state) counts as moving for the admissibility gate.
    pub tau_a: f32,
    /// tau_g (0.002): a gripper that varied more than this while its arm moved defers the
    /// trigger (an active grasp or contact, g_t = 0).
    pub tau_g: f32,
    /// Intervention budget per episode.
    pub max_interventions: u32,
    /// r_min (2): an anchor is at least this many retained chunks before the current one.
    pub r_min: u32,
    /// tau_v (0.06): an anchor candidate qualifies when its observation is within this
    /// pixel MSE d_i of the reference o-bar_t (Eq. 4).
    pub tau_v: f32,
    /// lambda_c (2.0): weight of the visual discrepancy e_q in the score J_q (Eq. 5).
    pub lambda_c: f32,
    /// lambda_m (0.10): weight of the motion shortfall penalty in J_q (Eq. 5).
    pub lambda_m: f32,
    /// tau_m (0.01, robot units): a hypothesis whose largest arm displacement m_q is below
    /// this is penalised as (nearly) static.
    pub tau_m: f32,
    /// Decision steps blocked after each recovery (the paper has none: 0).
    pub cooldown_steps: u32,
    /// Whether the intervention budget binds when the trigger is off.
    pub budget_without_trigger: bool,
    /// s_t and k_t after a recovery step.
    pub counter_policy: CounterPolicy,
    /// P* after a recovery step.
    pub peak_policy: PeakPolicy,
    /// P_t after a committed Prefix.
    pub prefix_progress: PrefixProgressPolicy,
    /// P_t after a committed Reset.
    pub reset_progress: ResetProgressPolicy,
    /// How M and m measure end-effector displacement.
    pub displacement: DisplacementMeasure,
    /// How G measures gripper variation.
    pub gripper: GripperMeasure,
    /// Real observations the anchor search's reference o-bar_t averages.
    pub reference_observations: u32,
    /// History chunks the controller keeps as anchor candidates.
    pub history_capacity: u32,
    /// The controller's pixel MSEs are taken at each camera's size divided by this.
    pub view_downscale: u32,
    /// The frames and action steps a hypothesis is scored over (server-wide).
    pub score_horizon: ScoreHorizon,
    /// Whether the hypotheses of a step share their noise (server-wide).
    pub hypothesis_noise: HypothesisNoise,
}

impl FareSettings {
    /// These settings with a session's overrides (already validated) applied.
    pub fn with_overrides(&self, o: &FareOverrides, enabled: Option<bool>) -> FareSettings {
        FareSettings {
            enabled: enabled.unwrap_or(self.enabled),
            trigger: o.trigger.unwrap_or(self.trigger),
            prefix: o.prefix.unwrap_or(self.prefix),
            verification: o.verification.unwrap_or(self.verification),
            hypotheses: o
                .hypotheses
                .clone()
                .unwrap_or_else(|| self.hypotheses.clone()),
            score_progress: o.score_progress.unwrap_or(self.score_progress),
            score_visual: o.score_visual.unwrap_or(self.score_visual),
            score_motion: o.score_motion.unwrap_or(self.score_motion),
            epsilon_p: o.epsilon_p.unwrap_or(self.epsilon_p),
            n_s: o.n_s.unwrap_or(self.n_s),
            n_k: o.n_k.unwrap_or(self.n_k),
            tau_a: o.tau_a.unwrap_or(self.tau_a),
            tau_g: o.tau_g.unwrap_or(self.tau_g),
            max_interventions: o.max_interventions.unwrap_or(self.max_interventions),
            r_min: o.r_min.unwrap_or(self.r_min),
            tau_v: o.tau_v.unwrap_or(self.tau_v),
            lambda_c: o.lambda_c.unwrap_or(self.lambda_c),
            lambda_m: o.lambda_m.unwrap_or(self.lambda_m),
            tau_m: o.tau_m.unwrap_or(self.tau_m),
            cooldown_steps: o.cooldown_steps.unwrap_or(self.cooldown_steps),
            budget_without_trigger: o
                .budget_without_trigger
                .unwrap_or(self.budget_without_trigger),
            counter_policy: o.counter_policy.unwrap_or(self.counter_policy),
            peak_policy: o.peak_policy.unwrap_or(self.peak_policy),
            prefix_progress: o.prefix_progress.unwrap_or(self.prefix_progress),
            reset_progress: o.reset_progress.unwrap_or(self.reset_progress),
            displacement: o.displacement.unwrap_or(self.displacement),
            gripper: o.gripper.unwrap_or(self.gripper),
            reference_observations: o
                .reference_observations
                .unwrap_or(self.reference_observations),
            history_capacity: o.history_capacity.unwrap_or(self.history_capacity),
            view_downscale: o.view_downscale.unwrap_or(self.view_downscale),
            score_horizon: self.score_horizon,
            hypothesis_noise: self.hypothesis_noise,
        }
    }

    /// All fields as overrides (every one set), the shape the wire message uses.
    pub fn as_overrides(&self) -> FareOverrides {
        FareOverrides {
            trigger: Some(self.trigger),
            prefix: Some(self.prefix),
            verification: Some(self.verification),
            hypotheses: Some(self.hypotheses.clone()),
            score_progress: Some(self.score_progress),
            score_visual: Some(self.score_visual),
            score_motion: Some(self.score_motion),
            epsilon_p: Some(self.epsilon_p),
            n_s: Some(self.n_s),
            n_k: Some(self.n_k),
            tau_a: Some(self.tau_a),
            tau_g: Some(self.tau_g),
            r_min: Some(self.r_min),
            tau_v: Some(self.tau_v),
            lambda_c: Some(self.lambda_c),
            lambda_m: Some(self.lambda_m),
            tau_m: Some(self.tau_m),
            max_interventions: Some(self.max_interventions),
            cooldown_steps: Some(self.cooldown_steps),
            budget_without_trigger: Some(self.budget_without_trigger),
            counter_policy: Some(self.counter_policy),
            peak_policy: Some(self.peak_policy),
            prefix_progress: Some(self.prefix_progress),
            reset_progress: Some(self.reset_progress),
            displacement: Some(self.displacement),
            gripper: Some(self.gripper),
            reference_observations: Some(self.reference_observations),
            history_capacity: Some(self.history_capacity),
            view_downscale: Some(self.view_downscale),
        }
    }
}

/// Flags of `fare serve`. Each has a `FARE_*` environment variable; a flag beats its variable,
/// both beat the config file, which beats the embedded default.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// Config file merged over the embedded default (any subset of its keys).
    #[arg(long, env = "FARE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Listen address (server.bind), e.g. 127.0.0.1:50051.
    #[arg(long, env = "FARE_BIND")]
    pub bind: Option<SocketAddr>,
    /// Listen port; replaces the port of server.bind.
    #[arg(long, env = "FARE_PORT")]
    pub port: Option<u16>,
    /// Checkpoint folder; sets model.source = "dir". A folder with its own fare.toml (a
    /// trained bench checkpoint) is served with it, unless --config is given.
    #[arg(long, env = "FARE_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,
    /// Model preset (tiny or small); sets model.source = "preset".
    #[arg(long, env = "FARE_PRESET")]
    pub preset: Option<String>,
    /// Seed of the preset's weights (model.seed).
    #[arg(long, env = "FARE_MODEL_SEED")]
    pub model_seed: Option<u64>,
    /// Compute device (model.device): cpu or cuda:N.
    #[arg(long, env = "FARE_DEVICE")]
    pub device: Option<String>,
    /// Most sessions at once (server.max_sessions).
    #[arg(long, env = "FARE_MAX_SESSIONS")]
    pub max_sessions: Option<usize>,
    /// Trace folder (trace.dir); enables traces.
    #[arg(long, env = "FARE_TRACE_DIR")]
    pub trace_dir: Option<PathBuf>,
    /// Prometheus exporter address (metrics.bind); enables metrics.
    #[arg(long, env = "FARE_METRICS_BIND")]
    pub metrics_bind: Option<SocketAddr>,
    /// Base URL of the OpenAI-compatible progress endpoint (progress.openai.base_url).
    #[arg(long, env = "FARE_PROGRESS_URL")]
    pub progress_url: Option<String>,
    /// Server certificate chain, PEM (server.tls.cert); with --tls-key turns TLS on.
    #[arg(long, env = "FARE_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Server private key, PEM (server.tls.key).
    #[arg(long, env = "FARE_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Serve LingBot-VA's websocket protocol here too (websocket.bind).
    #[arg(long, env = "FARE_WS_BIND")]
    pub ws_bind: Option<SocketAddr>,
}

impl ServeArgs {
    /// Applies the given flags over `cfg`.
    pub fn apply(&self, cfg: &mut Config) {
        if let Some(b) = self.bind {
            cfg.server.bind = b;
        }
        if let Some(p) = self.port {
            cfg.server.bind.set_port(p);
        }
        if let Some(d) = &self.model_dir {
            cfg.model.source = ModelSource::Dir;
            cfg.model.dir = d.clone();
        }
        if let Some(p) = &self.preset {
            cfg.model.source = ModelSource::Preset;
            cfg.model.preset = p.clone();
        }
        if let Some(s) = self.model_seed {
            cfg.model.seed = s;
        }
        if let Some(d) = &self.device {
            cfg.model.device = d.clone();
        }
        if let Some(m) = self.max_sessions {
            cfg.server.max_sessions = m;
        }
        if let Some(d) = &self.trace_dir {
            cfg.trace.dir = d.clone();
        }
        if let Some(b) = self.metrics_bind {
            cfg.metrics.enabled = true;
            cfg.metrics.bind = b;
        }
        if let Some(u) = &self.progress_url {
            cfg.progress.openai.base_url = u.clone();
        }
        if let Some(c) = &self.tls_cert {
            cfg.server.tls.cert = c.clone();
        }
        if let Some(k) = &self.tls_key {
            cfg.server.tls.key = k.clone();
        }
        if let Some(w) = self.ws_bind {
            cfg.websocket.bind = w.to_string();
        }
    }
}

/// Merges `over` into `base` key by key (tables recursively; any other value replaces).
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn parse_table(text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>().map_err(|e| ConfigError::Parse {
        origin: origin.to_owned(),
        message: e.to_string(),
    })
}

impl Config {
    /// The embedded default, validated.
    pub fn embedded() -> Result<Config, ConfigError> {
        Self::layered(None, &ServeArgs::default())
    }

    /// default < `file` text < flags (with their env variables already resolved by clap).
    /// `file` is (origin, text).
    pub fn from_layers(
        file: Option<(&str, &str)>,
        args: &ServeArgs,
    ) -> Result<Config, ConfigError> {
        let mut table = parse_table(DEFAULT_TOML, "embedded default")?;
        let origin = file.map_or("embedded default", |(o, _)| o).to_owned();
        if let Some((origin, text)) = file {
            merge(&mut table, parse_table(text, origin)?);
        }
        let mut cfg: Config =
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin,
                    message: e.to_string(),
                })?;
        args.apply(&mut cfg);
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads `file` (or `args.config`) and layers it: default < file < env < flags.
    ///
    /// A checkpoint folder written by `training/train.py` carries its own `fare.toml` (the
    /// run settings, cameras and text embeddings it was trained with). `--model-dir D`
    /// without a config file layers `D/fare.toml` when there is one, with its checkpoint
    /// paths taken inside D wherever D is: `model.dir = D`, and a relative
    /// `model.text_embeddings` becomes the file of that name in D.
    pub fn layered(file: Option<&Path>, args: &ServeArgs) -> Result<Config, ConfigError> {
        let own = args
            .model_dir
            .as_deref()
            .map(|d| d.join(CHECKPOINT_CONFIG))
            .filter(|p| file.is_none() && args.config.is_none() && p.is_file());
        if let (Some(path), Some(dir)) = (own, args.model_dir.as_deref()) {
            let mut cfg = Self::layered(Some(&path), args)?;
            let text = &cfg.model.text_embeddings;
            if !text.as_os_str().is_empty() && text.is_relative() {
                if let Some(name) = text.file_name() {
                    cfg.model.text_embeddings = dir.join(name);
                }
            }
            cfg.validate()?;
            return Ok(cfg);
        }
        match file.or(args.config.as_deref()) {
            None => Self::from_layers(None, args),
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: path.to_owned(),
                    source,
                })?;
                Self::from_layers(Some((&path.display().to_string(), &text)), args)
            }
        }
    }

    /// Keyframes per observation after the first.
    pub fn keyframes_per_chunk(&self) -> usize {
        self.model.run.frame_chunk_size as usize * self.cameras.temporal_compression as usize
    }

    /// Checks ranges and consistency; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.websocket.addr()?;
        if self.websocket.max_message_bytes < 1024 {
            return Err(invalid(
                "websocket.max_message_bytes",
                format!("must be >= 1024, got {}", self.websocket.max_message_bytes),
            ));
        }
        let s = &self.server;
        if s.max_sessions == 0 {
            return Err(invalid("server.max_sessions", "must be >= 1"));
        }
        if s.session_queue_depth == 0 {
            return Err(invalid("server.session_queue_depth", "must be >= 1"));
        }
        if s.engine_workers == 0 {
            return Err(invalid("server.engine_workers", "must be >= 1"));
        }
        if s.max_message_bytes < 1024 {
            return Err(invalid("server.max_message_bytes", "must be >= 1024"));
        }
        if s.progress_timeout_ms == 0 {
            return Err(invalid("server.progress_timeout_ms", "must be >= 1"));
        }
        if self.trace.queue_depth == 0 {
            return Err(invalid("trace.queue_depth", "must be >= 1"));
        }
        if self.trace.max_bytes != 0 && self.trace.max_bytes < MIN_TRACE_BYTES {
            return Err(invalid(
                "trace.max_bytes",
                format!(
                    "must be 0 (no cap) or >= {MIN_TRACE_BYTES}, got {}",
                    self.trace.max_bytes
                ),
            ));
        }
        self.validate_front()?;
        let m = &self.model;
        match m.source {
            ModelSource::Preset if !PRESETS.contains(&m.preset.as_str()) => {
                return Err(invalid(
                    "model.preset",
                    format!("unknown preset {:?}: expected one of {PRESETS:?}", m.preset),
                ))
            }
            ModelSource::Dir if m.dir.as_os_str().is_empty() => {
                return Err(invalid(
                    "model.dir",
                    "must be set when model.source = \"dir\" (or pass --model-dir)",
                ))
            }
            _ => {}
        }
        if !(m.device == "cpu"
            || m.device
                .strip_prefix("cuda:")
                .is_some_and(|n| n.parse::<u32>().is_ok()))
        {
            return Err(invalid(
                "model.device",
                format!("expected \"cpu\" or \"cuda:N\", got {:?}", m.device),
            ));
        }
        let r = &m.run;
        for (key, v) in [
            ("model.run.lat_h", r.lat_h),
            ("model.run.lat_w", r.lat_w),
            ("model.run.frame_chunk_size", r.frame_chunk_size),
            ("model.run.action_per_frame", r.action_per_frame),
            ("model.run.video_steps", r.video_steps),
            ("model.run.action_steps", r.action_steps),
            ("model.run.attn_window", r.attn_window),
            ("model.run.text_len", r.text_len),
        ] {
            if v == 0 {
                return Err(invalid(key, "must be >= 1"));
            }
        }
        if r.used_action_channel_ids.len() != self.actions.channels {
            return Err(invalid(
                "model.run.used_action_channel_ids",
                format!(
                    "has {} entries but actions.channels is {}",
                    r.used_action_channel_ids.len(),
                    self.actions.channels
                ),
            ));
        }
        if r.norm_q01.len() != r.norm_q99.len() {
            return Err(invalid(
                "model.run.norm_q99",
                format!(
                    "has {} entries but norm_q01 has {}",
                    r.norm_q99.len(),
                    r.norm_q01.len()
                ),
            ));
        }
        if let Some(bad) = r
            .used_action_channel_ids
            .iter()
            .find(|&&c| c as usize >= r.norm_q01.len())
        {
            return Err(invalid(
                "model.run.used_action_channel_ids",
                format!(
                    "channel {bad} is outside the {} canonical channels of norm_q01",
                    r.norm_q01.len()
                ),
            ));
        }
        let c = &self.cameras;
        if !CAMERA_LAYOUTS.contains(&c.layout.as_str()) {
            return Err(invalid(
                "cameras.layout",
                format!(
                    "unknown layout {:?}: expected one of {CAMERA_LAYOUTS:?}",
                    c.layout
                ),
            ));
        }
        if c.temporal_compression == 0 {
            return Err(invalid("cameras.temporal_compression", "must be >= 1"));
        }
        if c.views.is_empty() {
            return Err(invalid("cameras.views", "needs at least one camera"));
        }
        for (i, v) in c.views.iter().enumerate() {
            if v.name.is_empty() {
                return Err(invalid(
                    &format!("cameras.views[{i}].name"),
                    "must not be empty",
                ));
            }
            if v.height == 0 || v.width == 0 {
                return Err(invalid(
                    &format!("cameras.views[{i}]"),
                    format!("size {}x{} must be positive", v.height, v.width),
                ));
            }
            if c.views[..i].iter().any(|o| o.name == v.name) {
                return Err(invalid(
                    &format!("cameras.views[{i}].name"),
                    format!("duplicate camera {:?}", v.name),
                ));
            }
        }
        let a = &self.actions;
        let mut seen = vec![false; a.channels];
        for (i, arm) in a.arms.iter().enumerate() {
            let chans = arm
                .position
                .iter()
                .chain(&arm.quaternion)
                .chain(std::iter::once(&arm.gripper));
            for &ch in chans {
                let key = format!("actions.arms[{i}]");
                if ch >= a.channels {
                    return Err(invalid(
                        &key,
                        format!("channel {ch} is outside actions.channels = {}", a.channels),
                    ));
                }
                if std::mem::replace(&mut seen[ch], true) {
                    return Err(invalid(&key, format!("channel {ch} is used twice")));
                }
            }
        }
        crate::wam::run_config(&self.model.run)?;
        crate::wam::camera_layout(self)?;
        let p = &self.progress;
        if p.imagined == ProgressBackend::Client {
            return Err(invalid(
                "progress.imagined",
                "`client` cannot judge imagined frames (nobody can report their progress): use openai, goal or none",
            ));
        }
        if (p.executed == ProgressBackend::Openai || p.imagined == ProgressBackend::Openai)
            && (p.openai.base_url.is_empty() || p.openai.model.is_empty())
        {
            return Err(invalid(
                "progress.openai",
                "base_url and model must be set when a role uses `openai`",
            ));
        }
        crate::progress::progress_config(p)?;
        crate::progress::check_deadline_fit(p, s.progress_timeout_ms)?;
        if !(a.max_normalized_abs.is_finite() && a.max_normalized_abs >= 1.0) {
            return Err(invalid(
                "actions.max_normalized_abs",
                format!(
                    "must be finite and >= 1 (the q01..q99 range), got {}",
                    a.max_normalized_abs
                ),
            ));
        }
        self.validate_fare()
    }

    /// `[server.tls]` and `[server.decode]` (the files themselves are read at start-up).
    fn validate_front(&self) -> Result<(), ConfigError> {
        let s = &self.server;
        if s.decode.max_concurrent == 0 {
            return Err(invalid("server.decode.max_concurrent", "must be >= 1"));
        }
        let t = &s.tls;
        match (t.cert.as_os_str().is_empty(), t.key.as_os_str().is_empty()) {
            (false, true) => Err(invalid(
                "server.tls.key",
                "must be set when server.tls.cert is (or pass --tls-key)",
            )),
            (true, false) => Err(invalid(
                "server.tls.cert",
                "must be set when server.tls.key is (or pass --tls-cert)",
            )),
            _ => Ok(()),
        }
    }

    fn validate_fare(&self) -> Result<(), ConfigError> {
        self.fare.check("fare")
    }
}

/// Upper bound of `fare.history_capacity`: each history chunk holds one working-resolution
/// observation in the controller and one replay record in the model's cache, per session.
pub const MAX_HISTORY_CAPACITY: u32 = 256;
/// Upper bound of `fare.reference_observations` (observations the controller keeps).
pub const MAX_REFERENCE_OBSERVATIONS: u32 = 64;
/// Upper bound of the step counts `fare.n_s`, `fare.n_k` and `fare.r_min`.
pub const MAX_FARE_STEPS: u32 = 1024;
/// Upper bound of `fare.view_downscale`.
pub const MAX_VIEW_DOWNSCALE: u32 = 64;

impl FareSettings {
    /// Checks every setting's range; the error names `<prefix>.<key>`. Used for `[fare]` and
    /// for a session's settings after its overrides (`fare.<key>` of CreateSession).
    pub fn check(&self, prefix: &str) -> Result<(), ConfigError> {
        let key = |k: &str| format!("{prefix}.{k}");
        let f = self;
        if !f.hypotheses.contains(&HypothesisKind::Continue) {
            return Err(invalid(&key("hypotheses"), "must contain \"continue\""));
        }
        for (i, h) in f.hypotheses.iter().enumerate() {
            if f.hypotheses[..i].contains(h) {
                return Err(invalid(&key("hypotheses"), format!("duplicate {h:?}")));
            }
        }
        for (k, v) in [("epsilon_p", f.epsilon_p), ("tau_v", f.tau_v)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(&key(k), format!("must be in [0, 1], got {v}")));
            }
        }
        for (k, v) in [
            ("tau_a", f.tau_a),
            ("tau_g", f.tau_g),
            ("lambda_c", f.lambda_c),
            ("lambda_m", f.lambda_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    &key(k),
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if !(f.tau_m.is_finite() && f.tau_m > 0.0) {
            return Err(invalid(
                &key("tau_m"),
                format!("must be finite and > 0, got {}", f.tau_m),
            ));
        }
        for (k, v, max) in [
            ("n_s", f.n_s, MAX_FARE_STEPS),
            ("n_k", f.n_k, MAX_FARE_STEPS),
            ("r_min", f.r_min, MAX_FARE_STEPS),
            (
                "reference_observations",
                f.reference_observations,
                MAX_REFERENCE_OBSERVATIONS,
            ),
            ("history_capacity", f.history_capacity, MAX_HISTORY_CAPACITY),
            ("view_downscale", f.view_downscale, MAX_VIEW_DOWNSCALE),
        ] {
            if !(1..=max).contains(&v) {
                return Err(invalid(&key(k), format!("must be in [1, {max}], got {v}")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    #[test]
    fn embedded_default_is_valid_and_has_the_documented_values() {
        let c = Config::embedded().unwrap();
        assert_eq!(c.server.bind, "127.0.0.1:50051".parse().unwrap());
        assert_eq!(c.model.source, ModelSource::Preset);
        assert_eq!(c.model.preset, "small");
        assert_eq!(c.progress.executed, ProgressBackend::Client);
        assert_eq!(c.progress.imagined, ProgressBackend::Goal);
        assert_eq!(c.keyframes_per_chunk(), 8);
        assert_eq!(c.model.run.actions_per_chunk(), 32);
        assert_eq!(c.cameras.views.len(), 3);
        assert_eq!(
            (c.cameras.views[1].height, c.cameras.views[1].width),
            (128, 160)
        );
        // The paper's defaults (§IV-B).
        let f = &c.fare;
        assert_eq!((f.epsilon_p, f.n_s, f.n_k), (0.03, 2, 3));
        assert_eq!((f.tau_a, f.tau_g, f.max_interventions), (1e-4, 0.002, 5));
        assert_eq!((f.r_min, f.tau_v), (2, 0.06));
        assert_eq!((f.lambda_c, f.lambda_m, f.tau_m), (2.0, 0.10, 0.01));
        assert!(!c.metrics.enabled);
        assert!(c.trace.dir().is_none());
    }

    #[test]
    fn robotwin_file_layers_over_the_default() {
        let text = include_str!("../../../config/lingbot-va-robotwin.toml");
        let c = Config::from_layers(Some(("robotwin", text)), &ServeArgs::default()).unwrap();
        assert_eq!(c.model.source, ModelSource::Dir);
        assert_eq!(c.model.device, "cuda:0");
        assert_eq!(c.progress.executed, ProgressBackend::Openai);
        assert_eq!(c.server.max_sessions, 4);
        // Inherited from the default.
        assert_eq!(c.server.bind.port(), 50051);
        assert_eq!(c.fare.tau_v, 0.06);
        assert_eq!(c.model.run.used_action_channel_ids.len(), 16);
    }

    #[test]
    fn flags_beat_file_beat_default() {
        let file = "[server]\nmax_sessions = 3\nbind = \"127.0.0.1:7000\"\n[model]\nseed = 9\n";
        let args = Cli::try_parse_from(["x", "--port", "7100", "--model-seed", "11"])
            .unwrap()
            .serve;
        let c = Config::from_layers(Some(("f.toml", file)), &args).unwrap();
        assert_eq!(c.server.max_sessions, 3); // file over default (16)
        assert_eq!(c.server.bind, "127.0.0.1:7100".parse().unwrap()); // flag over file
        assert_eq!(c.model.seed, 11); // flag over file
        let c = Config::from_layers(Some(("f.toml", file)), &ServeArgs::default()).unwrap();
        assert_eq!(c.model.seed, 9);
    }

    #[test]
    fn bad_values_name_their_key() {
        let cases = [
            ("[server]\nmax_sessions = 0\n", "config key server.max_sessions: must be >= 1"),
            ("[model]\npreset = \"huge\"\n", "config key model.preset: unknown preset"),
            ("[model]\nsource = \"dir\"\n", "config key model.dir: must be set"),
            ("[model]\ndevice = \"tpu\"\n", "config key model.device: expected"),
            ("[progress]\nimagined = \"client\"\n", "config key progress.imagined:"),
            ("[fare]\nhypotheses = [\"prefix\"]\n", "config key fare.hypotheses: must contain"),
            ("[fare]\nepsilon_p = 2.0\n", "config key fare.epsilon_p: must be in [0, 1]"),
            ("[fare]\ntau_m = 0.0\n", "config key fare.tau_m: must be finite and > 0"),
            (
                "[actions]\narms = [{ name = \"l\", position = [0, 1, 2], quaternion = [3, 4, 5, 6], gripper = 2 }]\n",
                "config key actions.arms[0]: channel 2 is used twice",
            ),
            (
                "[cameras]\nviews = [{ name = \"a\", height = 0, width = 3 }]\n",
                "config key cameras.views[0]: size 0x3 must be positive",
            ),
        ];
        for (text, want) in cases {
            let e = Config::from_layers(Some(("f", text)), &ServeArgs::default())
                .unwrap_err()
                .to_string();
            assert!(e.starts_with(want), "{text:?}: got {e:?}");
        }
        let e = Config::from_layers(
            Some(("f.toml", "[server]\nbnid = 1\n")),
            &ServeArgs::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("config f.toml:") && e.contains("bnid"), "{e}");
    }

    #[test]
    fn tls_and_decode_keys() {
        let c = Config::embedded().unwrap();
        assert!(!c.server.tls.enabled());
        assert_eq!(
            c.server.decode.max_concurrent,
            DEFAULT_MAX_CONCURRENT_DECODES
        );
        let file = "[server.tls]\ncert = \"/etc/fare/cert.pem\"\nkey = \"/etc/fare/key.pem\"\n[server.decode]\nmax_concurrent = 5\n";
        let c = Config::from_layers(Some(("f", file)), &ServeArgs::default()).unwrap();
        assert!(c.server.tls.enabled());
        assert_eq!(c.server.tls.key, PathBuf::from("/etc/fare/key.pem"));
        assert_eq!(c.server.decode.max_concurrent, 5);
        let args = Cli::try_parse_from(["x", "--tls-cert", "/a.pem", "--tls-key", "/b.pem"])
            .unwrap()
            .serve;
        let c = Config::from_layers(Some(("f", file)), &args).unwrap();
        assert_eq!(c.server.tls.cert, PathBuf::from("/a.pem"));
        assert_eq!(c.server.tls.key, PathBuf::from("/b.pem"));
        for (text, want) in [
            (
                "[server.tls]\ncert = \"/c.pem\"\n",
                "config key server.tls.key: must be set",
            ),
            (
                "[server.tls]\nkey = \"/k.pem\"\n",
                "config key server.tls.cert: must be set",
            ),
            (
                "[server.decode]\nmax_concurrent = 0\n",
                "config key server.decode.max_concurrent: must be >= 1",
            ),
        ] {
            let e = Config::from_layers(Some(("f", text)), &ServeArgs::default())
                .unwrap_err()
                .to_string();
            assert!(e.starts_with(want), "{text:?}: got {e:?}");
        }
        let e = Config::from_layers(
            Some(("f", "[server.tls]\ncrt = \"/c.pem\"\n")),
            &ServeArgs::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("crt"), "{e}");
    }

    #[test]
    fn overrides_apply_on_top_of_settings() {
        let base = Config::embedded().unwrap().fare;
        let o = FareOverrides {
            trigger: Some(false),
            hypotheses: Some(vec![HypothesisKind::Continue, HypothesisKind::Reset]),
            tau_v: Some(0.1),
            ..Default::default()
        };
        let s = base.with_overrides(&o, Some(false));
        assert!(!s.enabled && !s.trigger && s.prefix);
        assert_eq!(s.tau_v, 0.1);
        assert_eq!(s.n_s, base.n_s);
        assert_eq!(s.hypotheses.len(), 2);
        assert_eq!(
            base.with_overrides(&s.as_overrides(), None)
                .hypotheses
                .len(),
            2
        );
    }
}
