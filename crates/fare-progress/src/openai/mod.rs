//! The `openai` backend: an OpenAI-compatible chat-completions endpoint serving a GRM
//! checkpoint (vLLM serving Robo-Dopamine GRM-2.0-8B-Preview in deployment).
//!
//! One estimate = one user message holding the eight images in GRM order, each after its
//! label line (reference start, reference end / placeholder, BEFORE × 3, AFTER × 3), sent
//! with temperature 0 and a small `max_tokens`; the answer's `<score>±NN%</score>` is the
//! hop p = NN/100. Retries with exponential backoff and jitter (honouring Retry-After on
//! 429), a concurrency limit, a cap on the response size, and a circuit breaker are built
//! in.
//!
//! What the breaker counts: the endpoint's own failures (an error status, a timeout or a
//! broken connection of a request that was sent, a response that is not a chat completion
//! or is larger than `max_response_bytes`), and an estimate cancelled by its caller while
//! its request is at the endpoint or waiting to be resent after a failed attempt. An
//! estimate cancelled before its request was sent — while encoding the images, or queued
//! for a slot of the concurrency limit behind requests to a slow endpoint — counts nothing
//! ([`OpenAiStats::cancelled_unsent`]): the request is marked in flight only once its slot
//! is held and it is handed to the HTTP client.

pub mod encode;
pub mod parse;
pub mod prompt;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use async_trait::async_trait;
use reqwest::header::{HeaderValue, CONTENT_TYPE, RETRY_AFTER};
use reqwest::{StatusCode, Url};
use serde::{Deserialize, Serialize};
use tokio::sync::Semaphore;

use crate::backend::{BackendKind, HealthReport, ProgressBackend, ProgressEstimate};
use crate::breaker::{
    BreakerConfig, BreakerPermit, BreakerSnapshot, CircuitBreaker, Clock, SystemClock,
};
use crate::config::{OpenAiConfig, ReferenceEnd};
use crate::error::{ConfigError, ProgressError};
use crate::observation::{EpisodeContext, Hop, Observation, FRONT_VIEW};
use crate::retry::{parse_retry_after, Backoff, Sleeper, TokioSleeper};

use encode::{ImageEncoder, ViewRef};
use prompt::{ContentPart, PromptTemplate};

/// Characters of an error body kept in [`ProgressError::Http`].
const ERROR_BODY_CHARS: usize = 512;
/// Bytes of an error status's body read for [`ProgressError::Http`] (the rest is not
/// read): enough for [`ERROR_BODY_CHARS`] characters of up to four bytes each.
const ERROR_BODY_BYTES: usize = ERROR_BODY_CHARS * 4;
/// Path appended to a base URL given without one.
const DEFAULT_API_PATH: &str = "/v1";

/// Injectable parts of the backend, for tests and for sharing a clock.
#[derive(Debug, Clone)]
pub struct OpenAiOptions {
    /// Config path used in error messages (e.g. `progress.executed`).
    pub field_path: String,
    /// Where the caller's own file keeps the OpenAI settings, when that is a section shared
    /// by both roles (a `fare serve` file's `progress.openai`): [`crate::roles::build_backend`]
    /// then names its keys there instead of under the role's path. `None`: the role's path.
    pub openai_section: Option<String>,
    /// The breaker's clock.
    pub clock: Arc<dyn Clock>,
    /// What waits between retries.
    pub sleeper: Arc<dyn Sleeper>,
}

impl Default for OpenAiOptions {
    fn default() -> Self {
        OpenAiOptions {
            field_path: "openai".to_owned(),
            openai_section: None,
            clock: Arc::new(SystemClock),
            sleeper: Arc::new(TokioSleeper),
        }
    }
}

