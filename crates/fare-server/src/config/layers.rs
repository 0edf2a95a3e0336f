//! Layering: the embedded default < a config file < `FARE_*` variables < flags.

use std::path::Path;

use super::*;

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
    /// Weight and KV-cache format (model.dtype): f32 or bf16.
    #[arg(long, env = "FARE_DTYPE")]
    pub dtype: Option<fare_episode::Dtype>,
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
    /// Model name sent to that endpoint (progress.openai.model).
    #[arg(long, env = "FARE_PROGRESS_MODEL")]
    pub progress_model: Option<String>,
    /// Backend of p_t for executed chunks (progress.executed): openai, goal, client or none.
    #[arg(long, env = "FARE_PROGRESS_EXECUTED")]
    pub progress_executed: Option<BackendKind>,
    /// Backend of p̂ for imagined frames (progress.imagined): openai, goal or none.
    #[arg(long, env = "FARE_PROGRESS_IMAGINED")]
    pub progress_imagined: Option<BackendKind>,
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
        if let Some(d) = self.dtype {
            cfg.model.dtype = d;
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
        if let Some(m) = &self.progress_model {
            cfg.progress.openai.model = m.clone();
        }
        if let Some(b) = self.progress_executed {
            cfg.progress.executed = b;
        }
        if let Some(b) = self.progress_imagined {
            cfg.progress.imagined = b;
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
        self.model.run.frame_chunk_size * self.cameras.temporal_compression as usize
    }
}
