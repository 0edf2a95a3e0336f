//! Bad inputs give typed errors naming the field, never panics, and change no state.

use crate::common::*;
use fare_controller::{
    vision, ActionChunk, Controller, Error, FareConfig, HypothesisResult, Observation, Phase, Plan,
    Revision, StepInput, View,
};

fn started(cfg: &FareConfig) -> Controller {
    let mut ctl = started_at(cfg, 0.2);
    // Some history so that state changes would be visible.
    for p in [0.5, 0.5] {
        scripted_step(&mut ctl, cfg, moving(), 0.2, Some(p), same(NEUTRAL));
    }
    ctl
}

/// Asserts that `f` fails and leaves the controller exactly as it was.
fn rejects(ctl: &mut Controller, f: impl FnOnce(&mut Controller) -> Result<(), Error>) -> Error {
    let before = ctl.clone();
    let err = f(ctl).expect_err("must be rejected");
    assert_eq!(*ctl, before, "state changed on error: {err}");
    err
}

fn field_of(err: &Error) -> String {
    match err {
        Error::ProgressOutOfRange { field, .. }
        | Error::ViewCount { field, .. }
        | Error::ViewShape { field, .. }
        | Error::ViewData { field, .. }
        | Error::PixelOutOfRange { field, .. }
        | Error::ActionShape { field, .. }
        | Error::ActionValue { field, .. } => field.clone(),
        other => panic!("no field in {other:?}"),
    }
}

