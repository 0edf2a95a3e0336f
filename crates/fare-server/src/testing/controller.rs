//! [`ScriptedController`], the test double of the controller boundary (a rule for tests,
//! NOT FaRe; see the [module docs](super)), and its factory.

use fare_controller::{
    AnchorRecord, ChoiceBasis, DecisionRecord, HypothesisScore, PostCommit, SkipReason, TermStatus,
    TermStatuses, TriggerCause, VerificationRecord,
};
use fare_proto::domain::{HypothesisKind, Keyframe, NotRun, StepDecision};
use image::RgbImage;

use crate::engine::{
    Controller, ControllerFactory, HypothesisOutcome, Plan, Revision, SessionSpec, StepInput,
};
use crate::error::EngineError;

/// See the module docs: a rule for tests, not FaRe.
#[derive(Debug, Clone)]
pub struct ScriptedController {
    epsilon: f32,
    stall_steps: u32,
    r_min: u64,
    enabled: bool,
    hypotheses: Vec<HypothesisKind>,
    /// The committed state.
    state: ScriptedState,
    /// The state a decided step gives, until `commit` (or `abort`).
    next: Option<ScriptedState>,
}

/// What the scripted rule keeps from step to step.
#[derive(Debug, Clone)]
struct ScriptedState {
    stalled: u32,
    interventions: u32,
    record: StepDecision,
}

/// A fare-controller record of a nominal step, every statistic zero: what the scripted
/// rule fills in.
fn nominal_record(step: u64, progress: Option<f64>, interventions: u32) -> DecisionRecord {
    DecisionRecord {
        step,
        cache_chunks: step as usize,
        progress,
        accumulated_progress: 0.0,
        peak_progress_before: 0.0,
        peak_progress: 0.0,
        stagnation_steps: 0,
        peak_stall_steps: 0,
        stagnant: false,
        admissible: true,
        arms: Vec::new(),
        blocking_arms: Vec::new(),
        triggered: false,
        trigger_causes: Vec::new(),
        skip_reasons: Vec::new(),
        interventions_used: interventions,
        interventions_budget: None,
        anchor: None,
        hypotheses_requested: Vec::new(),
        verification: None,
        choice: Revision::Continue,
        choice_basis: ChoiceBasis::Nominal,
        after: PostCommit {
            accumulated_progress: 0.0,
            peak_progress: 0.0,
            stagnation_steps: 0,
            peak_stall_steps: 0,
            cache_chunks: step as usize + 1,
            cooldown_remaining: 0,
        },
    }
}

impl ScriptedController {
    /// From the session's FaRe settings (epsilon_p, N_s as the stall count, r_min, hypotheses).
    pub fn new(spec: &SessionSpec) -> Self {
        Self {
            epsilon: spec.fare.epsilon_p,
            stall_steps: spec.fare.n_s,
            r_min: u64::from(spec.fare.r_min),
            enabled: spec.fare.enabled,
            hypotheses: spec.fare.hypotheses.clone(),
            state: ScriptedState {
                stalled: 0,
                interventions: 0,
                record: StepDecision::not_run(0, "none", Vec::new()),
            },
            next: None,
        }
    }

    /// The rule on the committed state; returns the plan and the state it gives.
    fn plan(&self, input: &StepInput<'_>) -> (Plan, ScriptedState) {
        let mut st = self.state.clone();
        let progress = input.progress.value();
        let mut d = StepDecision::not_run(input.chunk_index, input.progress.backend(), Vec::new());
        d.progress = progress.map(f64::from);
        d.notes.push("scripted test controller (not FaRe)".into());
        let done = |mut st: ScriptedState, d| {
            st.record = d;
            (Plan::Commit(Revision::Continue), st)
        };
        if input.chunk_index == 0 {
            d.not_run.push(NotRun::FirstObservation);
            return done(st, d);
        }
        if !self.enabled {
            d.not_run.push(NotRun::Disabled);
            return done(st, d);
        }
        let mut rec = nominal_record(input.chunk_index, d.progress, st.interventions);
        match progress {
            None => {
                rec.skip_reasons.push(SkipReason::NoValidProgress);
                d.record = Some(rec);
                return done(st, d);
            }
            Some(p) if p <= self.epsilon => st.stalled += 1,
            Some(_) => st.stalled = 0,
        }
        rec.stagnation_steps = st.stalled;
        rec.stagnant = st.stalled >= self.stall_steps;
        if !rec.stagnant {
            d.record = Some(rec);
            return done(st, d);
        }
        rec.triggered = true;
        rec.trigger_causes.push(TriggerCause::Stagnation);
        // The chunk segments of history in the branch: one per executed chunk.
        let anchor = input.chunk_index.checked_sub(1 + self.r_min);
        let plans: Vec<Revision> = self
            .hypotheses
            .iter()
            .filter_map(|h| match h {
                HypothesisKind::Continue => Some(Revision::Continue),
                HypothesisKind::Prefix => anchor.map(|a| Revision::Prefix { anchor: a as usize }),
                HypothesisKind::Reset => Some(Revision::Reset),
            })
            .collect();
        rec.hypotheses_requested.clone_from(&plans);
        rec.anchor = Some(AnchorRecord {
            beta: None,
            current_position: input.chunk_index as usize,
            reference_observations: 0,
            candidates: Vec::new(),
            anchor: anchor.map(|a| a as usize),
        });
        d.record = Some(rec);
        st.record = d;
        (Plan::Verify(plans), st)
    }
}

