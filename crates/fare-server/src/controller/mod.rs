//! The FaRe controller `fare serve` runs: fare-controller's sans-I/O state machine behind the
//! server's [`Controller`] boundary, and the conversion of its decision record to the wire's.
//!
//! - `[fare]` (plus a session's overrides) becomes a [`fare_controller::FareConfig`]
//!   ([`ControllerLayout::fare_config`], over fare-controller's `FareSettings::config`): every
//!   ablation switch and every choice the paper leaves open is reachable.
//! - Views reach the controller at its working resolution: each camera's configured size
//!   divided by `fare.view_downscale`, area-averaged ([`View::resize_area`]), for o_t and
//!   for the decoded imagined frames alike.
//! - The server decides on a clone of the controller and installs it only once the engine
//!   committed, so the adapter calls fare-controller's `commit` inside `decide` (direct
//!   commits) or `choose` (after scoring): a failed step leaves the session's controller
//!   exactly as it was.
//! - The executed actions and a hypothesis' actions are what the robot executes / receives:
//!   a pinned chunk's pinned steps are not actions, so they enter neither M and G nor m.
//! - With `fare.enabled = false` the controller is not run at all: Continue every step, the
//!   record says `disabled`.

use fare_controller::{
    ArmChannels, HypothesisResult, PlanAction, RecordedStep, Revision, TriggerCause, View, ViewSpec,
};
use fare_proto::domain::{
    self, ActionChunk, AnchorCandidate, ArmMotion, ChoiceBasis, DecisionRecord, HypothesisKind,
    HypothesisScore, Keyframe, PostCommit, ScoreTerms, SkipReason, TriggerReason,
};
use image::RgbImage;
use serde::Serialize;

use crate::config::{CamerasSection, Config, FareSettings};
use crate::engine::{Controller, HypothesisOutcome, Plan, ProgressEstimate, StepInput};
use crate::error::EngineError;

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
        record: DecisionRecord,
        initial: Option<fare_controller::Observation>,
    },
    /// A step without FaRe: its record.
    Record(DecisionRecord),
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
    tau_a: f64,
    tau_g: f64,
    views: Vec<ViewSpec>,
    record: DecisionRecord,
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

fn actions(a: &ActionChunk) -> fare_controller::ActionChunk {
    fare_controller::ActionChunk::new(a.steps, a.channels, a.data.clone())
}

fn kind(r: Revision) -> HypothesisKind {
    r.into()
}

