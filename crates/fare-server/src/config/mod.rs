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
pub const DEFAULT_TOML: &str = include_str!("../../../../config/default.toml");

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

pub use fare_controller::config::ScoreHorizon;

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

mod layers;
mod resolve;
mod validate;

pub use layers::ServeArgs;
pub use resolve::{camera_layout, check_deadline_fit, progress_config, run_config};
pub use validate::{
    MAX_FARE_STEPS, MAX_HISTORY_CAPACITY, MAX_REFERENCE_OBSERVATIONS, MAX_VIEW_DOWNSCALE,
};

#[cfg(test)]
mod tests;