/// Counters of one backend since it was built (for metrics and tests).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct OpenAiStats {
    /// Estimates asked for.
    pub estimates: u64,
    /// HTTP requests sent (attempts, including retries).
    pub requests: u64,
    /// Retries (requests after the first of an estimate).
    pub retries: u64,
    /// Estimates that ended in an endpoint failure.
    pub endpoint_failures: u64,
    /// Answers without a parsable score.
    pub unparsable: u64,
    /// Estimates refused by the open circuit breaker.
    pub circuit_rejections: u64,
    /// Estimates cancelled by their caller (a deadline) while the request was at the
    /// endpoint, or waiting to be resent after a failed attempt; each counts as a breaker
    /// failure (not in `endpoint_failures`).
    pub cancelled: u64,
    /// Estimates cancelled by their caller before their request was sent (while encoding,
    /// or queued for a concurrency slot); not breaker failures.
    pub cancelled_unsent: u64,
    /// Images served from the encoded-image cache.
    pub image_cache_hits: u64,
    /// Images JPEG-encoded.
    pub image_cache_misses: u64,
}

#[derive(Debug, Default)]
struct Counters {
    estimates: AtomicU64,
    requests: AtomicU64,
    retries: AtomicU64,
    endpoint_failures: AtomicU64,
    unparsable: AtomicU64,
    circuit_rejections: AtomicU64,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

/// The `openai` backend. Build once and share (`Arc`) across sessions: the HTTP connection
/// pool, the encoded-image cache, the concurrency limit and the breaker are per backend.
/// Its `Debug` shows whether an API key is set, never the key.
pub struct OpenAiBackend {
    cfg: OpenAiConfig,
    chat_url: Url,
    models_url: Url,
    http: reqwest::Client,
    api_key: Option<String>,
    template: PromptTemplate,
    encoder: ImageEncoder,
    breaker: CircuitBreaker,
    limiter: Semaphore,
    backoff: Backoff,
    sleeper: Arc<dyn Sleeper>,
    counters: Counters,
    /// The config path of `max_response_bytes`, for [`ProgressError::ResponseTooLarge`].
    max_response_field: String,
}

/// Why a bounded read of a response body stopped short.
enum BodyError {
    /// The transport failed (or timed out) while reading.
    Transport(reqwest::Error),
    /// The body is larger than the cap; `content_length` when it was declared.
    TooLarge { content_length: Option<u64> },
}

/// Grow `buf` to hold `extra` more bytes without its capacity passing `limit`
/// (`buf.len() + extra <= limit`): doubling, as `Vec` does, but clamped to the cap.
fn reserve_within(buf: &mut Vec<u8>, extra: usize, limit: usize) {
    let needed = buf.len() + extra;
    if needed > buf.capacity() {
        let target = needed.max(buf.capacity().saturating_mul(2)).min(limit);
        buf.reserve_exact(target - buf.len());
    }
}

/// The body of `resp`, at most `limit` bytes. A declared Content-Length over `limit` is
/// refused before any of the body is read; a body without one (chunked transfer) is read
/// chunk by chunk and refused as soon as it passes `limit`. The buffer's capacity never
/// exceeds `limit`; beyond it, only the transport chunk being looked at is in memory.
async fn read_bounded(resp: &mut reqwest::Response, limit: usize) -> Result<Vec<u8>, BodyError> {
    let declared = resp.content_length();
    if let Some(n) = declared {
        if n > limit as u64 {
            return Err(BodyError::TooLarge {
                content_length: Some(n),
            });
        }
    }
    let initial = declared.map_or(0, |n| n as usize).min(limit);
    let mut buf = Vec::with_capacity(initial);
    while let Some(chunk) = resp.chunk().await.map_err(BodyError::Transport)? {
        if chunk.len() > limit - buf.len() {
            return Err(BodyError::TooLarge {
                content_length: declared,
            });
        }
        reserve_within(&mut buf, chunk.len(), limit);
        buf.extend_from_slice(&chunk);
    }
    Ok(buf)
}

/// The first `max` bytes of `resp`'s body, for an error message: the rest is not read, and
/// a transport failure ends the prefix where it happened (the status is the error).
async fn read_prefix(resp: &mut reqwest::Response, max: usize) -> Vec<u8> {
    let mut buf = Vec::new();
    while buf.len() < max {
        match resp.chunk().await {
            Ok(Some(chunk)) => {
                let take = chunk.len().min(max - buf.len());
                buf.extend_from_slice(&chunk[..take]);
            }
            Ok(None) | Err(_) => break,
        }
    }
    buf
}

/// One failed attempt: the error and, for a 429, the Retry-After it carried.
struct AttemptError {
    error: ProgressError,
    retry_after: Option<Duration>,
}

impl From<ProgressError> for AttemptError {
    fn from(error: ProgressError) -> Self {
        AttemptError {
            error,
            retry_after: None,
        }
    }
}

#[derive(Serialize)]
struct ChatRequest<'a> {
    model: &'a str,
    messages: [UserMessage<'a>; 1],
    temperature: f32,
    max_tokens: u32,
}

#[derive(Serialize)]
struct UserMessage<'a> {
    role: &'static str,
    content: Vec<ContentPart<'a>>,
}