fn opt32(v: Option<f64>) -> Option<f32> {
    v.map(|x| x as f32)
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
            tau_a: f64::from(s.tau_a),
            tau_g: f64::from(s.tau_g),
            views,
            record: DecisionRecord::continue_only("none", Vec::new()),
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

    /// The wire record of a committed fare-controller record.
    fn convert(
        &self,
        r: &fare_controller::DecisionRecord,
        backend: &str,
        invalid_reason: &str,
        kept: &[(Revision, u64)],
    ) -> DecisionRecord {
        let causes = &r.trigger_causes;
        let trigger_reason = if causes.contains(&TriggerCause::EveryStep) {
            TriggerReason::Always
        } else {
            match (
                causes.contains(&TriggerCause::Stagnation),
                causes.contains(&TriggerCause::PeakStall),
            ) {
                (true, true) => TriggerReason::Both,
                (true, false) => TriggerReason::Stagnation,
                (false, true) => TriggerReason::PeakStall,
                (false, false) => TriggerReason::None,
            }
        };
        let mut notes = Vec::new();
        let skip_reasons = r
            .skip_reasons
            .iter()
            .map(|s| match s {
                fare_controller::SkipReason::NoValidProgress => SkipReason::NoValidProgress,
                fare_controller::SkipReason::Inadmissible { arms } => {
                    notes.push(format!(
                        "deferred: arm(s) {} moving while the gripper changes",
                        arms.join(", ")
                    ));
                    SkipReason::Inadmissible
                }
                fare_controller::SkipReason::CoolDown { remaining } => {
                    notes.push(format!("cool-down: {remaining} step(s) left"));
                    SkipReason::Cooldown
                }
                fare_controller::SkipReason::BudgetSpent { used, budget } => {
                    notes.push(format!("intervention budget spent: {used} of {budget}"));
                    SkipReason::BudgetSpent
                }
            })
            .collect();
        if let Some(v) = &r.verification {
            let t = &v.terms;
            for (name, status) in [
                ("progress", t.progress),
                ("visual", t.visual),
                ("motion", t.motion),
            ] {
                if status == fare_controller::TermStatus::Unavailable {
                    notes.push(format!(
                        "the {name} term was not computable for every hypothesis: dropped for all"
                    ));
                }
            }
        }
        let anchor = r.anchor.as_ref();
        DecisionRecord {
            progress: opt32(r.progress),
            progress_backend: backend.to_owned(),
            accumulated_progress: r.accumulated_progress as f32,
            peak_progress: r.peak_progress as f32,
            stagnation_steps: r.stagnation_steps,
            peak_stall_steps: r.peak_stall_steps,
            stagnating: r.stagnant,
            admissible: r.admissible,
            arms: r
                .arms
                .iter()
                .map(|a| ArmMotion {
                    arm: a.arm.clone(),
                    displacement: a.displacement as f32,
                    gripper_variation: a.gripper_variation as f32,
                    blocks: a.displacement > self.tau_a && a.gripper_variation > self.tau_g,
                })
                .collect(),
            triggered: r.triggered,
            trigger_reason,
            skip_reasons,
            beta: anchor.and_then(|a| a.beta).map(|b| b as u64),
            anchor_candidates: anchor
                .map(|a| {
                    a.candidates
                        .iter()
                        .map(|c| AnchorCandidate {
                            index: c.position as u64,
                            distance: opt32(c.distance),
                            within_threshold: c.distance.is_some()
                                && c.status != fare_controller::CandidateStatus::TooDissimilar,
                            step: c.step,
                            progress: opt32(c.progress),
                            status: c.status,
                        })
                        .collect()
                })
                .unwrap_or_default(),
            anchor: anchor.and_then(|a| a.anchor).map(|a| a as u64),
            hypotheses: r
                .verification
                .as_ref()
                .map(|v| {
                    v.hypotheses
                        .iter()
                        .map(|h| HypothesisScore {
                            hypothesis: kind(h.revision),
                            predicted_progress: opt32(h.predicted_progress),
                            visual_discrepancy: opt32(h.visual_discrepancy),
                            motion: h.motion as f32,
                            score: h.score as f32,
                            kept_chunks: kept
                                .iter()
                                .find(|(rev, _)| *rev == h.revision)
                                .map_or(0, |(_, k)| *k),
                            progress_term: opt32(h.progress_term),
                            visual_term: opt32(h.visual_term),
                            motion_term: opt32(h.motion_term),
                        })
                        .collect()
                })
                .unwrap_or_default(),
            choice: kind(r.choice),
            interventions: r.interventions_used,
            notes,
            step: r.step,
            cache_chunks_before: r.cache_chunks as u64,
            peak_progress_before: r.peak_progress_before as f32,
            interventions_budget: r.interventions_budget,
            choice_basis: match r.choice_basis {
                fare_controller::ChoiceBasis::Nominal => ChoiceBasis::Nominal,
                fare_controller::ChoiceBasis::Verified => ChoiceBasis::Verified,
                fare_controller::ChoiceBasis::OnlyCandidate => ChoiceBasis::OnlyCandidate,
                fare_controller::ChoiceBasis::Unverified => ChoiceBasis::Unverified,
            },
            hypotheses_requested: r.hypotheses_requested.iter().map(|q| kind(*q)).collect(),
            score_terms: r.verification.as_ref().map(|v| ScoreTerms {
                progress: v.terms.progress,
                visual: v.terms.visual,
                motion: v.terms.motion,
            }),
            anchor_current_position: anchor.map(|a| a.current_position as u64),
            progress_invalid_reason: invalid_reason.to_owned(),
            after: Some(PostCommit {
                accumulated_progress: r.after.accumulated_progress as f32,
                peak_progress: r.after.peak_progress as f32,
                stagnation_steps: r.after.stagnation_steps,
                peak_stall_steps: r.after.peak_stall_steps,
                cache_chunks: r.after.cache_chunks as u64,
                cooldown_remaining: r.after.cooldown_remaining,
            }),
        }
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
        self.record = self.convert(&rec, &pending.backend, &pending.invalid_reason, kept);
        self.replay = Some(ReplayRecord::Step(RecordedStep {
            input: pending.input,
            hypotheses,
            committed: rec.choice,
        }));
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
            let mut record =
                DecisionRecord::continue_only(&backend, vec![SkipReason::FirstObservation]);
            record.progress_invalid_reason = reason;
            if !self.enabled {
                record.skip_reasons.push(SkipReason::Disabled);
            }
            let initial = self.enabled.then_some(o_t);
            self.staged = Some(Staged::Start { record, initial });
            return Ok(Plan::Continue);
        }
        if !self.enabled {
            let mut rec = DecisionRecord::continue_only(&backend, vec![SkipReason::Disabled]);
            rec.progress = input.progress.value();
            rec.progress_invalid_reason = reason;
            rec.step = input.chunk_index;
            self.staged = Some(Staged::Record(rec));
            return Ok(Plan::Continue);
        }
        let executed = input.observation.executed_actions.as_ref().ok_or_else(|| {
            EngineError::Internal("a chunk-boundary observation without executed actions".into())
        })?;
        let step_input = fare_controller::StepInput {
            executed_actions: actions(executed),
            robot_state: input.observation.robot_state.as_ref().map(actions),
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
            PlanAction::Commit(revision) => {
                self.staged = Some(Staged::Step {
                    pending,
                    hypotheses: Vec::new(),
                    kept: Vec::new(),
                });
                Ok(match revision {
                    Revision::Continue => Plan::Continue,
                    other => Plan::Commit(other),
                })
            }
            PlanAction::Verify(list) => {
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
                actions: actions(&o.summary.scored_actions()),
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

    fn record(&self) -> DecisionRecord {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ServeArgs;
    use crate::engine::{CandidateSummary, ImaginedViews};
    use fare_proto::domain::{CounterPolicy, GripperMeasure, Observation, PeakPolicy};
    use std::sync::Arc;

    fn tiny() -> Config {
        Config::from_layers(
            Some(("tiny.toml", include_str!("../../../../config/tiny.toml"))),
            &ServeArgs::default(),
        )
        .unwrap()
    }

    fn views(cfg: &Config, v: u8) -> Vec<RgbImage> {
        cfg.cameras
            .views
            .iter()
            .map(|c| RgbImage::from_pixel(c.width, c.height, image::Rgb([v, v, v])))
            .collect()
    }

    fn observation(cfg: &Config, v: u8, first: bool) -> Observation {
        let steps = 8;
        Observation {
            keyframes: Arc::new(vec![Keyframe {
                views: views(cfg, v),
                capture_time_s: 0.0,
            }]),
            executed_actions: (!first).then(|| ActionChunk {
                // A still robot: no arm moves, so every state is admissible.
                data: vec![0.1; steps * 16],
                steps,
                channels: 16,
            }),
            robot_state: None,
            client_progress: None,
            expected_chunk_index: None,
        }
    }

    fn valid(p: f32) -> ProgressEstimate {
        ProgressEstimate::Valid {
            value: p,
            backend: "client".into(),
        }
    }

    /// Runs decide (and commit, as the actor does once the model committed) for chunks 0..=n
    /// with the given p_{k-1}; returns the last plan, uncommitted when it verifies.
    fn drive(c: &mut FareController, cfg: &Config, progress: &[f32]) -> Plan {
        let mut last = Plan::Continue;
        for (k, p) in std::iter::once(None)
            .chain(progress.iter().map(|p| Some(*p)))
            .enumerate()
        {
            let o = observation(cfg, 100, k == 0);
            let est = p.map_or_else(|| ProgressEstimate::invalid("client", "first"), valid);
            last = c
                .decide(&StepInput {
                    chunk_index: k as u64,
                    observation: &o,
                    progress: &est,
                    cache_chunks: k as u64,
                })
                .unwrap();
            if matches!(last, Plan::Verify(_)) {
                break;
            }
            c.commit().unwrap();
        }
        last
    }

    #[test]
    fn the_config_reaches_every_switch() {
        let cfg = tiny();
        let layout = ControllerLayout::from_config(&cfg);
        let mut s = cfg.fare.clone();
        let fc = layout.fare_config(&s);
        assert_eq!(fc, {
            let mut d = fare_controller::FareConfig::default();
            d.observation.views = layout.views(4);
            d.motion.action_steps = None;
            // f32 settings widen to f64.
            d.trigger.epsilon_p = f64::from(0.03f32);
            d.trigger.tau_a = f64::from(1e-4f32);
            d.trigger.tau_g = f64::from(0.002f32);
            d.anchor.tau_v = f64::from(0.06f32);
            d.verification.lambda_m = f64::from(0.10f32);
            d.verification.tau_m = f64::from(0.01f32);
            d
        });
        assert_eq!(
            (
                fc.observation.views[0].width,
                fc.observation.views[1].height
            ),
            (16, 8)
        );
        s.prefix = false;
        s.trigger = false;
        s.score_visual = false;
        s.counter_policy = CounterPolicy::Reset;
        s.peak_policy = PeakPolicy::ResetToCurrent;
        s.gripper = GripperMeasure::Net;
        s.view_downscale = 2;
        let fc = layout.fare_config(&s);
        assert!(!fc.verification.hypotheses.prefix && !fc.trigger.enabled);
        assert!(!fc.verification.terms.visual);
        assert_eq!(
            fc.after_recovery.counters,
            fare_controller::CounterPolicy::Reset
        );
        assert_eq!(
            fc.after_recovery.peak,
            fare_controller::PeakPolicy::ResetToCurrent
        );
        assert_eq!(fc.motion.gripper, fare_controller::GripperMeasure::Net);
        assert_eq!(fc.observation.views[0].width, 32);
    }

    #[test]
    fn stagnation_triggers_verification_of_three_hypotheses() {
        let cfg = tiny();
        let layout = ControllerLayout::from_config(&cfg);
        let mut c = FareController::new(&cfg.fare, &layout).unwrap();
        // p_0 = p_1 = 0.3 (progress), then p_2 = p_3 = 0 (stagnation, N_s = 2).
        let plan = drive(&mut c, &cfg, &[0.3, 0.3, 0.0, 0.0]);
        let Plan::Verify(plans) = plan else {
            panic!("expected verification, got {plan:?}");
        };
        // beta = 1; anchors at most 1 and >= 2 back from position 4: the identical
        // views give d = 0 everywhere, ties go to the more recent one.
        assert_eq!(
            plans,
            vec![
                Revision::Continue,
                Revision::Prefix { anchor: 1 },
                Revision::Reset
            ]
        );
        let summaries: Vec<CandidateSummary> = plans
            .iter()
            .zip([4u64, 2, 0])
            .map(|(p, kept)| CandidateSummary {
                plan: *p,
                actions: ActionChunk {
                    data: vec![0.1; 8 * 16],
                    steps: 8,
                    channels: 16,
                },
                kept_chunks: kept,
                pinned_steps: 0,
                scored_steps: 8,
                pinned_actions: Vec::new(),
            })
            .collect();
        // Reset imagines the current view exactly; the others drift.
        let imagined: Vec<ImaginedViews> = [140u8, 130, 100]
            .iter()
            .map(|v| ImaginedViews {
                first: views(&cfg, *v),
                horizon: views(&cfg, *v),
            })
            .collect();
        let p_hat = [valid(0.0), valid(0.0), valid(0.0)];
        let outcomes: Vec<HypothesisOutcome<'_>> = summaries
            .iter()
            .zip(&imagined)
            .zip(&p_hat)
            .map(|((s, i), p)| HypothesisOutcome {
                summary: s,
                imagined: i,
                predicted_progress: p,
            })
            .collect();
        let current = Keyframe {
            views: views(&cfg, 100),
            capture_time_s: 0.0,
        };
        let idx = c.choose(&current, &outcomes).unwrap();
        assert_eq!(idx, 2, "the only visually continuous hypothesis wins");
        // Nothing is recorded before the commit.
        assert_eq!(c.interventions(), 0);
        c.commit().unwrap();
        let r = c.record();
        assert!(r.triggered);
        assert_eq!(r.trigger_reason, TriggerReason::Stagnation);
        assert_eq!(r.choice, HypothesisKind::Reset);
        assert_eq!(r.choice_basis, ChoiceBasis::Verified);
        assert_eq!(r.hypotheses.len(), 3);
        assert_eq!(
            r.hypotheses
                .iter()
                .map(|h| h.kept_chunks)
                .collect::<Vec<_>>(),
            vec![4, 2, 0]
        );
        assert_eq!(r.hypotheses[2].visual_discrepancy, Some(0.0));
        assert!(r.hypotheses[0].score < r.hypotheses[2].score);
        assert_eq!((r.anchor, r.beta), (Some(1), Some(1)));
        assert_eq!(r.interventions, 1);
        assert_eq!(c.interventions(), 1);
        // After a Reset the controller's cache is the new chunk alone.
        assert_eq!(r.after.unwrap().cache_chunks, 1);
        let replay = c.replay_record().unwrap();
        assert_eq!(replay["step"]["committed"]["kind"], "reset");
        assert_eq!(replay["step"]["hypotheses"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn every_session_setting_is_range_checked_naming_the_field() {
        let cfg = tiny();
        let layout = ControllerLayout::from_config(&cfg);
        type Set = fn(&mut FareSettings);
        let cases: [(&str, Set); 6] = [
            ("fare.history_capacity", |s| s.history_capacity = u32::MAX),
            ("fare.reference_observations", |s| {
                s.reference_observations = 100_000
            }),
            ("fare.n_s", |s| s.n_s = u32::MAX),
            ("fare.r_min", |s| s.r_min = 0),
            ("fare.view_downscale", |s| s.view_downscale = 1 << 20),
            ("fare.tau_m", |s| s.tau_m = f32::INFINITY),
        ];
        for (field, set) in cases {
            let mut s = cfg.fare.clone();
            set(&mut s);
            match FareController::new(&s, &layout) {
                Err(EngineError::Invalid(f)) => assert_eq!(f.field, field, "{f}"),
                Err(other) => panic!("{field}: {other:?}"),
                Ok(_) => panic!("{field}: accepted"),
            }
        }
        let mut s = cfg.fare.clone();
        s.history_capacity = crate::config::MAX_HISTORY_CAPACITY;
        assert!(FareController::new(&s, &layout).is_ok());
        // The config file is held to the same bounds.
        let e = Config::from_layers(
            Some(("f", "[fare]\nhistory_capacity = 4294967295\n")),
            &crate::config::ServeArgs::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("config key fare.history_capacity: must be in [1, 256]"),
            "{e}"
        );
    }

    #[test]
    fn ablations_commit_directly_and_disabled_never_runs() {
        let cfg = tiny();
        let layout = ControllerLayout::from_config(&cfg);
        let mut s = cfg.fare.clone();
        s.verification = false;
        let mut c = FareController::new(&s, &layout).unwrap();
        let plan = drive(&mut c, &cfg, &[0.3, 0.3, 0.0, 0.0]);
        assert_eq!(plan, Plan::Commit(Revision::Prefix { anchor: 1 }));
        let r = c.record();
        assert_eq!(
            (r.choice, r.choice_basis),
            (HypothesisKind::Prefix, ChoiceBasis::Unverified)
        );
        assert!(r.hypotheses.is_empty());
        s.hypotheses = vec![HypothesisKind::Continue, HypothesisKind::Reset];
        let mut c = FareController::new(&s, &layout).unwrap();
        let plan = drive(&mut c, &cfg, &[0.3, 0.3, 0.0, 0.0]);
        assert_eq!(plan, Plan::Commit(Revision::Reset));
        // FaRe off: Continue forever, recorded as disabled.
        let mut s = cfg.fare.clone();
        s.enabled = false;
        let mut c = FareController::new(&s, &layout).unwrap();
        assert_eq!(drive(&mut c, &cfg, &[0.0; 6]), Plan::Continue);
        let r = c.record();
        assert!(r.skip_reasons.contains(&SkipReason::Disabled));
        assert_eq!(r.progress, Some(0.0));
        assert!(c.replay_record().is_none());
    }

    #[test]
    fn missing_progress_is_recorded_with_its_reason() {
        let cfg = tiny();
        let mut c = FareController::new(&cfg.fare, &ControllerLayout::from_config(&cfg)).unwrap();
        drive(&mut c, &cfg, &[]);
        let o = observation(&cfg, 100, false);
        let est = ProgressEstimate::invalid("openai", "timed out after 10 ms");
        let plan = c
            .decide(&StepInput {
                chunk_index: 1,
                observation: &o,
                progress: &est,
                cache_chunks: 1,
            })
            .unwrap();
        assert_eq!(plan, Plan::Continue);
        c.commit().unwrap();
        let r = c.record();
        assert_eq!(r.progress, None);
        assert_eq!(r.progress_backend, "openai");
        assert_eq!(r.progress_invalid_reason, "timed out after 10 ms");
        assert!(r.skip_reasons.contains(&SkipReason::NoValidProgress));
        assert_eq!(r.step, 1);
    }

    #[test]
    fn a_step_that_fails_before_its_commit_leaves_the_controller_as_it_was() {
        let cfg = tiny();
        let layout = ControllerLayout::from_config(&cfg);
        let mut c = FareController::new(&cfg.fare, &layout).unwrap();
        // Chunk 0 decided, then the step fails: the episode has not started, and chunk 0
        // can be decided again (it used to start the episode inside decide).
        let o = observation(&cfg, 100, true);
        let est = ProgressEstimate::invalid("client", "first");
        let input = StepInput {
            chunk_index: 0,
            observation: &o,
            progress: &est,
            cache_chunks: 0,
        };
        assert_eq!(c.decide(&input).unwrap(), Plan::Continue);
        c.abort();
        assert!(c.replay_record().is_none());
        assert_eq!(c.inner().phase(), fare_controller::Phase::NotStarted);
        assert_eq!(c.decide(&input).unwrap(), Plan::Continue);
        c.commit().unwrap();
        assert!(c.replay_record().is_some());
        // A stall that verifies, then a failure: the record, the counters and the plan of a
        // retry are those of the state before the failed step.
        let plan = drive(&mut c, &cfg, &[0.3, 0.3, 0.0, 0.0]);
        assert!(matches!(plan, Plan::Verify(_)), "{plan:?}");
        let before = (c.record(), c.interventions());
        c.abort();
        assert_eq!((c.record(), c.interventions()), before);
        let o = observation(&cfg, 100, false);
        let est = valid(0.0);
        let retry = c
            .decide(&StepInput {
                chunk_index: 4,
                observation: &o,
                progress: &est,
                cache_chunks: 4,
            })
            .unwrap();
        assert_eq!(retry, plan);
        // A commit without a decided step is refused.
        c.abort();
        assert!(c.commit().is_err());
    }
}
