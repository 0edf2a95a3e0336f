//! The FaRe controller `fare serve` runs: fare-controller's sans-I/O state machine behind the
//! server's [`Controller`] boundary; its decision record reaches the wire as it is (fare-proto
//! converts it).
//!
//! - `[fare]` (plus a session's overrides) becomes a [`fare_controller::FareConfig`]
//!   ([`ControllerLayout::fare_config`], over fare-controller's `FareSettings::config`): every
//!   ablation switch and every choice the paper leaves open is reachable.
//! - Views reach the controller at its working resolution: each camera's configured size
//!   divided by `fare.view_downscale`, area-averaged ([`View::resize_area`]), for o_t and
//!   for the decoded imagined frames alike.
//! - `decide` and `choose` only stage the step; [`Controller::commit`], which the actor calls
//!   once the engine committed, calls fare-controller's `commit` (or, at chunk 0,
//!   `start_episode`); [`Controller::abort`] drops what a failed step staged, so it leaves the
//!   session's controller exactly as it was.
//! - The executed actions and a hypothesis' actions are what the robot executes / receives:
//!   a pinned chunk's pinned steps are not actions, so they enter neither M and G nor m.
//! - With `fare.enabled = false` the controller is not run at all: Continue every step, the
//!   record says `disabled`.
//!
//! This file holds the adapter ([`ControllerLayout`], [`FareController`] and its
//! [`Controller`] impl, [`FareControllerFactory`]);
//! `tests` holds its unit tests.

use fare_controller::{ArmChannels, HypothesisResult, RecordedStep, Revision, View, ViewSpec};
use fare_proto::domain::{self, Keyframe, NotRun, StepDecision};
use image::RgbImage;
use serde::Serialize;

use crate::config::{CamerasSection, Config, FareSettings};
use crate::engine::{
    Controller, ControllerFactory, HypothesisOutcome, Plan, ProgressEstimate, SessionSpec,
    StepInput,
};
use crate::error::EngineError;

#[cfg(test)]
mod tests;

/// Channels of an RGB view.
const RGB: usize = 3;

/// The arms and cameras the controller works with (from `[actions]` and `[cameras]`).
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerLayout {
    /// The action layout.
    pub actions: fare_controller::ActionLayout,
    /// Cameras with the sizes clients send.
    pub cameras: CamerasSection,
}

/// Makes each session's [`FareController`] on the configured layout: what `fare serve`
/// uses unless a test hands the server another [`ControllerFactory`].
#[derive(Debug, Clone)]
pub struct FareControllerFactory {
    layout: ControllerLayout,
}

impl FareControllerFactory {
    /// The arms and cameras of `[actions]` and `[cameras]`.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            layout: ControllerLayout::from_config(cfg),
        }
    }
}

impl ControllerFactory for FareControllerFactory {
    fn for_session(&self, spec: &SessionSpec) -> Result<Box<dyn Controller>, EngineError> {
        Ok(Box::new(FareController::new(&spec.fare, &self.layout)?))
    }
}

impl ControllerLayout {
    /// From the config.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            actions: fare_controller::ActionLayout {
                channels: cfg.actions.channels,
                arms: cfg
                    .actions
                    .arms
                    .iter()
                    .map(|a| ArmChannels {
                        name: a.name.clone(),
                        position: a.position,
                        rotation: a.quaternion.to_vec(),
                        gripper: Some(a.gripper),
                    })
                    .collect(),
            },
            cameras: cfg.cameras.clone(),
        }
    }

    /// fare-controller's config for a session's settings on this layout.
    pub fn fare_config(&self, s: &FareSettings) -> fare_controller::FareConfig {
        s.config(self.actions.clone(), self.views(s.view_downscale))
    }

    /// Working resolution of every camera: its size divided by `downscale` (at least 1).
    pub fn views(&self, downscale: u32) -> Vec<ViewSpec> {
        let d = downscale.max(1);
        self.cameras
            .views
            .iter()
            .map(|c| ViewSpec {
                name: c.name.clone(),
                width: (c.width / d).max(1) as usize,
                height: (c.height / d).max(1) as usize,
                channels: RGB,
            })
            .collect()
    }
}

/// What a step's trace line carries for `fare replay`.
#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "snake_case")]
enum ReplayRecord {
    /// Chunk 0: o_0 at the working resolution.
    InitialObservation(fare_controller::Observation),
    /// A later step: the controller's input, the hypotheses generated, the commit.
    Step(RecordedStep),
}

