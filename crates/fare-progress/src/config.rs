//! Serde configuration of the two progress roles, as the server embeds it in its TOML:
//!
//! ```toml
//! [progress.executed]
//! kind = "openai"                 # "openai" | "goal" | "client" | "none"
//! base_url = "http://127.0.0.1:8000/v1"
//! model = "tanhuajie2001/Robo-Dopamine-GRM-2.0-8B-Preview"
//!
//! [progress.imagined]
//! kind = "goal"
//! width = 160
//! height = 128
//! ```
//!
//! Every struct rejects unknown fields; every field has a documented default, so a section
//! only needs `kind`. [`ProgressConfig::validate`] checks ranges and names the offending
//! field by its full path (`progress.executed.timeout_ms`).

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::backend::{BackendKind, Role};
use crate::error::ConfigError;
use crate::retry::{Backoff, MAX_DOUBLINGS};

/// Default chat-completions base URL: a vLLM server on this machine.
pub const DEFAULT_BASE_URL: &str = "http://127.0.0.1:8000/v1";
/// Default model name: the Robo-Dopamine GRM checkpoint FaRe uses (paper §IV-B); vLLM
/// serves it under this name when started with the hub id.
pub const DEFAULT_MODEL: &str = "tanhuajie2001/Robo-Dopamine-GRM-2.0-8B-Preview";
/// Default environment variable holding the API key (sent as `Authorization: Bearer`).
pub const DEFAULT_API_KEY_ENV: &str = "FARE_PROGRESS_API_KEY";
/// GRM's image budget: views are downscaled to fit within this width…
pub const MAX_IMAGE_WIDTH: u32 = 320;
/// …and this height, keeping their aspect ratio.
pub const MAX_IMAGE_HEIGHT: u32 = 240;

/// Default cap on an `openai` response body (1 MiB): a chat completion of a few dozen
/// tokens is well under 1 KiB, so only a misbehaving endpoint or proxy comes near it.
pub const DEFAULT_MAX_RESPONSE_BYTES: usize = 1 << 20;
/// Smallest accepted `max_response_bytes`: below it even a normal chat completion (ids,
/// usage, a short answer) may not fit.
pub const MIN_RESPONSE_BYTES: usize = 1024;

/// The `[progress]` section: one backend per role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressConfig {
    /// Backend for p_t of executed chunks. Default: `client`.
    #[serde(default = "default_executed")]
    pub executed: BackendConfig,
    /// Backend for p̂_q of imagined hypotheses. Default: `goal` (which acts as `none` in
    /// sessions without a goal observation). `client` is rejected here.
    #[serde(default = "default_imagined")]
    pub imagined: BackendConfig,
}

fn default_executed() -> BackendConfig {
    BackendConfig::Client {}
}

fn default_imagined() -> BackendConfig {
    BackendConfig::Goal(GoalConfig::default())
}

impl Default for ProgressConfig {
    /// The embedded default: `client` for executed, `goal` for imagined.
    fn default() -> Self {
        ProgressConfig {
            executed: default_executed(),
            imagined: default_imagined(),
        }
    }
}

impl ProgressConfig {
    /// Check both roles; `prefix` is the section's path in the caller's file (`progress`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        for (role, cfg) in [
            (Role::Executed, &self.executed),
            (Role::Imagined, &self.imagined),
        ] {
            let path = format!("{prefix}.{role}");
            if !cfg.kind().supports(role) {
                return Err(ConfigError::ClientCannotServeImagined {
                    field: format!("{path}.kind"),
                });
            }
            cfg.validate(&path)?;
        }
        Ok(())
    }

    /// The longest one estimate of either role can wait on its endpoint: the larger of
    /// [`BackendConfig::worst_case_latency`] over both roles, or `None` when neither role
    /// talks to an endpoint (`goal`, `client`, `none` compute locally).
    ///
    /// A caller that cancels estimates after a deadline (the server's
    /// `progress_timeout_ms`) should require this to fit inside it
    /// ([`Self::check_deadline`]): otherwise the last retries can never happen and every
    /// step on a failing endpoint pays the whole deadline.
    pub fn worst_case_latency(&self) -> Option<Duration> {
        [&self.executed, &self.imagined]
            .into_iter()
            .filter_map(BackendConfig::worst_case_latency)
            .max()
    }

    /// Check that every role's [`BackendConfig::worst_case_latency`] fits inside
    /// `deadline`; the error names `{prefix}.{role}.timeout_ms` and gives the arithmetic.
    pub fn check_deadline(&self, prefix: &str, deadline: Duration) -> Result<(), ConfigError> {
        for role in [Role::Executed, Role::Imagined] {
            if let BackendConfig::Openai(c) = self.role(role) {
                c.check_deadline(&format!("{prefix}.{role}"), deadline)?;
            }
        }
        Ok(())
    }

    /// The config of one role.
    pub fn role(&self, role: Role) -> &BackendConfig {
        match role {
            Role::Executed => &self.executed,
            Role::Imagined => &self.imagined,
        }
    }
}