#[test]
fn begin_step_rejects_bad_inputs_without_state_change() {
    let cfg = FareConfig::default();
    let mut ctl = started(&cfg);
    let good = || input(moving(), obs(&cfg, 0.2), Some(0.0));

    for p in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1.5, -1.01] {
        let e = rejects(&mut ctl, |c| {
            c.begin_step(StepInput {
                progress: Some(p),
                ..good()
            })
            .map(drop)
        });
        assert!(matches!(e, Error::ProgressOutOfRange { .. }), "{e}");
        assert_eq!(field_of(&e), "progress");
    }

    // View count.
    let mut two = good();
    two.observation.views.pop();
    let e = rejects(&mut ctl, |c| c.begin_step(two).map(drop));
    assert!(
        matches!(
            e,
            Error::ViewCount {
                expected: 3,
                got: 2,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(field_of(&e), "observation.views");

    // View size.
    let mut wrong = good();
    wrong.observation.views[1] = View::filled(40, 31, 3, 0.2).unwrap();
    let e = rejects(&mut ctl, |c| c.begin_step(wrong).map(drop));
    assert!(
        matches!(
            e,
            Error::ViewShape {
                height: 31,
                expected_height: 32,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(field_of(&e), "observation.views[1]");
    assert!(e.to_string().contains("expected 40x32x3"), "{e}");

    // Data length (built without the validating constructor).
    let mut short = good();
    short.observation.views[2].data.pop();
    let e = rejects(&mut ctl, |c| c.begin_step(short).map(drop));
    assert!(matches!(e, Error::ViewData { .. }), "{e}");
    assert_eq!(field_of(&e), "observation.views[2]");

    // Pixel range.
    for bad in [f32::NAN, 1.2, -0.1] {
        let mut px = good();
        px.observation.views[0].data[7] = bad;
        let e = rejects(&mut ctl, |c| c.begin_step(px).map(drop));
        assert!(matches!(e, Error::PixelOutOfRange { index: 7, .. }), "{e}");
    }

    // Action shape and values.
    let bad_actions = [
        ActionChunk::new(vec![0.0; T * 15], T, 15),
        ActionChunk::new(vec![0.0; T * C - 1], T, C),
        ActionChunk::new(vec![], 0, C),
    ];
    for a in bad_actions {
        let e = rejects(&mut ctl, |c| {
            c.begin_step(StepInput {
                executed_actions: a,
                ..good()
            })
            .map(drop)
        });
        assert!(matches!(e, Error::ActionShape { .. }), "{e}");
        assert_eq!(field_of(&e), "executed_actions");
    }
    let mut nan = moving();
    nan.data[3] = f32::NAN;
    let e = rejects(&mut ctl, |c| {
        c.begin_step(StepInput {
            executed_actions: nan,
            ..good()
        })
        .map(drop)
    });
    assert!(matches!(e, Error::ActionValue { index: 3, .. }), "{e}");

    // Protocol order.
    let e = rejects(&mut ctl, |c| c.commit().map(drop));
    assert_eq!(
        e,
        Error::WrongPhase {
            call: "commit",
            phase: Phase::Idle
        }
    );
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(vec![]).map(drop));
    assert!(matches!(
        e,
        Error::WrongPhase {
            phase: Phase::Idle,
            ..
        }
    ));

    // A good step still works afterwards.
    assert!(ctl.begin_step(good()).is_ok());
}

#[test]
fn fixed_chunk_length_is_enforced() {
    let mut cfg = FareConfig::default();
    cfg.motion.action_steps = Some(T + 1);
    let mut ctl = started_at(&cfg, 0.2);
    let e = rejects(&mut ctl, |c| {
        c.begin_step(input(moving(), obs(&cfg, 0.2), None))
            .map(drop)
    });
    assert!(e.to_string().contains("expected 9 steps, got 8"), "{e}");
}

#[test]
fn empty_history_and_bad_episode_start() {
    let cfg = FareConfig::default();
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    assert_eq!(ctl.phase(), Phase::NotStarted);
    let e = rejects(&mut ctl, |c| {
        c.begin_step(input(moving(), obs(&cfg, 0.2), None))
            .map(drop)
    });
    assert_eq!(e, Error::EmptyHistory { call: "begin_step" });
    let e = rejects(&mut ctl, |c| c.commit().map(drop));
    assert_eq!(e, Error::EmptyHistory { call: "commit" });
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(vec![]).map(drop));
    assert!(matches!(e, Error::EmptyHistory { .. }));
    let mut o0 = obs(&cfg, 0.2);
    o0.views.truncate(1);
    let e = rejects(&mut ctl, |c| c.start_episode(o0));
    assert_eq!(field_of(&e), "initial_observation.views");
    // A restart attempt with a bad o_0 keeps a running episode too.
    let mut ctl = started(&cfg);
    let e = rejects(&mut ctl, |c| c.start_episode(Observation::new(vec![])));
    assert!(matches!(e, Error::ViewCount { .. }));
    assert!(vision::mean_observation(&[]).is_err());
}

#[test]
fn invalid_config_is_rejected() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_k = 0;
    match Controller::new(cfg) {
        Err(Error::Config(c)) => assert_eq!(c.field, "trigger.n_k"),
        other => panic!("{other:?}"),
    }
    let mut cfg = FareConfig::default();
    cfg.motion.layout.arms[0].position = [0, 1, 99];
    assert!(matches!(Controller::new(cfg), Err(Error::Config(_))));
}

/// Opens step 4 of a stall (anchor 1) with the full hypothesis set.
fn at_verification() -> (FareConfig, Controller, Vec<Revision>) {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut ctl = started(&cfg);
    let plan = ctl
        .begin_step(input(moving(), obs(&cfg, 0.2), Some(0.0)))
        .unwrap();
    let Plan::Verify(req) = plan.action else {
        panic!("expected verification, got {:?}", plan.action)
    };
    assert_eq!(req.len(), 3);
    (cfg, ctl, req)
}

#[test]
fn submit_rejects_bad_results_without_state_change() {
    let (cfg, mut ctl, req) = at_verification();
    let good = || results(&cfg, 0.2, &req, same(Outcome::new(0.1, 0.0, 0.05)));
    assert_eq!(ctl.phase(), Phase::AwaitingHypotheses);

    let mut missing = good();
    missing.remove(1);
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(missing).map(drop));
    assert_eq!(e, Error::MissingHypothesis { revision: req[1] });

    let mut dup = good();
    dup[2] = dup[0].clone();
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(dup).map(drop));
    assert_eq!(
        e,
        Error::DuplicateHypothesis {
            index: 2,
            revision: Revision::Continue
        }
    );

    let mut unexpected = good();
    unexpected[1].revision = Revision::Prefix { anchor: 0 };
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(unexpected).map(drop));
    assert!(
        matches!(e, Error::UnexpectedHypothesis { index: 1, .. }),
        "{e}"
    );

    let mut p_hat = good();
    p_hat[1].predicted_progress = Some(f32::NAN);
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(p_hat).map(drop));
    assert_eq!(field_of(&e), "hypotheses[1].predicted_progress");

    let mut frame = good();
    frame[0].first_frame.as_mut().unwrap().views[2] = View::filled(4, 4, 3, 0.2).unwrap();
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(frame).map(drop));
    assert_eq!(field_of(&e), "hypotheses[0].first_frame.views[2]");

    let mut actions = good();
    actions[2].actions = ActionChunk::new(vec![0.0; T * (C + 1)], T, C + 1);
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(actions).map(drop));
    assert_eq!(field_of(&e), "hypotheses[2].actions");

    let e = rejects(&mut ctl, |c| c.commit().map(drop));
    assert!(matches!(
        e,
        Error::WrongPhase {
            phase: Phase::AwaitingHypotheses,
            ..
        }
    ));
    let e = rejects(&mut ctl, |c| {
        c.begin_step(input(moving(), obs(&cfg, 0.2), Some(0.0)))
            .map(drop)
    });
    assert!(matches!(
        e,
        Error::WrongPhase {
            call: "begin_step",
            ..
        }
    ));

    // Results in another order are fine; then commit.
    let mut shuffled = good();
    shuffled.reverse();
    let verdict = ctl.submit_hypotheses(shuffled).unwrap();
    let order: Vec<Revision> = verdict
        .verification
        .hypotheses
        .iter()
        .map(|h| h.revision)
        .collect();
    assert_eq!(order, req, "scores are reported in request order");
    assert_eq!(ctl.phase(), Phase::AwaitingCommit);
    let e = rejects(&mut ctl, |c| c.submit_hypotheses(good()).map(drop));
    assert!(matches!(
        e,
        Error::WrongPhase {
            phase: Phase::AwaitingCommit,
            ..
        }
    ));
    ctl.commit().unwrap();
    assert_eq!(ctl.phase(), Phase::Idle);
}

