//! The fare gRPC daemon as a library: configuration, the engine boundary, session actors,
//! the tonic services (fare.v1, health, reflection), traces, metrics and the error mapping.
//! The `fare` binary (crate `fare-cli`) only parses flags, installs subscribers and calls
//! [`server::start`].
//!
//! The gRPC layer never touches tensors: handlers hold session ids and talk to one actor
//! task per session through bounded queues; the actor drives the [`engine::Engine`] (blocking
//! model work, on the [`pool::EnginePool`]), the [`engine::Controller`] (sans-I/O FaRe) and
//! the [`engine::ProgressSource`] (async). See `engine.rs` for the step, stage by stage.
//! `fare serve` runs [`wam::WamEngine`] (LingBot-VA in candle with the Wan2.2 VAE and umT5),
//! [`controller::FareController`] and [`progress::ModelProgressFactory`].
//!
//! # Layout
//! - [`config`]: TOML schema, `fare serve` flags, layering default < file < env < flags.
//! - [`engine`]: the boundary traits (`Engine`, `Controller`, `ProgressSource`) and types.
//! - [`pool`]: bounded blocking-job pool (RESOURCE_EXHAUSTED when full).
//! - [`session`]: the per-session actor and the step loop (speculative Continue, atomic commit).
//! - [`manager`]: session table, limits, idle expiry, readiness.
//! - [`service`]: the `fare.v1.WorldActionService` handlers.
//! - [`auth`]: optional API key (UNAUTHENTICATED).
//! - [`server`]: assembly with health and reflection, warm-up, graceful shutdown.
//! - [`transport`]: the gRPC listener's connections, bounded (cap, first-byte timeout).
//! - [`trace`]: append-only JSONL traces with content-addressed PNG views.
//! - [`metrics`]: the `fare_*` Prometheus metrics and their exporter.
//! - [`error`]: `ServerError`, `EngineError` and the one `From<ServerError> for Status`.
//! - [`activity`]: warm-up and step stages reported to progress displays.
//! - [`ws`]: the websocket front end (LingBot-VA's / openpi's msgpack protocol).
//! - [`wam`]: the model engine (`impl Engine` over fare-wam + fare-encoders).
//! - [`controller`]: the FaRe controller (`impl Controller` over fare-controller) and the
//!   decision-record conversion.
//! - [`progress`]: the progress estimator (`impl ProgressFactory` over fare-progress).
//! - `testing` (feature `test-double`): test doubles of the boundary, for tests only.

pub mod activity;
pub mod auth;
pub mod config;
pub mod controller;
pub mod engine;
pub mod error;
pub mod heap;
pub mod manager;
pub mod metrics;
pub mod pool;
pub mod progress;
pub mod server;
pub mod service;
pub mod session;
#[cfg(any(test, feature = "test-double"))]
pub mod testing;
pub mod trace;
pub mod transport;
pub mod wam;
pub mod ws;

#[cfg(test)]
mod tests;

pub use config::{Config, ServeArgs};
pub use error::{EngineError, ServerError};