/// One role's backend, tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum BackendConfig {
    /// An OpenAI-compatible chat-completions endpoint serving a GRM checkpoint.
    Openai(OpenAiConfig),
    /// Goal-image distance (needs a goal observation in the session).
    Goal(GoalConfig),
    /// The client reports progress with each observation (executed role only).
    /// (A struct variant, so that unknown fields beside `kind` are rejected.)
    Client {},
    /// No progress: recovery never triggers, hypotheses are scored without p̂.
    None {},
}

impl BackendConfig {
    /// The tag.
    pub fn kind(&self) -> BackendKind {
        match self {
            BackendConfig::Openai(_) => BackendKind::Openai,
            BackendConfig::Goal(_) => BackendKind::Goal,
            BackendConfig::Client {} => BackendKind::Client,
            BackendConfig::None {} => BackendKind::None,
        }
    }

    /// The longest one estimate can wait on an endpoint
    /// ([`OpenAiConfig::worst_case_latency`]); `None` for the backends that compute locally.
    pub fn worst_case_latency(&self) -> Option<Duration> {
        match self {
            BackendConfig::Openai(c) => Some(c.worst_case_latency()),
            BackendConfig::Goal(_) | BackendConfig::Client {} | BackendConfig::None {} => None,
        }
    }

    /// Check ranges; `path` is the section's path (`progress.executed`).
    pub fn validate(&self, path: &str) -> Result<(), ConfigError> {
        match self {
            BackendConfig::Openai(c) => c.validate(path),
            BackendConfig::Goal(c) => c.validate(path),
            BackendConfig::Client {} | BackendConfig::None {} => Ok(()),
        }
    }
}

/// The `goal` backend's settings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalConfig {
    /// Working width every view is resampled to before the MSE. Default 160: RoboTwin's
    /// wrist width and half of `cam_high`'s, so both resample by exact box averages.
    pub width: u32,
    /// Working height. Default 128 (same reasoning, 5:4 like both RoboTwin cameras).
    pub height: u32,
}

/// Largest working side accepted for the `goal` backend (a sanity bound, not a spec value).
pub const MAX_GOAL_SIDE: u32 = 4096;

impl Default for GoalConfig {
    fn default() -> Self {
        GoalConfig {
            width: 160,
            height: 128,
        }
    }
}

