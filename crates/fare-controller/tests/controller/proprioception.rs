//! The measured robot state (proprioception), when the step input carries it, is what the
//! admissibility gate and `m_q` read; without it the executed actions stand in.

use crate::common::*;
use fare_controller::{
    ActionChunk, DecisionRecord, Error, FareConfig, HypothesisResult, Revision, StepInput,
};

fn with_state(executed: ActionChunk, state: Option<ActionChunk>, cfg: &FareConfig) -> StepInput {
    StepInput {
        robot_state: state,
        ..input(executed, obs(cfg, 0.2), Some(0.0))
    }
}

/// A stalled episode (p = 0 every step), each step's input made by `step`; the hypotheses
/// come from `script`.
fn stalled(
    cfg: &FareConfig,
    steps: usize,
    step: impl Fn() -> StepInput,
    script: impl Fn(&[Revision]) -> Vec<HypothesisResult>,
) -> Vec<DecisionRecord> {
    let mut ctl = started_at(cfg, 0.2);
    (0..steps)
        .map(|_| ctl.step_with(step(), &script).unwrap())
        .collect()
}

fn neutral(cfg: &FareConfig) -> impl Fn(&[Revision]) -> Vec<HypothesisResult> + '_ {
    move |req| results(cfg, 0.2, req, same(NEUTRAL))
}

#[test]
fn the_gate_reads_the_measured_state_when_present() {
    let cfg = small_config();
    // Commanded: the gripper closes while the arm moves (a grasp, inadmissible). Measured:
    // the gripper never moved (it was already closed on the block, say): admissible.
    let measured_steady = stalled(
        &cfg,
        3,
        || with_state(grasping(), Some(moving()), &cfg),
        neutral(&cfg),
    );
    assert!(measured_steady.iter().all(|r| r.admissible));
    assert!(measured_steady.iter().any(|r| r.triggered));

    // The same commands without the state: the commanded grasp defers every trigger.
    let commanded = stalled(
        &cfg,
        3,
        || with_state(grasping(), None, &cfg),
        neutral(&cfg),
    );
    assert!(commanded.iter().all(|r| !r.admissible && !r.triggered));
    assert!(commanded.iter().any(|r| r.stagnant));

    // Commanded steady, but the measured gripper closed while the arm moved: deferred.
    let measured_grasp = stalled(
        &cfg,
        3,
        || with_state(moving(), Some(grasping()), &cfg),
        neutral(&cfg),
    );
    assert!(measured_grasp.iter().all(|r| !r.admissible && !r.triggered));
    assert_eq!(measured_grasp[2].arms[0].gripper_variation, 1.0);
}

/// Every hypothesis predicts a still chunk; Continue's sits where the arm is (x = 0.1),
/// the others 0.2 further along x.
fn still_chunks(cfg: &FareConfig) -> impl Fn(&[Revision]) -> Vec<HypothesisResult> + '_ {
    move |req| {
        let mut out = results(cfg, 0.2, req, same(Outcome::new(0.0, 0.0, 0.0)));
        for h in &mut out {
            if h.revision != Revision::Continue {
                for t in 0..h.actions.steps {
                    h.actions.data[t * C + LEFT_X] += 0.2;
                }
            }
        }
        out
    }
}

fn first_recovery(records: &[DecisionRecord]) -> &DecisionRecord {
    records
        .iter()
        .find(|r| r.verification.is_some())
        .expect("a verified recovery")
}

#[test]
fn m_q_is_measured_from_the_last_measured_pose() {
    let cfg = small_config();
    // The arm stands at x = 0.1 (the state of a still chunk).
    let measured = stalled(
        &cfg,
        3,
        || with_state(moving(), Some(still()), &cfg),
        still_chunks(&cfg),
    );
    let rec = first_recovery(&measured);
    for h in &rec.verification.as_ref().unwrap().hypotheses {
        let want = if h.revision == Revision::Continue {
            0.0
        } else {
            0.2
        };
        assert!(
            (h.motion - want).abs() < 1e-6,
            "{:?}: {}",
            h.revision,
            h.motion
        );
    }
    // Continue would hold the arm still (m = 0 < tau_m, penalised): a revision wins.
    assert_ne!(rec.choice, Revision::Continue);

    // Without the state each chunk is measured from its own first step: all still, a tie,
    // which goes to Continue.
    let commanded = stalled(
        &cfg,
        3,
        || with_state(moving(), None, &cfg),
        still_chunks(&cfg),
    );
    let rec = first_recovery(&commanded);
    assert!(rec
        .verification
        .as_ref()
        .unwrap()
        .hypotheses
        .iter()
        .all(|h| h.motion == 0.0));
    assert_eq!(rec.choice, Revision::Continue);
}

#[test]
fn a_bad_robot_state_is_refused_naming_the_field_and_changes_nothing() {
    let cfg = small_config();
    let mut ctl = started_at(&cfg, 0.2);
    let short = ActionChunk::new(vec![0.0; (T - 1) * C], T - 1, C);
    let mut nan = still();
    nan.data[5] = f32::NAN;
    for (bad, what) in [(short, "steps"), (nan, "value")] {
        let before = ctl.clone();
        let e = ctl
            .begin_step(with_state(moving(), Some(bad), &cfg))
            .unwrap_err();
        match (&e, what) {
            (Error::ActionShape { field, reason }, "steps") => {
                assert_eq!(field, "robot_state");
                assert!(reason.contains(&format!("expected {T} steps")), "{reason}");
            }
            (Error::ActionValue { field, index, .. }, "value") => {
                assert_eq!((field.as_str(), *index), ("robot_state", 5));
            }
            _ => panic!("{what}: {e}"),
        }
        assert_eq!(ctl, before);
    }
}
