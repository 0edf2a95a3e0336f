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

pub use fare_episode::{ModelConfig, ModelSource, RunConfig, PRESETS};
use fare_progress::{BackendKind, GoalConfig, OpenAiConfig};
use fare_proto::domain::CameraSpec;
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
    pub model: ModelConfig,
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
    /// gRPC connections open at once; one more is closed at once.
    pub max_connections: usize,
    /// Seconds a new gRPC connection may stay silent before it is closed.
    pub handshake_timeout_s: u64,
    /// Concurrent HTTP/2 streams (calls) per connection.
    pub max_concurrent_streams: u32,
    /// Seconds between HTTP/2 keepalive pings on a connection (0: none).
    pub http2_keepalive_interval_s: u64,
    /// Seconds a keepalive ping may go unanswered before the connection is closed.
    pub http2_keepalive_timeout_s: u64,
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
    /// Connections open at once; one more is refused at once (HTTP 503).
    pub max_connections: usize,
    /// Seconds a new connection may take to send its request and finish the handshake.
    pub handshake_timeout_s: u64,
    /// Seconds a connection may stay silent between messages before it is closed.
    pub idle_timeout_s: u64,
    /// Seconds a message to the client may take to be written (a client that does not read
    /// is closed).
    pub write_timeout_s: u64,
    /// Browser origins allowed to connect (the handshake's `Origin` header, e.g.
    /// `"https://lab.example"`; `"*"` allows any). Empty: a handshake that carries an
    /// `Origin` is refused (robot clients send none; a web page always does).
    pub allowed_origins: Vec<String>,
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

/// The smallest trace cap accepted (1 MiB): below it a single session's header and a few
/// chunks would not fit.
pub const MIN_TRACE_BYTES: u64 = 1 << 20;

/// The config file a trained checkpoint folder carries (see [`Config::layered`]).
pub const CHECKPOINT_CONFIG: &str = "fare.toml";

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

/// `[progress]`. The `openai` and `goal` tables are fare-progress's own types, checked by
/// fare-progress under their keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressSection {
    /// Backend for executed chunks.
    pub executed: BackendKind,
    /// Backend for imagined futures.
    pub imagined: BackendKind,
    /// `[progress.openai]`: the OpenAI-compatible client (endpoint, model, timeouts,
    /// retries, circuit breaker, image limits).
    pub openai: OpenAiConfig,
    /// `[progress.goal]`: the goal-distance backend's working resolution.
    pub goal: GoalConfig,
}

pub use fare_controller::config::ScoreHorizon;

pub use fare_controller::settings::{FareSettings, HypothesisNoise};

mod layers;
mod resolve;
mod validate;

pub use fare_controller::settings::{
    MAX_FARE_STEPS, MAX_HISTORY_CAPACITY, MAX_REFERENCE_OBSERVATIONS, MAX_VIEW_DOWNSCALE,
};
pub use layers::ServeArgs;
pub use resolve::{camera_layout, check_deadline_fit, check_run, progress_config};

#[cfg(test)]
mod tests;