/// What `commit` applies: a decided step, not yet part of the session.
#[derive(Debug, Clone)]
enum Staged {
    /// Chunk 0: its record, and o_0 to start the episode on (FaRe on).
    Start {
        record: StepDecision,
        initial: Option<fare_controller::Observation>,
    },
    /// A step without FaRe: its record.
    Record(StepDecision),
    /// A step fare-controller planned: it holds the step until `commit`.
    Step {
        pending: Pending,
        hypotheses: Vec<HypothesisResult>,
        kept: Vec<(Revision, u64)>,
    },
}

/// State between `decide` and `choose`.
#[derive(Debug, Clone)]
struct Pending {
    input: fare_controller::StepInput,
    backend: String,
    invalid_reason: String,
}

/// The session's FaRe controller. See the module docs.
#[derive(Debug, Clone)]
pub struct FareController {
    inner: fare_controller::Controller,
    enabled: bool,
    views: Vec<ViewSpec>,
    record: StepDecision,
    pending: Option<Pending>,
    staged: Option<Staged>,
    replay: Option<ReplayRecord>,
    interventions: u32,
}

fn ctl_error(e: fare_controller::Error) -> EngineError {
    EngineError::Internal(format!("FaRe controller: {e}"))
}

/// A keyframe's views at the working resolution.
pub fn working_views(
    views: &[RgbImage],
    specs: &[ViewSpec],
) -> Result<fare_controller::Observation, EngineError> {
    if views.len() != specs.len() {
        return Err(EngineError::Internal(format!(
            "{} views for the controller's {} cameras",
            views.len(),
            specs.len()
        )));
    }
    views
        .iter()
        .zip(specs)
        .map(|(img, spec)| {
            View::from_rgb8(img.width() as usize, img.height() as usize, img.as_raw())
                .and_then(|v| v.resize_area(spec.width, spec.height))
                .map_err(ctl_error)
        })
        .collect::<Result<Vec<_>, _>>()
        .map(fare_controller::Observation::new)
}

impl FareController {
    /// A controller for a session's settings (`spec.fare`).
    /// Every setting is range-checked first (a session's overrides included); the error
    /// names the field, e.g. `fare.history_capacity`.
    pub fn new(s: &FareSettings, layout: &ControllerLayout) -> Result<Self, EngineError> {
        s.validate("fare")
            .map_err(|e| EngineError::Invalid(domain::FieldError::new(e.field, e.reason)))?;
        let cfg = layout.fare_config(s);
        let views = cfg.observation.views.clone();
        let inner = fare_controller::Controller::new(cfg).map_err(|e| {
            EngineError::Invalid(domain::FieldError::new(
                "fare",
                format!("the FaRe settings are not usable: {e}"),
            ))
        })?;
        Ok(Self {
            inner,
            enabled: s.enabled,
            views,
            record: StepDecision::not_run(0, "none", Vec::new()),
            pending: None,
            staged: None,
            replay: None,
            interventions: 0,
        })
    }

    /// The wrapped fare-controller state machine.
    pub fn inner(&self) -> &fare_controller::Controller {
        &self.inner
    }

    /// Commits fare-controller's pending step and records it.
    fn finish(
        &mut self,
        pending: Pending,
        hypotheses: Vec<HypothesisResult>,
        kept: &[(Revision, u64)],
    ) -> Result<(), EngineError> {
        let rec = self.inner.commit().map_err(ctl_error)?;
        self.interventions = rec.interventions_used;
        let kept_chunks = rec
            .verification
            .iter()
            .flat_map(|v| &v.hypotheses)
            .map(|h| {
                kept.iter()
                    .find(|(rev, _)| *rev == h.revision)
                    .map_or(0, |(_, k)| *k)
            })
            .collect();
        self.replay = Some(ReplayRecord::Step(RecordedStep {
            input: pending.input,
            hypotheses,
            committed: rec.choice,
        }));
        self.record = StepDecision {
            step: rec.step,
            progress: rec.progress,
            progress_backend: pending.backend,
            progress_invalid_reason: pending.invalid_reason,
            not_run: Vec::new(),
            record: Some(rec),
            kept_chunks,
            notes: Vec::new(),
        };
        Ok(())
    }
}

fn invalid_reason(p: &ProgressEstimate) -> String {
    match p {
        ProgressEstimate::Valid { .. } => String::new(),
        ProgressEstimate::Invalid { reason, .. } => reason.clone(),
    }
}