#[derive(Deserialize)]
struct ChatCompletion {
    choices: Vec<Choice>,
}

#[derive(Deserialize)]
struct Choice {
    message: ChoiceMessage,
}

#[derive(Deserialize)]
struct ChoiceMessage {
    #[serde(default)]
    content: Option<serde_json::Value>,
}

#[derive(Deserialize)]
struct ModelList {
    data: Vec<ModelEntry>,
}

#[derive(Deserialize)]
struct ModelEntry {
    id: String,
}

/// `base` with `/v1` when it has no path, then `/{leaf}`.
fn api_url(base: &Url, leaf: &str) -> Url {
    let mut url = base.clone();
    let path = base.path().trim_end_matches('/');
    let path = if path.is_empty() {
        DEFAULT_API_PATH
    } else {
        path
    };
    url.set_path(&format!("{path}/{leaf}"));
    url
}

/// The whole error chain as one line (reqwest's top-level message alone is vague).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut src = e.source();
    while let Some(s) = src {
        out.push_str(": ");
        out.push_str(&s.to_string());
        src = s.source();
    }
    out
}

fn truncate(s: &str, chars: usize) -> String {
    match s.char_indices().nth(chars) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_owned(),
    }
}

impl std::fmt::Debug for OpenAiBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAiBackend")
            .field("chat_url", &self.chat_url.as_str())
            .field("model", &self.cfg.model)
            .field("api_key", &self.api_key.as_ref().map(|_| "<set>"))
            .field("breaker", &self.breaker)
            .finish_non_exhaustive()
    }
}

impl OpenAiBackend {
    /// Validate `cfg`, load the template and build the HTTP client.
    pub fn new(cfg: OpenAiConfig) -> Result<Self, ConfigError> {
        Self::with_options(cfg, OpenAiOptions::default())
    }

    /// [`Self::new`] with an injected clock / sleeper and a config path for errors.
    pub fn with_options(cfg: OpenAiConfig, opts: OpenAiOptions) -> Result<Self, ConfigError> {
        let path = opts.field_path.as_str();
        cfg.validate(path)?;
        let template = match &cfg.prompt_template {
            Some(p) => PromptTemplate::load(p, &format!("{path}.prompt_template"))?,
            None => PromptTemplate::embedded(),
        };
        let base = Url::parse(&cfg.base_url)
            .map_err(|e| ConfigError::invalid(format!("{path}.base_url"), e.to_string()))?;
        // reqwest is built without a bundled crypto provider; install ring's as the process
        // default unless the binary already chose one (then this is a no-op). ring rather
        // than aws-lc-rs keeps the C build small on our 2-core builders; rustls deprecates it
        // only for lacking post-quantum key exchange, which a loopback/LAN vLLM endpoint
        // does not need.
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        let http = reqwest::Client::builder()
            .timeout(Duration::from_millis(cfg.timeout_ms))
            .connect_timeout(Duration::from_millis(cfg.connect_timeout_ms))
            .build()
            .map_err(|e| ConfigError::HttpClient {
                detail: error_chain(&e),
            })?;
        let api_key = cfg
            .api_key_env
            .as_deref()
            .and_then(|var| std::env::var(var).ok())
            .map(|k| k.trim().to_owned())
            .filter(|k| !k.is_empty());
        Ok(OpenAiBackend {
            chat_url: api_url(&base, "chat/completions"),
            models_url: api_url(&base, "models"),
            http,
            api_key,
            template,
            encoder: ImageEncoder::new(
                cfg.max_image_width,
                cfg.max_image_height,
                cfg.jpeg_quality,
                cfg.image_cache_entries,
            ),
            breaker: CircuitBreaker::new(
                BreakerConfig {
                    failure_threshold: cfg.breaker_failure_threshold,
                    cooldown: Duration::from_millis(cfg.breaker_cooldown_ms),
                },
                opts.clock,
            ),
            limiter: Semaphore::new(cfg.max_concurrency),
            backoff: Backoff {
                initial: Duration::from_millis(cfg.backoff_initial_ms),
                max: Duration::from_millis(cfg.backoff_max_ms),
                jitter: cfg.backoff_jitter,
            },
            sleeper: opts.sleeper,
            counters: Counters::default(),
            max_response_field: format!("{path}.max_response_bytes"),
            cfg,
        })
    }

