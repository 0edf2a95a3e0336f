//! Progress-model backends for FaRe.
//!
//! FaRe needs p_t = R(o_t, o_{t+1}, ℓ) ∈ [−1, 1] for every executed chunk (paper Eq. 2) and
//! p̂_q = R(o_t, ô^q_{t,H}, ℓ) for each recovery hypothesis (§III-C, the progress term of Eq. 6). This crate provides
//! one async trait, [`ProgressBackend`], with four backends:
//!
//! - `openai` ([`OpenAiBackend`]): an OpenAI-compatible chat-completions endpoint, e.g. vLLM
//!   serving Robo-Dopamine GRM-2.0-8B-Preview, over reqwest + rustls;
//! - `goal` ([`GoalBackend`]): goal-image distance, for sessions that provide a goal
//!   observation (simulators); its hops integrate through Eq. 3 back to Φ exactly;
//! - `client` ([`ClientBackend`]): the observation carries the value;
//! - `none` ([`NoneBackend`]): no progress, so no recovery.
//!
//! Each of the two roles ([`Role::Executed`], [`Role::Imagined`]) gets its own backend from
//! config ([`ProgressConfig`], `[progress.executed]` / `[progress.imagined]` with a `kind`
//! tag); [`ProgressModels`] holds both. The per-session [`EpisodeContext`] (instruction,
//! first observation, optional goal) is created by the server and passed to every call.
//!
//! Every fault is a typed [`ProgressError`]; nothing panics. Callers treat any error as
//! invalid progress for that step; [`ProgressError::is_disabled`] separates "progress is
//! off" (`none`, or `goal` without a goal) from failures, so decision records can say which.
//!
//! ```no_run
//! # async fn demo(first: Vec<image::RgbImage>, next: Vec<image::RgbImage>) -> Result<(), Box<dyn std::error::Error>> {
//! use fare_progress::{EpisodeContext, Observation, ProgressConfig, ProgressModels};
//! let models = ProgressModels::from_config(&ProgressConfig::default(), "progress")?;
//! let o0 = Observation::new(first)?;
//! let ctx = EpisodeContext::new("stack the bowls", o0.clone(), None)?;
//! let o1 = Observation::new(next)?.with_reported_progress(0.1)?;
//! let p = models.estimate_executed(&ctx, &o0, &o1).await.ok().map(|e| e.value);
//! # Ok(()) }
//! ```
//!
//! # Choices where the spec is silent
//! - **Reference end.** GRM's second image is "the task completed"; FaRe runs online with
//!   no such image, so it is a blank placeholder (`placeholder_rgb`, default white, at the
//!   downscaled size of the front view). `reference_end = "session_goal"` sends the
//!   session's goal front view instead when there is one.
//! - **Front view** is view 0 of an observation (RoboTwin camera order).
//! - **Breaker accounting** is per estimate (after its retries), and only endpoint faults
//!   count (connect, timeout, transport, HTTP errors, 429, malformed JSON, empty choices).
//!   An unparsable answer is a working endpoint with a bad answer: it is `Unparsable`,
//!   never 0, but it does not open the breaker. A request its caller cancels while it is at
//!   the endpoint (the server's deadline expiring on an endpoint that accepted and never
//!   answered) counts as a failure, like a timeout. The half-open state lets exactly one
//!   trial request through; a trial cancelled before it was sent frees the slot.
//! - **Retries** cover connect/timeout/transport faults, 5xx and 429; other 4xx, malformed
//!   JSON and empty choices are not retried (they would fail the same way). A Retry-After
//!   longer than `max_retry_after_ms` fails at once instead of stalling the robot.
//! - **`goal` without a goal observation** acts as `none` ([`ProgressError::NoGoalObservation`]
//!   is a "disabled" error), which is how the embedded default "`goal` when the session has
//!   a goal observation, otherwise `none`" is realised. d_0 ≈ 0 (the first observation is
//!   the goal) is [`ProgressError::DegenerateGoal`].
//! - **Images** are downscaled with a triangle filter to fit 320×240 (never upscaled) and
//!   encoded as baseline JPEG, quality 90, 4:2:0 chroma; equal pixels give equal bytes, and
//!   a bounded cache keyed by a 128-bit xxh3 hash of the pixels reuses the encoded URL.
//!
//! # Layout
//! - [`backend`]: the [`ProgressBackend`] trait, [`Role`], [`BackendKind`],
//!   [`ProgressEstimate`], [`HealthReport`], [`estimate_batch`].
//! - [`observation`]: [`Observation`] (views in camera order) and [`EpisodeContext`].
//! - [`config`]: serde config of both roles with documented defaults.
//! - [`roles`]: [`ProgressModels`], the two roles built from config.
//! - [`openai`]: the GRM client; submodules `prompt` (template), `encode` (JPEG data URLs
//!   with a byte-identical cache), `parse` (score parsing).
//! - [`goal`]: the goal-image distance backend and its Φ / hop math.
//! - [`imaging`]: a fast fixed-point triangle-filter resampler.
//! - [`client`], [`none`]: the client-reported and disabled backends.
//! - [`breaker`]: the circuit breaker with an injectable [`Clock`].
//! - [`retry`]: backoff with jitter, Retry-After, the injectable [`Sleeper`].
//! - [`probe`]: what `fare progress-probe` runs.
//! - [`error`]: [`ProgressError`], [`ErrorKind`], [`ConfigError`].

pub mod backend;
pub mod breaker;
pub mod client;
pub mod config;
pub mod error;
pub mod goal;
pub mod imaging;
pub mod none;
pub mod observation;
pub mod openai;
pub mod probe;
pub mod retry;
pub mod roles;

pub use backend::{
    estimate_batch, BackendKind, HealthReport, ProgressBackend, ProgressEstimate, Role,
};
pub use breaker::{BreakerSnapshot, BreakerState, CircuitBreaker, Clock, ManualClock, SystemClock};
pub use client::ClientBackend;
pub use config::{BackendConfig, GoalConfig, OpenAiConfig, ProgressConfig, ReferenceEnd};
pub use error::{ConfigError, ErrorKind, ProgressError};
pub use goal::GoalBackend;
pub use none::NoneBackend;
pub use observation::{EpisodeContext, Hop, Observation};
pub use openai::{OpenAiBackend, OpenAiOptions, OpenAiStats};
pub use probe::{progress_probe, ProbeOptions, ProbeResult};
pub use retry::{RecordingSleeper, Sleeper, TokioSleeper};
pub use roles::{ProgressModels, RolesHealth};