#[test]
fn abort_and_failed_step_with_restore_the_state() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut ctl = started(&cfg);
    let before = ctl.clone();
    ctl.begin_step(input(moving(), obs(&cfg, 0.2), Some(0.0)))
        .unwrap();
    assert!(ctl.abort_step());
    assert_eq!(ctl, before);
    assert!(!ctl.abort_step());

    // step_with with a generator that returns garbage: error, state unchanged.
    let e = ctl
        .step_with(input(moving(), obs(&cfg, 0.2), Some(0.0)), |_| {
            vec![HypothesisResult {
                revision: Revision::Reset,
                first_frame: None,
                predicted_progress: Some(2.0),
                actions: moving(),
            }]
        })
        .unwrap_err();
    assert!(matches!(e, Error::ProgressOutOfRange { .. }), "{e}");
    assert_eq!(ctl, before);
}

#[test]
fn math_helpers_reject_mismatches() {
    let a = View::filled(2, 2, 3, 0.5).unwrap();
    let b = View::filled(2, 3, 3, 0.5).unwrap();
    assert!(matches!(
        vision::mse(&a, &b),
        Err(Error::ShapeMismatch { .. })
    ));
    let oa = Observation::new(vec![a.clone()]);
    let ob = Observation::new(vec![a.clone(), a]);
    assert!(vision::max_view_mse(&oa, &ob).is_err());
    assert!(vision::max_view_mse(&Observation::new(vec![]), &Observation::new(vec![])).is_err());
    assert!(View::from_rgb8(2, 2, &[0; 5]).is_err());
}
