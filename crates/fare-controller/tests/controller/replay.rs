//! Offline replay: same config reproduces the live decisions; other configs re-decide,
//! report divergence, and stop (never invent) when recorded hypotheses are missing.

use crate::common::*;
use fare_controller::{
    replay, Ablation, Controller, DecisionRecord, FareConfig, MissingReason, Plan, RecordedStep,
    Recording, ReplayEnd, ReplayError, Revision, TriggerCause,
};

const O: f32 = 0.2;

/// Continue best under the full score, Prefix best on progress alone.
fn script(q: &Revision) -> Outcome {
    match q {
        Revision::Continue => Outcome::new(0.4, 0.0, 0.05),
        Revision::Prefix { .. } => Outcome::new(0.5, 0.25, 0.05),
        Revision::Reset => Outcome::new(0.1, 0.0, 0.05),
    }
}

/// Runs a live episode under `cfg` (progress 0.5, 0.5, then a stall) and records it the
/// way the server would.
fn live(cfg: &FareConfig, steps: usize) -> (Recording, Vec<DecisionRecord>) {
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    let o0 = obs(cfg, O);
    ctl.start_episode(o0.clone()).unwrap();
    let mut recording = Recording {
        initial_observation: o0,
        steps: Vec::new(),
    };
    let mut decisions = Vec::new();
    for i in 0..steps {
        let p = if i < 2 { 0.5 } else { 0.0 };
        let step_input = input(moving(), obs(cfg, O), Some(p));
        let plan = ctl.begin_step(step_input.clone()).unwrap();
        let generated = match &plan.action {
            Plan::Verify(req) => results(cfg, O, req, script),
            Plan::Commit(_) => Vec::new(),
        };
        if !generated.is_empty() {
            ctl.submit_hypotheses(generated.clone()).unwrap();
        }
        let rec = ctl.commit().unwrap();
        recording.steps.push(RecordedStep {
            input: step_input,
            hypotheses: generated,
            committed: rec.choice,
        });
        decisions.push(rec);
    }
    (recording, decisions)
}

#[test]
fn same_config_reproduces_the_live_run() {
    let cfg = FareConfig::default();
    let (recording, live_decisions) = live(&cfg, 12);
    assert!(live_decisions.iter().filter(|r| r.triggered).count() >= 2);
    let out = replay(&cfg, &recording).unwrap();
    assert_eq!(out.end, ReplayEnd::Complete);
    assert_eq!(out.first_divergence, None);
    assert_eq!(out.decisions, live_decisions);

    // Through JSON (what `fare replay` reads) the result is the same.
    let json = serde_json::to_string(&recording).unwrap();
    let back: Recording = serde_json::from_str(&json).unwrap();
    assert_eq!(back, recording);
    let again = replay(&cfg, &back).unwrap();
    assert_eq!(again, out);
    let out_json = serde_json::to_value(&again).unwrap();
    assert_eq!(out_json["end"]["end"], "complete");
}

#[test]
fn other_scores_diverge_then_stop_at_the_next_verification() {
    let cfg = FareConfig::default();
    let (recording, live_decisions) = live(&cfg, 12);
    let first_trigger = live_decisions.iter().find(|r| r.triggered).unwrap();
    assert_eq!(first_trigger.choice, Revision::Continue);

    // Progress alone prefers Prefix: the replay commits something else at the first
    // trigger, and the next verification would need hypotheses from another cache.
    let out = replay(&cfg.clone().with_ablation(Ablation::TermsP), &recording).unwrap();
    assert_eq!(out.first_divergence, Some(first_trigger.step));
    let diverged = out
        .decisions
        .iter()
        .find(|r| r.step == first_trigger.step)
        .unwrap();
    assert!(matches!(diverged.choice, Revision::Prefix { .. }));
    match &out.end {
        ReplayEnd::MissingHypotheses {
            step,
            reason,
            missing,
            ..
        } => {
            assert!(*step > first_trigger.step);
            assert_eq!(
                *reason,
                MissingReason::Diverged {
                    since_step: first_trigger.step
                }
            );
            assert!(!missing.is_empty());
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn unrecorded_hypotheses_are_reported_not_invented() {
    let cfg = FareConfig::default();
    let (recording, _) = live(&cfg, 12);
    // Without the trigger, step 1 already needs hypotheses the recording lacks.
    let out = replay(&cfg.clone().with_ablation(Ablation::NoTrigger), &recording).unwrap();
    assert!(out.decisions.is_empty());
    assert_eq!(
        out.end,
        ReplayEnd::MissingHypotheses {
            step: 1,
            index: 0,
            missing: vec![Revision::Continue, Revision::Reset],
            reason: MissingReason::NotRecorded
        }
    );

    // An earlier trigger (N_s = 1) stops at the first stall step, after the nominal ones.
    let mut early = cfg.clone();
    early.trigger.n_s = 1;
    let out = replay(&early, &recording).unwrap();
    assert_eq!(out.decisions.len(), 2);
    assert!(matches!(
        out.end,
        ReplayEnd::MissingHypotheses {
            step: 3,
            reason: MissingReason::NotRecorded,
            ..
        }
    ));
}

#[test]
fn replay_without_verification_needs_no_hypotheses() {
    let cfg = FareConfig::default();
    let (recording, live_decisions) = live(&cfg, 12);
    let out = replay(
        &cfg.clone().with_ablation(Ablation::NoVerification),
        &recording,
    )
    .unwrap();
    assert_eq!(out.end, ReplayEnd::Complete);
    assert_eq!(out.decisions.len(), 12);
    // The trigger statistics agree up to the first recovery.
    let first = live_decisions.iter().position(|r| r.triggered).unwrap();
    for (a, b) in out.decisions.iter().zip(&live_decisions).take(first + 1) {
        assert_eq!(a.accumulated_progress, b.accumulated_progress);
        assert_eq!(a.stagnation_steps, b.stagnation_steps);
        assert_eq!(a.triggered, b.triggered);
    }
    // ... where it commits the prefix directly.
    assert!(matches!(
        out.decisions[first].choice,
        Revision::Prefix { .. }
    ));
    assert_eq!(out.first_divergence, Some(out.decisions[first].step));
    assert_eq!(
        out.decisions[first].trigger_causes,
        vec![TriggerCause::Stagnation]
    );
}

#[test]
fn replay_rejects_invalid_setups_and_data() {
    let cfg = FareConfig::default();
    let (recording, _) = live(&cfg, 3);
    let mut bad = cfg.clone();
    bad.verification.tau_m = -1.0;
    assert!(matches!(
        replay(&bad, &recording),
        Err(ReplayError::Setup(_))
    ));
    // Views recorded at another working resolution.
    let mut small = small_config();
    small.observation.views[0] = cfg.observation.views[0].clone();
    match replay(&small, &recording) {
        Err(ReplayError::Setup(e)) => {
            assert!(
                e.to_string().contains("initial_observation.views[1]"),
                "{e}"
            )
        }
        other => panic!("{other:?}"),
    }
    let mut corrupt = recording.clone();
    corrupt.steps[1].input.progress = Some(f32::NAN);
    match replay(&cfg, &corrupt) {
        Err(ReplayError::Step { index, source }) => {
            assert_eq!(index, 1);
            assert!(source.to_string().starts_with("progress:"), "{source}");
        }
        other => panic!("{other:?}"),
    }
}