impl GoalConfig {
    /// Check the working resolution.
    pub fn validate(&self, path: &str) -> Result<(), ConfigError> {
        for (name, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_GOAL_SIDE {
                return Err(ConfigError::invalid(
                    format!("{path}.{name}"),
                    format!("must be in 1..={MAX_GOAL_SIDE}, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// What GRM's second image ("reference end", the completed task) shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceEnd {
    /// A blank image of `placeholder_rgb`, as FaRe runs GRM online (no goal image exists).
    #[default]
    Placeholder,
    /// The front view of the session's goal observation when it has one, else the
    /// placeholder.
    SessionGoal,
}

/// The `openai` backend's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenAiConfig {
    /// Base URL of the OpenAI-compatible API, including `/v1` (a URL with no path gets
    /// `/v1` appended). Default [`DEFAULT_BASE_URL`].
    pub base_url: String,
    /// Model name sent in every request. Default [`DEFAULT_MODEL`].
    pub model: String,
    /// Environment variable read (once, at construction) for the API key; unset or empty
    /// means no `Authorization` header. Default [`DEFAULT_API_KEY_ENV`].
    pub api_key_env: Option<String>,
    /// Sampling temperature. Default 0 (GRM is used as a deterministic judge).
    pub temperature: f32,
    /// Completion budget. Default 32: `<score>-100%</score>` is about ten tokens, and a
    /// small budget bounds the latency of a model that starts to ramble.
    pub max_tokens: u32,
    /// Per-attempt timeout in ms (connect + request + body). Default 15000: an 8B VLM
    /// prefilling eight images takes on the order of a second on one GPU; this leaves room
    /// for queueing without stalling a step for long.
    pub timeout_ms: u64,
    /// TCP connect timeout in ms. Default 2000.
    pub connect_timeout_ms: u64,
    /// Retries after the first attempt for retryable faults (connect, timeout, dropped
    /// connection, 5xx, 429). Default 2.
    pub max_retries: u32,
    /// First backoff delay in ms; doubles per retry. Default 250.
    pub backoff_initial_ms: u64,
    /// Backoff cap in ms. Default 4000.
    pub backoff_max_ms: u64,
    /// Jitter fraction in [0, 1]: each delay is drawn uniformly from
    /// [(1 − jitter)·d, d]. Default 0.5.
    pub backoff_jitter: f64,
    /// Longest Retry-After (ms) honoured on a 429; a longer one fails the estimate at once
    /// with `RateLimited`. Default 10000.
    pub max_retry_after_ms: u64,
    /// Requests in flight at once to the endpoint (all sessions sharing this backend).
    /// Default 4: three hypotheses plus one executed estimate.
    pub max_concurrency: usize,
    /// Consecutive endpoint failures that open the circuit breaker. Default 5. An endpoint
    /// failure is an error status, a timeout or a broken connection of a request that was
    /// sent, an answer that is not a chat completion or exceeds `max_response_bytes`, or a
    /// request cancelled by the caller's deadline while it was at the endpoint (or waiting
    /// to be resent after a failed attempt). An estimate cancelled before its request was
    /// sent — still encoding, or queued behind `max_concurrency` others — is not one.
    pub breaker_failure_threshold: u32,
    /// Cool-down in ms before the open breaker lets one probe through. Default 30000.
    pub breaker_cooldown_ms: u64,
    /// Prompt template file overriding the embedded `config/grm_prompt.txt` (relative paths
    /// resolve against the working directory). Default none.
    pub prompt_template: Option<PathBuf>,
    /// Views are downscaled (never upscaled) to fit this width. Default
    /// [`MAX_IMAGE_WIDTH`].
    pub max_image_width: u32,
    /// …and this height. Default [`MAX_IMAGE_HEIGHT`].
    pub max_image_height: u32,
    /// JPEG quality 1..=100. Default 90.
    pub jpeg_quality: u8,
    /// Encoded images kept for byte-identical reuse (keyed by a hash of the pixels).
    /// Default 256: a session reuses about seven at a time (reference start, BEFORE = the
    /// previous AFTER, the hypotheses' BEFORE = o_t), so this covers dozens of sessions.
    pub image_cache_entries: usize,
    /// What the reference-end image shows. Default `placeholder`.
    pub reference_end: ReferenceEnd,
    /// Colour of the placeholder image. Default white.
    pub placeholder_rgb: [u8; 3],
    /// Largest response body read from the endpoint, in bytes (at least
    /// [`MIN_RESPONSE_BYTES`]). A response whose Content-Length exceeds it is refused
    /// before its body is read, and a body streamed without one is cut off as soon as it
    /// passes it; either fails the estimate with `ResponseTooLarge`, an endpoint failure.
    /// The body is buffered up to this size (plus one transport chunk), never more.
    /// Default [`DEFAULT_MAX_RESPONSE_BYTES`] (1 MiB).
    pub max_response_bytes: usize,
}

/// Smallest accepted image bound; below it views become unreadable for any VLM.
pub const MIN_IMAGE_SIDE: u32 = 16;
/// Smallest accepted image cache: one request's eight images.
pub const MIN_IMAGE_CACHE: usize = 8;
/// Largest accepted temperature (the OpenAI API's range).
pub const MAX_TEMPERATURE: f32 = 2.0;

impl Default for OpenAiConfig {
    fn default() -> Self {
        OpenAiConfig {
            base_url: DEFAULT_BASE_URL.to_owned(),
            model: DEFAULT_MODEL.to_owned(),
            api_key_env: Some(DEFAULT_API_KEY_ENV.to_owned()),
            temperature: 0.0,
            max_tokens: 32,
            timeout_ms: 15_000,
            connect_timeout_ms: 2_000,
            max_retries: 2,
            backoff_initial_ms: 250,
            backoff_max_ms: 4_000,
            backoff_jitter: 0.5,
            max_retry_after_ms: 10_000,
            max_concurrency: 4,
            breaker_failure_threshold: 5,
            breaker_cooldown_ms: 30_000,
            prompt_template: None,
            max_image_width: MAX_IMAGE_WIDTH,
            max_image_height: MAX_IMAGE_HEIGHT,
            jpeg_quality: 90,
            image_cache_entries: 256,
            reference_end: ReferenceEnd::Placeholder,
            placeholder_rgb: [255, 255, 255],
            max_response_bytes: DEFAULT_MAX_RESPONSE_BYTES,
        }
    }
}

impl OpenAiConfig {
    /// A default config pointing at `base_url` and `model`.
    pub fn new(base_url: impl Into<String>, model: impl Into<String>) -> Self {
        OpenAiConfig {
            base_url: base_url.into(),
            model: model.into(),
            ..OpenAiConfig::default()
        }
    }

    /// The longest one estimate can take when every attempt fails as slowly as it can:
    ///
    /// `timeout_ms × (max_retries + 1) + Σ_{r < max_retries} max(backoff(r), max_retry_after_ms)`
    ///
    /// where `backoff(r) = min(backoff_max_ms, backoff_initial_ms · 2^r)` (jitter only
    /// shortens it) and `max_retry_after_ms` is the longest wait a 429 can impose. Each
    /// attempt's `timeout_ms` covers connect, request and body. Not included: the wait for
    /// a concurrency slot (`max_concurrency`) behind other estimates, and local JPEG
    /// encoding (milliseconds); an open circuit breaker fails in microseconds.
    pub fn worst_case_latency(&self) -> Duration {
        let backoff = Backoff {
            initial: Duration::from_millis(self.backoff_initial_ms),
            max: Duration::from_millis(self.backoff_max_ms),
            jitter: self.backoff_jitter,
        };
        let retry_after = Duration::from_millis(self.max_retry_after_ms);
        let attempts = self.max_retries.saturating_add(1);
        let wait = |r: u32| backoff.delay(r, 0.0).max(retry_after);
        // The backoff stops growing after `MAX_DOUBLINGS` retries: sum the first ones, then
        // multiply (max_retries is unbounded).
        let growing = self.max_retries.min(MAX_DOUBLINGS);
        let waits = (0..growing)
            .map(wait)
            .fold(Duration::ZERO, Duration::saturating_add)
            .saturating_add(wait(MAX_DOUBLINGS).saturating_mul(self.max_retries - growing));
        Duration::from_millis(self.timeout_ms)
            .saturating_mul(attempts)
            .saturating_add(waits)
    }

    /// Check that [`Self::worst_case_latency`] fits inside `deadline` (the caller's
    /// cancellation deadline, e.g. the server's `progress_timeout_ms`); `path` is the
    /// section's path and the error names `{path}.timeout_ms`.
    pub fn check_deadline(&self, path: &str, deadline: Duration) -> Result<(), ConfigError> {
        let worst = self.worst_case_latency();
        if worst <= deadline {
            return Ok(());
        }
        Err(ConfigError::invalid(
            format!("{path}.timeout_ms"),
            format!(
                "timeout_ms {} x {} attempts (max_retries {} + 1) plus the waits between \
                 them (each the larger of the backoff and max_retry_after_ms {}) is {} ms, \
                 more than the deadline of {} ms the caller gives an estimate; lower \
                 timeout_ms, max_retries or max_retry_after_ms",
                self.timeout_ms,
                u64::from(self.max_retries) + 1,
                self.max_retries,
                self.max_retry_after_ms,
                worst.as_millis(),
                deadline.as_millis()
            ),
        ))
    }

    /// Check ranges and the URL; `path` is the section's path.
    pub fn validate(&self, path: &str) -> Result<(), ConfigError> {
        let f = |name: &str| format!("{path}.{name}");
        let url = reqwest::Url::parse(&self.base_url)
            .map_err(|e| ConfigError::invalid(f("base_url"), format!("not a URL: {e}")))?;
        if !matches!(url.scheme(), "http" | "https") {
            return Err(ConfigError::invalid(
                f("base_url"),
                format!("scheme must be http or https, got {}", url.scheme()),
            ));
        }
        if self.model.trim().is_empty() {
            return Err(ConfigError::invalid(f("model"), "must not be empty"));
        }
        if !self.temperature.is_finite() || !(0.0..=MAX_TEMPERATURE).contains(&self.temperature) {
            return Err(ConfigError::invalid(
                f("temperature"),
                format!(
                    "must be in [0, {MAX_TEMPERATURE}], got {}",
                    self.temperature
                ),
            ));
        }
        let positive = [
            ("max_tokens", u64::from(self.max_tokens)),
            ("timeout_ms", self.timeout_ms),
            ("connect_timeout_ms", self.connect_timeout_ms),
            ("max_concurrency", self.max_concurrency as u64),
            (
                "breaker_failure_threshold",
                u64::from(self.breaker_failure_threshold),
            ),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(ConfigError::invalid(f(name), "must be at least 1"));
            }
        }
        if self.backoff_max_ms < self.backoff_initial_ms {
            return Err(ConfigError::invalid(
                f("backoff_max_ms"),
                format!(
                    "must be at least backoff_initial_ms ({}), got {}",
                    self.backoff_initial_ms, self.backoff_max_ms
                ),
            ));
        }
        if !(0.0..=1.0).contains(&self.backoff_jitter) {
            return Err(ConfigError::invalid(
                f("backoff_jitter"),
                format!("must be in [0, 1], got {}", self.backoff_jitter),
            ));
        }
        for (name, v) in [
            ("max_image_width", self.max_image_width),
            ("max_image_height", self.max_image_height),
        ] {
            if v < MIN_IMAGE_SIDE {
                return Err(ConfigError::invalid(
                    f(name),
                    format!("must be at least {MIN_IMAGE_SIDE}, got {v}"),
                ));
            }
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err(ConfigError::invalid(
                f("jpeg_quality"),
                format!("must be in 1..=100, got {}", self.jpeg_quality),
            ));
        }
        if self.max_response_bytes < MIN_RESPONSE_BYTES {
            return Err(ConfigError::invalid(
                f("max_response_bytes"),
                format!(
                    "must be at least {MIN_RESPONSE_BYTES}, got {}",
                    self.max_response_bytes
                ),
            ));
        }
        if self.image_cache_entries < MIN_IMAGE_CACHE {
            return Err(ConfigError::invalid(
                f("image_cache_entries"),
                format!(
                    "must be at least {MIN_IMAGE_CACHE}, got {}",
                    self.image_cache_entries
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct File {
        progress: ProgressConfig,
    }

    fn parse(s: &str) -> Result<ProgressConfig, toml::de::Error> {
        toml::from_str::<File>(s).map(|f| f.progress)
    }

    #[test]
    fn default_is_client_and_goal() {
        let c = ProgressConfig::default();
        assert_eq!(c.executed, BackendConfig::Client {});
        assert_eq!(c.imagined, BackendConfig::Goal(GoalConfig::default()));
        c.validate("progress").unwrap();
        assert_eq!(parse("[progress]\n").unwrap(), c);
    }

    #[test]
    fn every_kind_parses() {
        let c = parse(
            r#"
            [progress.executed]
            kind = "openai"
            base_url = "http://10.0.0.1:9000/v1"
            timeout_ms = 500
            max_response_bytes = 65536
            [progress.imagined]
            kind = "goal"
            width = 80
            "#,
        )
        .unwrap();
        let BackendConfig::Openai(o) = &c.executed else {
            panic!("{c:?}")
        };
        assert_eq!(o.base_url, "http://10.0.0.1:9000/v1");
        assert_eq!(o.timeout_ms, 500);
        assert_eq!(o.model, DEFAULT_MODEL);
        assert_eq!(o.max_response_bytes, 65_536);
        assert_eq!(o.max_image_width, MAX_IMAGE_WIDTH);
        assert_eq!(
            OpenAiConfig::default().max_response_bytes,
            DEFAULT_MAX_RESPONSE_BYTES
        );
        assert_eq!(
            c.imagined,
            BackendConfig::Goal(GoalConfig {
                width: 80,
                height: 128
            })
        );
        let c =
            parse("[progress.executed]\nkind = \"none\"\n[progress.imagined]\nkind = \"none\"\n")
                .unwrap();
        assert_eq!(c.executed, BackendConfig::None {});
        assert_eq!(c.imagined, BackendConfig::None {});
    }

    #[test]
    fn unknown_fields_and_kinds_are_rejected() {
        for bad in [
            "[progress.executed]\nkind = \"openai\"\ntimeout = 5\n",
            "[progress.executed]\nkind = \"goal\"\ndepth = 5\n",
            "[progress.executed]\nkind = \"client\"\nvalue = 5\n",
            "[progress.executed]\nkind = \"none\"\nvalue = 5\n",
            "[progress.executed]\nkind = \"grm\"\n",
            "[progress.executed]\nbase_url = \"http://x\"\n",
            "[progress]\nexecuted_role = 1\n",
        ] {
            assert!(parse(bad).is_err(), "accepted: {bad}");
        }
    }

    #[test]
    fn worst_case_latency_adds_attempts_and_waits() {
        let c = OpenAiConfig {
            timeout_ms: 2_000,
            max_retries: 3,
            backoff_initial_ms: 250,
            backoff_max_ms: 800,
            max_retry_after_ms: 300,
            ..OpenAiConfig::default()
        };
        // 4 attempts of 2 s + waits max(250, 300) + max(500, 300) + max(800, 300).
        assert_eq!(c.worst_case_latency(), Duration::from_millis(8_000 + 1_600));
        let no_retries = OpenAiConfig {
            max_retries: 0,
            ..c.clone()
        };
        assert_eq!(no_retries.worst_case_latency(), Duration::from_secs(2));
        let huge = OpenAiConfig {
            timeout_ms: u64::MAX,
            max_retries: u32::MAX,
            ..c.clone()
        };
        assert_eq!(huge.worst_case_latency(), Duration::MAX);
        let many = OpenAiConfig {
            timeout_ms: 1,
            max_retries: 100,
            backoff_initial_ms: 1,
            backoff_max_ms: 1_000_000_000,
            max_retry_after_ms: 0,
            ..c.clone()
        };
        // Waits 1, 2, 4, ... 2^19 ms, then 2^20 ms for each of the other 80 retries.
        let expected = 101 + ((1u64 << 20) - 1) + 80 * (1 << 20);
        assert_eq!(many.worst_case_latency(), Duration::from_millis(expected));

        let progress = ProgressConfig {
            executed: BackendConfig::Openai(c.clone()),
            imagined: BackendConfig::Goal(GoalConfig::default()),
        };
        assert_eq!(
            progress.worst_case_latency(),
            Some(Duration::from_millis(9_600))
        );
        assert_eq!(ProgressConfig::default().worst_case_latency(), None);
        progress
            .check_deadline("progress", Duration::from_millis(9_600))
            .unwrap();
        let e = progress
            .check_deadline("progress", Duration::from_millis(9_599))
            .unwrap_err();
        match e {
            ConfigError::Invalid { field, reason } => {
                assert_eq!(field, "progress.executed.timeout_ms");
                assert!(reason.contains("9600 ms"), "{reason}");
                assert!(reason.contains("9599 ms"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn client_cannot_be_imagined() {
        let c = parse("[progress.imagined]\nkind = \"client\"\n").unwrap();
        assert_eq!(
            c.validate("progress").unwrap_err(),
            ConfigError::ClientCannotServeImagined {
                field: "progress.imagined.kind".into()
            }
        );
    }

    #[test]
    fn ranges_name_the_field() {
        type Mutation = Box<dyn Fn(&mut OpenAiConfig)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (Box::new(|c| c.base_url = "not a url".into()), "base_url"),
            (
                Box::new(|c| c.base_url = "ftp://host/v1".into()),
                "base_url",
            ),
            (Box::new(|c| c.model = " ".into()), "model"),
            (Box::new(|c| c.temperature = f32::NAN), "temperature"),
            (Box::new(|c| c.temperature = 3.0), "temperature"),
            (Box::new(|c| c.max_tokens = 0), "max_tokens"),
            (Box::new(|c| c.timeout_ms = 0), "timeout_ms"),
            (Box::new(|c| c.max_concurrency = 0), "max_concurrency"),
            (Box::new(|c| c.backoff_max_ms = 1), "backoff_max_ms"),
            (Box::new(|c| c.backoff_jitter = 1.5), "backoff_jitter"),
            (Box::new(|c| c.max_image_width = 8), "max_image_width"),
            (Box::new(|c| c.jpeg_quality = 0), "jpeg_quality"),
            (
                Box::new(|c| c.image_cache_entries = 2),
                "image_cache_entries",
            ),
            (
                Box::new(|c| c.max_response_bytes = 1023),
                "max_response_bytes",
            ),
        ];
        for (mutate, field) in cases {
            let mut c = OpenAiConfig::default();
            mutate(&mut c);
            let e = BackendConfig::Openai(c)
                .validate("progress.executed")
                .unwrap_err();
            match e {
                ConfigError::Invalid { field: got, .. } => {
                    assert_eq!(got, format!("progress.executed.{field}"))
                }
                other => panic!("{other:?}"),
            }
        }
        let e = GoalConfig {
            width: 0,
            height: 1,
        }
        .validate("p")
        .unwrap_err();
        assert!(matches!(e, ConfigError::Invalid { ref field, .. } if field == "p.width"));
    }
}