impl Controller for FareController {
    fn decide(&mut self, input: &StepInput<'_>) -> Result<Plan, EngineError> {
        let backend = input.progress.backend().to_owned();
        let reason = invalid_reason(input.progress);
        // A step that failed before its commit left something staged: it never happened.
        self.abort();
        let o_t = working_views(&input.observation.current().views, &self.views)?;
        if input.chunk_index == 0 {
            let mut record = StepDecision::not_run(0, &backend, vec![NotRun::FirstObservation]);
            record.progress_invalid_reason = reason;
            if !self.enabled {
                record.not_run.push(NotRun::Disabled);
            }
            let initial = self.enabled.then_some(o_t);
            self.staged = Some(Staged::Start { record, initial });
            return Ok(Plan::Commit(Revision::Continue));
        }
        if !self.enabled {
            let mut rec =
                StepDecision::not_run(input.chunk_index, &backend, vec![NotRun::Disabled]);
            rec.progress = input.progress.value().map(f64::from);
            rec.progress_invalid_reason = reason;
            self.staged = Some(Staged::Record(rec));
            return Ok(Plan::Commit(Revision::Continue));
        }
        let executed = input.observation.executed_actions.as_ref().ok_or_else(|| {
            EngineError::Internal("a chunk-boundary observation without executed actions".into())
        })?;
        let step_input = fare_controller::StepInput {
            executed_actions: executed.clone(),
            robot_state: input.observation.robot_state.clone(),
            observation: o_t,
            progress: input.progress.value(),
        };
        let plan_out = self
            .inner
            .begin_step(step_input.clone())
            .map_err(ctl_error)?;
        let pending = Pending {
            input: step_input,
            backend,
            invalid_reason: reason,
        };
        match plan_out.action {
            Plan::Commit(revision) => {
                self.staged = Some(Staged::Step {
                    pending,
                    hypotheses: Vec::new(),
                    kept: Vec::new(),
                });
                Ok(Plan::Commit(revision))
            }
            Plan::Verify(list) => {
                self.pending = Some(pending);
                Ok(Plan::Verify(list))
            }
        }
    }

    fn choose(
        &mut self,
        _current: &Keyframe,
        outcomes: &[HypothesisOutcome<'_>],
    ) -> Result<usize, EngineError> {
        let pending = self.pending.take().ok_or_else(|| {
            EngineError::Internal("choose without a verification step pending".into())
        })?;
        let mut results = Vec::with_capacity(outcomes.len());
        let mut kept = Vec::with_capacity(outcomes.len());
        for o in outcomes {
            let rev = o.summary.plan;
            kept.push((rev, o.summary.kept_chunks));
            results.push(HypothesisResult {
                revision: rev,
                first_frame: Some(working_views(&o.imagined.first, &self.views)?),
                predicted_progress: o.predicted_progress.value(),
                actions: o.summary.scored_actions(),
            });
        }
        let verdict = match self.inner.submit_hypotheses(results.clone()) {
            Ok(v) => v,
            Err(e) => {
                self.inner.abort_step();
                return Err(ctl_error(e));
            }
        };
        let choice = verdict.choice;
        self.staged = Some(Staged::Step {
            pending,
            hypotheses: results,
            kept,
        });
        outcomes
            .iter()
            .position(|o| o.summary.plan == choice)
            .ok_or_else(|| {
                EngineError::Internal(format!("the controller chose {choice}, not generated"))
            })
    }

    fn commit(&mut self) -> Result<(), EngineError> {
        self.pending = None;
        match self.staged.take() {
            Some(Staged::Start { record, initial }) => {
                self.replay = match initial {
                    Some(o_0) => {
                        self.inner.start_episode(o_0.clone()).map_err(ctl_error)?;
                        Some(ReplayRecord::InitialObservation(o_0))
                    }
                    None => None,
                };
                self.record = record;
            }
            Some(Staged::Record(record)) => {
                self.record = record;
                self.replay = None;
            }
            Some(Staged::Step {
                pending,
                hypotheses,
                kept,
            }) => self.finish(pending, hypotheses, &kept)?,
            None => {
                return Err(EngineError::Internal(
                    "controller commit without a decided step".into(),
                ))
            }
        }
        Ok(())
    }

    fn abort(&mut self) {
        self.pending = None;
        self.staged = None;
        self.inner.abort_step();
    }

    fn record(&self) -> StepDecision {
        self.record.clone()
    }

    fn interventions(&self) -> u32 {
        self.interventions
    }

    fn replay_record(&self) -> Option<serde_json::Value> {
        self.replay
            .as_ref()
            .and_then(|r| serde_json::to_value(r).ok())
    }
}