    /// The config it was built from.
    pub fn config(&self) -> &OpenAiConfig {
        &self.cfg
    }

    /// The prompt template in use.
    pub fn template(&self) -> &PromptTemplate {
        &self.template
    }

    /// The chat-completions URL requests go to.
    pub fn chat_url(&self) -> &Url {
        &self.chat_url
    }

    /// The circuit breaker (its state is also in [`ProgressBackend::breaker`]).
    pub fn circuit_breaker(&self) -> &CircuitBreaker {
        &self.breaker
    }

    /// Counters since construction.
    pub fn stats(&self) -> OpenAiStats {
        let c = &self.counters;
        let (hits, misses) = self.encoder.counts();
        OpenAiStats {
            estimates: c.estimates.load(Ordering::Relaxed),
            requests: c.requests.load(Ordering::Relaxed),
            retries: c.retries.load(Ordering::Relaxed),
            endpoint_failures: c.endpoint_failures.load(Ordering::Relaxed),
            unparsable: c.unparsable.load(Ordering::Relaxed),
            circuit_rejections: c.circuit_rejections.load(Ordering::Relaxed),
            cancelled: self.breaker.cancelled(),
            cancelled_unsent: self.breaker.cancelled_unsent(),
            image_cache_hits: hits,
            image_cache_misses: misses,
        }
    }

    /// The eight data URLs in GRM order.
    async fn images(
        &self,
        ctx: &EpisodeContext,
        before: &Observation,
        after: &Observation,
    ) -> Result<Vec<std::sync::Arc<str>>, ProgressError> {
        let start = ctx.reference_start();
        let goal_front = match self.cfg.reference_end {
            ReferenceEnd::SessionGoal => ctx.goal(),
            ReferenceEnd::Placeholder => None,
        };
        let mut refs = vec![ViewRef {
            views: start.views_arc().clone(),
            index: FRONT_VIEW,
        }];
        if let Some(goal) = goal_front {
            refs.push(ViewRef {
                views: goal.views_arc().clone(),
                index: FRONT_VIEW,
            });
        }
        for obs in [before, after] {
            refs.extend((0..obs.num_views()).map(|index| ViewRef {
                views: obs.views_arc().clone(),
                index,
            }));
        }
        let mut urls = self.encoder.data_urls(&refs).await?;
        if goal_front.is_none() {
            let front = start.front();
            let (w, h) = self.encoder.target_size(front.width(), front.height());
            urls.insert(1, self.encoder.placeholder(w, h, self.cfg.placeholder_rgb)?);
        }
        Ok(urls)
    }

    fn body(&self, task: &str, images: &[std::sync::Arc<str>]) -> Result<Vec<u8>, ProgressError> {
        let req = ChatRequest {
            model: &self.cfg.model,
            messages: [UserMessage {
                role: "user",
                content: self.template.render(task, images),
            }],
            temperature: self.cfg.temperature,
            max_tokens: self.cfg.max_tokens,
        };
        serde_json::to_vec(&req).map_err(|e| ProgressError::Internal {
            detail: format!("cannot serialize the request: {e}"),
        })
    }