fn mean_abs_diff(a: &[RgbImage], b: &[RgbImage]) -> f32 {
    let (mut s, mut n) = (0u64, 0u64);
    for (x, y) in a.iter().zip(b) {
        for (p, q) in x.as_raw().iter().zip(y.as_raw()) {
            s += u64::from(p.abs_diff(*q));
            n += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        s as f32 / n as f32 / 255.0
    }
}

impl Controller for ScriptedController {
    fn decide(&mut self, input: &StepInput<'_>) -> Result<Plan, EngineError> {
        let (plan, next) = self.plan(input);
        self.next = Some(next);
        Ok(plan)
    }

    fn choose(
        &mut self,
        current: &Keyframe,
        outcomes: &[HypothesisOutcome<'_>],
    ) -> Result<usize, EngineError> {
        let next = self
            .next
            .as_mut()
            .ok_or_else(|| EngineError::Internal("choose without a decided step".into()))?;
        let mut best = (0usize, f32::NEG_INFINITY);
        let mut scores = Vec::with_capacity(outcomes.len());
        next.record.kept_chunks.clear();
        for (i, o) in outcomes.iter().enumerate() {
            let e = mean_abs_diff(&current.views, &o.imagined.first);
            let p = o.predicted_progress.value();
            let score = p.unwrap_or(0.0) - e;
            scores.push(HypothesisScore {
                revision: o.summary.plan,
                predicted_progress: p.map(f64::from),
                visual_discrepancy: Some(f64::from(e)),
                motion: 0.0,
                progress_term: p.map(f64::from),
                visual_term: Some(-f64::from(e)),
                motion_term: None,
                score: f64::from(score),
            });
            next.record.kept_chunks.push(o.summary.kept_chunks);
            if score > best.1 {
                best = (i, score);
            }
        }
        let choice = outcomes
            .get(best.0)
            .map(|o| o.summary.plan)
            .ok_or_else(|| EngineError::Internal("no outcome to choose from".into()))?;
        if choice != Revision::Continue {
            next.interventions += 1;
            next.stalled = 0;
        }
        let rec = next
            .record
            .record
            .as_mut()
            .ok_or_else(|| EngineError::Internal("choose without a triggered step".into()))?;
        rec.verification = Some(VerificationRecord {
            terms: TermStatuses {
                progress: TermStatus::Active,
                visual: TermStatus::Active,
                motion: TermStatus::Disabled,
            },
            hypotheses: scores,
        });
        rec.choice = choice;
        rec.choice_basis = ChoiceBasis::Verified;
        rec.interventions_used = next.interventions;
        Ok(best.0)
    }

    fn commit(&mut self) -> Result<(), EngineError> {
        self.state = self
            .next
            .take()
            .ok_or_else(|| EngineError::Internal("commit without a decided step".into()))?;
        Ok(())
    }

    fn abort(&mut self) {
        self.next = None;
    }

    fn record(&self) -> StepDecision {
        self.state.record.clone()
    }

    fn interventions(&self) -> u32 {
        self.state.interventions
    }
}

/// Makes a [`ScriptedController`] per session.
#[derive(Debug, Clone, Copy, Default)]
pub struct ScriptedControllerFactory;

impl ControllerFactory for ScriptedControllerFactory {
    fn for_session(&self, spec: &SessionSpec) -> Result<Box<dyn Controller>, EngineError> {
        Ok(Box::new(ScriptedController::new(spec)))
    }
}
