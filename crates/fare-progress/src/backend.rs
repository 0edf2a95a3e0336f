//! The [`ProgressBackend`] trait every backend implements, its result types, and the
//! concurrent [`estimate_batch`] helper.

use std::fmt;
use std::time::Duration;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

use crate::breaker::BreakerSnapshot;
use crate::error::ProgressError;
use crate::observation::{EpisodeContext, Hop, Observation};

/// Which backend produced (or failed to produce) an estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// OpenAI-compatible chat-completions endpoint (vLLM serving Robo-Dopamine GRM).
    Openai,
    /// Goal-image distance.
    Goal,
    /// The client reports progress with its observations.
    Client,
    /// No progress (recovery off).
    None,
}

impl BackendKind {
    /// The config tag (`kind = "..."`).
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Openai => "openai",
            BackendKind::Goal => "goal",
            BackendKind::Client => "client",
            BackendKind::None => "none",
        }
    }

    /// Whether a backend of this kind can serve `role`: `client` cannot serve
    /// [`Role::Imagined`], since nobody can report the progress of an imagined frame.
    pub fn supports(self, role: Role) -> bool {
        !(self == BackendKind::Client && role == Role::Imagined)
    }
}

impl std::str::FromStr for BackendKind {
    type Err = String;

    /// The config tag: `openai`, `goal`, `client` or `none`.
    fn from_str(s: &str) -> Result<Self, String> {
        [
            BackendKind::Openai,
            BackendKind::Goal,
            BackendKind::Client,
            BackendKind::None,
        ]
        .into_iter()
        .find(|k| k.as_str() == s)
        .ok_or_else(|| {
            format!("unknown progress backend {s:?}: expected openai, goal, client or none")
        })
    }
}

impl fmt::Display for BackendKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The two roles FaRe asks progress for; each has its own backend in config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// p_t = R(o_t, o_{t+1}, ℓ) for the chunk the robot really executed (paper Eq. 2).
    Executed,
    /// p̂_q = R(o_t, ô^q_{t,H}, ℓ) for a recovery hypothesis' last imagined frame (§III-C, the progress term of Eq. 6).
    Imagined,
}

impl Role {
    /// The config key (`[progress.executed]`, `[progress.imagined]`).
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Executed => "executed",
            Role::Imagined => "imagined",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A valid progress estimate: the hop p ∈ [−1, 1] from BEFORE to AFTER, to be integrated
/// with Eq. 3 by the controller.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProgressEstimate {
    /// p ∈ [−1, 1].
    pub value: f32,
    /// The backend that produced it.
    pub backend: BackendKind,
    /// The model's raw answer (`openai` only), kept for traces.
    pub raw: Option<String>,
    /// HTTP attempts used (`openai`; 0 for local backends).
    pub attempts: u32,
    /// Wall time of the estimate in milliseconds (informational; includes retries).
    pub latency_ms: f64,
}

/// The outcome of a health check of one backend.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HealthReport {
    /// The backend checked.
    pub backend: BackendKind,
    /// Whether estimates can be expected to succeed.
    pub healthy: bool,
    /// A human-readable explanation.
    pub detail: String,
    /// `openai`: the model ids the endpoint lists at GET /v1/models.
    pub models: Vec<String>,
    /// `openai`: the circuit breaker's state.
    pub breaker: Option<BreakerSnapshot>,
}

impl HealthReport {
    pub(crate) fn local(backend: BackendKind, detail: &str) -> Self {
        HealthReport {
            backend,
            healthy: true,
            detail: detail.to_owned(),
            models: Vec::new(),
            breaker: None,
        }
    }
}

/// A progress model R(before, after, ℓ).
///
/// Implementations never panic on bad input: they return [`ProgressError`]. Callers treat
/// any error as invalid progress for that step (a progress-model failure never fails a
/// robot step). The trait is object-safe (`Arc<dyn ProgressBackend>`).
#[async_trait]
pub trait ProgressBackend: Send + Sync + fmt::Debug {
    /// The backend's kind.
    fn kind(&self) -> BackendKind;

    /// Estimate the progress p ∈ [−1, 1] of a hop from BEFORE to AFTER within its episode.
    ///
    /// In incremental use (BEFORE = the previous observation) this is exactly p_t of
    /// Eq. 2; for a hypothesis, BEFORE = o_t and AFTER = its last imagined frame. The hop's
    /// views already match the episode's layout ([`EpisodeContext::hop`] checked them).
    async fn estimate(&self, hop: Hop<'_>) -> Result<ProgressEstimate, ProgressError>;

    /// Check whether the backend can serve estimates (for `openai`: GET /v1/models).
    async fn health(&self) -> HealthReport;

    /// The circuit breaker's state, for backends that have one (`openai`).
    fn breaker(&self) -> Option<BreakerSnapshot> {
        None
    }
}

/// Estimate several (BEFORE, AFTER) pairs concurrently within one deadline (the three
/// recovery hypotheses). The result has one entry per pair, in order; an estimate still
/// running at the deadline is cancelled and reported as
/// [`ProgressError::DeadlineExceeded`]. The backend's own concurrency limit still applies.
pub async fn estimate_batch(
    backend: &dyn ProgressBackend,
    ctx: &EpisodeContext,
    pairs: &[(&Observation, &Observation)],
    deadline: Duration,
) -> Vec<Result<ProgressEstimate, ProgressError>> {
    let until = tokio::time::Instant::now() + deadline;
    let deadline_ms = u64::try_from(deadline.as_millis()).unwrap_or(u64::MAX);
    let calls = pairs.iter().map(|(before, after)| async move {
        let hop = ctx.hop(before, after)?;
        match tokio::time::timeout_at(until, backend.estimate(hop)).await {
            Ok(result) => result,
            Err(_elapsed) => Err(ProgressError::DeadlineExceeded { deadline_ms }),
        }
    });
    futures_util::future::join_all(calls).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_cannot_serve_imagined() {
        assert!(BackendKind::Client.supports(Role::Executed));
        assert!(!BackendKind::Client.supports(Role::Imagined));
        for k in [BackendKind::Openai, BackendKind::Goal, BackendKind::None] {
            assert!(k.supports(Role::Imagined) && k.supports(Role::Executed));
        }
    }
}