    fn classify(&self, e: &reqwest::Error) -> ProgressError {
        if e.is_timeout() {
            ProgressError::Timeout {
                timeout_ms: self.cfg.timeout_ms,
            }
        } else if e.is_connect() {
            ProgressError::Connect {
                url: self.chat_url.to_string(),
                detail: error_chain(e),
            }
        } else {
            ProgressError::Transport {
                detail: error_chain(e),
            }
        }
    }

    fn authorized(&self, req: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.api_key {
            Some(key) => req.bearer_auth(key),
            None => req,
        }
    }

    /// The body of a response, bounded by `max_response_bytes`.
    async fn body_within_cap(
        &self,
        resp: &mut reqwest::Response,
    ) -> Result<Vec<u8>, ProgressError> {
        read_bounded(resp, self.cfg.max_response_bytes)
            .await
            .map_err(|e| match e {
                BodyError::Transport(e) => self.classify(&e),
                BodyError::TooLarge { content_length } => ProgressError::ResponseTooLarge {
                    field: self.max_response_field.clone(),
                    limit_bytes: self.cfg.max_response_bytes as u64,
                    content_length,
                },
            })
    }

    /// One HTTP attempt; on success, the answer text.
    async fn attempt(&self, body: &[u8]) -> Result<String, AttemptError> {
        bump(&self.counters.requests);
        let req = self
            .http
            .post(self.chat_url.clone())
            .header(CONTENT_TYPE, HeaderValue::from_static("application/json"))
            .body(body.to_vec());
        let mut resp = self
            .authorized(req)
            .send()
            .await
            .map_err(|e| self.classify(&e))?;
        let status = resp.status();
        if status == StatusCode::TOO_MANY_REQUESTS {
            let retry_after = resp
                .headers()
                .get(RETRY_AFTER)
                .and_then(|v| v.to_str().ok())
                .and_then(parse_retry_after);
            return Err(AttemptError {
                error: ProgressError::RateLimited {
                    retry_after_ms: retry_after.map(|d| d.as_millis() as u64),
                },
                retry_after,
            });
        }
        if !status.is_success() {
            let limit = ERROR_BODY_BYTES.min(self.cfg.max_response_bytes);
            let prefix = read_prefix(&mut resp, limit).await;
            return Err(ProgressError::Http {
                status: status.as_u16(),
                body: truncate(&String::from_utf8_lossy(&prefix), ERROR_BODY_CHARS),
            }
            .into());
        }
        let bytes = self.body_within_cap(&mut resp).await?;
        let completion: ChatCompletion =
            serde_json::from_slice(&bytes).map_err(|e| ProgressError::MalformedResponse {
                detail: format!(
                    "{e} in {}",
                    truncate(&String::from_utf8_lossy(&bytes), ERROR_BODY_CHARS)
                ),
            })?;
        let choice = completion
            .choices
            .into_iter()
            .next()
            .ok_or(ProgressError::EmptyChoices)?;
        Ok(content_text(choice.message.content))
    }

    fn retryable(e: &ProgressError) -> bool {
        match e {
            ProgressError::Connect { .. }
            | ProgressError::Timeout { .. }
            | ProgressError::Transport { .. }
            | ProgressError::RateLimited { .. } => true,
            ProgressError::Http { status, .. } => *status >= 500,
            _ => false,
        }
    }

