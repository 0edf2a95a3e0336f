//! Offline replay (`fare replay`): runs a recorded episode through a controller under
//! another config and returns its decisions.
//!
//! A [`Recording`] holds everything the controller consumed: `o_0`, and per step the
//! [`StepInput`], the hypothesis results the server generated (if any) and the revision
//! it committed. Replay never invents data:
//! - when the replayed controller asks for a hypothesis the recording does not hold (a
//!   step the original run did not verify, another anchor, a hypothesis outside the
//!   original subset), replay stops there and says so in [`ReplayEnd::MissingHypotheses`];
//! - once the replayed controller commits something other than the original run, the
//!   recorded observations are those of the other trajectory. Replay goes on (the trigger
//!   statistics on the recorded trajectory are still informative) and reports the step in
//!   [`ReplayOutcome::first_divergence`], but it no longer uses recorded hypothesis
//!   results, which were generated from a different cache: a later verification ends the
//!   replay with [`MissingReason::Diverged`].

use crate::config::FareConfig;
use crate::controller::{Controller, Plan};
use crate::error::Error;
use crate::record::DecisionRecord;
use crate::types::{HypothesisResult, Observation, Revision, StepInput};
use serde::{Deserialize, Serialize};

/// One recorded chunk boundary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedStep {
    /// What the controller was given at `begin_step`.
    pub input: StepInput,
    /// The hypothesis results the server generated at this step (empty when none). The
    /// server may also record the nominal Continue (with `predicted_progress: None` if it
    /// did not estimate it) so that replays under other triggers can use it.
    #[serde(default)]
    pub hypotheses: Vec<HypothesisResult>,
    /// What the original run committed.
    pub committed: Revision,
}

/// A recorded episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// `o_0`.
    pub initial_observation: Observation,
    /// Chunk boundaries 1, 2, ... in order.
    pub steps: Vec<RecordedStep>,
}

/// Why the recorded hypotheses could not serve a replayed verification.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum MissingReason {
    /// The recording has no result for these hypotheses.
    NotRecorded,
    /// The replay diverged from the recording earlier; its results belong to another cache.
    Diverged {
        /// The step of the first divergent commit.
        since_step: u64,
    },
}

/// How a replay ended.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "end", rename_all = "snake_case")]
pub enum ReplayEnd {
    /// Every recorded step was replayed.
    Complete,
    /// Replay stopped at `step` because hypothesis results were needed and not usable.
    MissingHypotheses {
        /// Decision step that needed them.
        step: u64,
        /// Index into `Recording::steps`.
        index: usize,
        /// The hypotheses that were requested and not available.
        missing: Vec<Revision>,
        /// Why.
        reason: MissingReason,
    },
}

/// The result of a replay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayOutcome {
    /// One record per replayed step, in order.
    pub decisions: Vec<DecisionRecord>,
    /// First step whose replayed commit differs from the recorded one.
    pub first_divergence: Option<u64>,
    /// Whether the whole recording was replayed.
    pub end: ReplayEnd,
}

/// A replay that could not run at all or met invalid recorded data.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplayError {
    /// The config is invalid or `o_0` does not fit it.
    #[error("replay setup: {0}")]
    Setup(Error),
    /// A recorded step was rejected by the controller (e.g. its views do not match the
    /// replay config's working resolution).
    #[error("steps[{index}]: {source}")]
    Step {
        /// Index into `Recording::steps`.
        index: usize,
        /// The controller's error.
        source: Error,
    },
}

/// Replays `recording` under `config`. See the module docs for what is and is not replayed.
pub fn replay(config: &FareConfig, recording: &Recording) -> Result<ReplayOutcome, ReplayError> {
    let mut ctl = Controller::new(config.clone()).map_err(ReplayError::Setup)?;
    ctl.start_episode(recording.initial_observation.clone())
        .map_err(ReplayError::Setup)?;
    let mut decisions = Vec::with_capacity(recording.steps.len());
    let mut first_divergence = None;
    for (index, rec) in recording.steps.iter().enumerate() {
        let at = |source| ReplayError::Step { index, source };
        let plan = ctl.begin_step(rec.input.clone()).map_err(at)?;
        if let Plan::Verify(requested) = &plan.action {
            let stop = |missing: Vec<Revision>, reason| ReplayOutcome {
                decisions: decisions.clone(),
                first_divergence,
                end: ReplayEnd::MissingHypotheses {
                    step: plan.step,
                    index,
                    missing,
                    reason,
                },
            };
            if let Some(since_step) = first_divergence {
                return Ok(stop(
                    requested.clone(),
                    MissingReason::Diverged { since_step },
                ));
            }
            let missing: Vec<Revision> = requested
                .iter()
                .filter(|q| !rec.hypotheses.iter().any(|h| h.revision == **q))
                .copied()
                .collect();
            if !missing.is_empty() {
                return Ok(stop(missing, MissingReason::NotRecorded));
            }
            let results: Vec<HypothesisResult> = requested
                .iter()
                .filter_map(|q| rec.hypotheses.iter().find(|h| h.revision == *q).cloned())
                .collect();
            ctl.submit_hypotheses(results).map_err(at)?;
        }
        let record = ctl.commit().map_err(at)?;
        if record.choice != rec.committed && first_divergence.is_none() {
            first_divergence = Some(record.step);
        }
        decisions.push(record);
    }
    Ok(ReplayOutcome {
        decisions,
        first_divergence,
        end: ReplayEnd::Complete,
    })
}