    /// Attempts with retries; returns the answer text and the attempts used.
    ///
    /// `permit` is marked in flight only once a concurrency slot is held, right before the
    /// request is handed to the HTTP client, so an estimate cancelled while it queues for
    /// its first slot is not counted against the endpoint. It stays in flight through the
    /// waits before a retry (the backoff, the next slot): the attempt before failed at the
    /// endpoint, and a cancellation then still counts that failure.
    async fn send(
        &self,
        body: &[u8],
        permit: &mut BreakerPermit<'_>,
    ) -> (Result<String, ProgressError>, u32) {
        let mut attempts = 0;
        loop {
            attempts += 1;
            let outcome = match self.limiter.acquire().await {
                Ok(_slot) => {
                    permit.in_flight();
                    self.attempt(body).await
                }
                // The semaphore is never closed; report rather than panic if it were.
                Err(_) => Err(ProgressError::Internal {
                    detail: "concurrency limiter closed".into(),
                }
                .into()),
            };
            let failure = match outcome {
                Ok(text) => return (Ok(text), attempts),
                Err(f) => f,
            };
            if !Self::retryable(&failure.error) || attempts > self.cfg.max_retries {
                return (Err(failure.error), attempts);
            }
            let wait = match failure.retry_after {
                Some(ra) if ra > Duration::from_millis(self.cfg.max_retry_after_ms) => {
                    return (Err(failure.error), attempts);
                }
                Some(ra) => ra,
                None => self.backoff.delay_random(attempts - 1),
            };
            bump(&self.counters.retries);
            self.sleeper.sleep(wait).await;
        }
    }
}

/// The answer text of `choices[0].message.content`: a string, or the concatenated text
/// parts of an array; missing/null is the empty answer (which then fails to parse).
fn content_text(content: Option<serde_json::Value>) -> String {
    match content {
        Some(serde_json::Value::String(s)) => s,
        Some(serde_json::Value::Array(parts)) => parts
            .iter()
            .filter_map(|p| p.get("text").and_then(|t| t.as_str()))
            .collect::<Vec<_>>()
            .join(""),
        _ => String::new(),
    }
}

#[async_trait]
impl ProgressBackend for OpenAiBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Openai
    }

    async fn estimate(&self, hop: Hop<'_>) -> Result<ProgressEstimate, ProgressError> {
        let started = Instant::now();
        bump(&self.counters.estimates);
        let ctx = hop.ctx();
        if ctx.instruction().trim().is_empty() {
            return Err(ProgressError::invalid(
                "instruction",
                "GRM needs the task instruction; it is empty",
            ));
        }
        if ctx.num_views() != self.template.views() {
            return Err(ProgressError::invalid(
                "after.views",
                format!(
                    "the prompt template has slots for {} views per set, the episode has {}",
                    self.template.views(),
                    ctx.num_views()
                ),
            ));
        }
        let mut permit = self.breaker.try_acquire().inspect_err(|_| {
            bump(&self.counters.circuit_rejections);
        })?;
        // Encoding failures are ours, not the endpoint's: the permit is released (and a
        // cancellation while encoding is not counted either: nothing was sent).
        let body = match self.images(ctx, hop.before(), hop.after()).await {
            Ok(images) => self.body(ctx.instruction(), &images),
            Err(e) => Err(e),
        };
        let body = match body {
            Ok(b) => b,
            Err(e) => {
                permit.release();
                return Err(e);
            }
        };
        // `send` marks the permit in flight once the request holds a concurrency slot and is
        // sent: from then on a cancellation (the caller's deadline dropping this future while
        // the endpoint hangs) counts as an endpoint failure, recorded by the permit's drop
        // guard. Cancelled while still queued for a slot, it counts nothing.
        let (answer, attempts) = self.send(&body, &mut permit).await;
        let answer = match answer {
            Ok(a) => {
                permit.success();
                a
            }
            Err(e) => {
                if e.is_endpoint_failure() {
                    bump(&self.counters.endpoint_failures);
                    permit.failure();
                } else {
                    permit.release();
                }
                return Err(e);
            }
        };
        match parse::parse_score(&answer) {
            Some(value) => Ok(ProgressEstimate {
                value,
                backend: BackendKind::Openai,
                raw: Some(answer),
                attempts,
                latency_ms: started.elapsed().as_secs_f64() * 1e3,
            }),
            None => {
                bump(&self.counters.unparsable);
                Err(ProgressError::Unparsable { raw: answer })
            }
        }
    }

    async fn health(&self) -> HealthReport {
        let breaker = Some(self.breaker.snapshot());
        let report = |healthy: bool, detail: String, models: Vec<String>| HealthReport {
            backend: BackendKind::Openai,
            healthy,
            detail,
            models,
            breaker: breaker.clone(),
        };
        let req = self.authorized(self.http.get(self.models_url.clone()));
        let mut resp = match req.send().await {
            Ok(r) => r,
            Err(e) => {
                return report(
                    false,
                    format!("GET {}: {}", self.models_url, self.classify(&e)),
                    Vec::new(),
                )
            }
        };
        let status = resp.status();
        if !status.is_success() {
            return report(
                false,
                format!("GET {} answered HTTP {}", self.models_url, status.as_u16()),
                Vec::new(),
            );
        }
        let bytes = match self.body_within_cap(&mut resp).await {
            Ok(b) => b,
            Err(e) => return report(false, format!("GET {}: {e}", self.models_url), Vec::new()),
        };
        let models: Vec<String> = match serde_json::from_slice::<ModelList>(&bytes) {
            Ok(list) => list.data.into_iter().map(|m| m.id).collect(),
            Err(e) => {
                return report(
                    false,
                    format!("GET {}: malformed model list: {e}", self.models_url),
                    Vec::new(),
                )
            }
        };
        if !models.contains(&self.cfg.model) {
            return report(
                false,
                format!(
                    "the endpoint does not serve model {:?} (it lists {:?})",
                    self.cfg.model, models
                ),
                models,
            );
        }
        if breaker.as_ref().is_some_and(|b| b.state == "open") {
            return report(
                false,
                "endpoint reachable, but the circuit breaker is open after recent failures".into(),
                models,
            );
        }
        report(true, format!("serving {:?}", self.cfg.model), models)
    }

    fn breaker(&self) -> Option<BreakerSnapshot> {
        Some(self.breaker.snapshot())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn api_urls() {
        let u = |s: &str| Url::parse(s).unwrap();
        assert_eq!(
            api_url(&u("http://h:8000/v1"), "models").as_str(),
            "http://h:8000/v1/models"
        );
        assert_eq!(
            api_url(&u("http://h:8000/v1/"), "chat/completions").as_str(),
            "http://h:8000/v1/chat/completions"
        );
        assert_eq!(
            api_url(&u("http://h:8000"), "models").as_str(),
            "http://h:8000/v1/models"
        );
        assert_eq!(
            api_url(&u("https://h/openai/v1"), "models").as_str(),
            "https://h/openai/v1/models"
        );
    }

    #[test]
    fn content_shapes() {
        assert_eq!(content_text(Some(serde_json::json!("a"))), "a");
        assert_eq!(
            content_text(Some(
                serde_json::json!([{"type":"text","text":"<score>"}, {"text":"+1%</score>"}])
            )),
            "<score>+1%</score>"
        );
        assert_eq!(content_text(None), "");
        assert_eq!(content_text(Some(serde_json::Value::Null)), "");
    }

    #[test]
    fn the_api_key_is_trimmed_and_never_shown() {
        let var = "FARE_PROGRESS_TEST_KEY_DEBUG";
        // (the variable is this test's own: no other test reads it)
        std::env::set_var(var, "s3cret-key\n");
        let b = OpenAiBackend::new(OpenAiConfig {
            api_key_env: Some(var.to_owned()),
            ..OpenAiConfig::default()
        })
        .unwrap();
        assert_eq!(b.api_key.as_deref(), Some("s3cret-key"));
        let shown = format!("{b:?}");
        assert!(!shown.contains("s3cret"), "{shown}");
        assert!(shown.contains("<set>"), "{shown}");
    }

    #[test]
    fn truncation() {
        assert_eq!(truncate("abc", 5), "abc");
        assert_eq!(truncate("abcdef", 3), "abc…");
    }

    #[test]
    fn config_errors_name_the_path() {
        let cfg = OpenAiConfig {
            prompt_template: Some("/nonexistent/grm.txt".into()),
            ..OpenAiConfig::default()
        };
        let e = OpenAiBackend::with_options(
            cfg,
            OpenAiOptions {
                field_path: "progress.imagined".into(),
                ..OpenAiOptions::default()
            },
        )
        .unwrap_err();
        assert!(
            matches!(e, ConfigError::TemplateRead { ref field, .. } if field == "progress.imagined.prompt_template"),
            "{e:?}"
        );
    }
}
