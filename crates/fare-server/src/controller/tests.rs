//! Unit tests of the FaRe controller adapter: the config mapping, range checks, verification,
//! ablations, missing progress and a failed step's rollback.

use super::*;
use crate::config::ServeArgs;
use crate::engine::{CandidateSummary, ImaginedViews};
use fare_proto::domain::{
    ActionChunk, CounterPolicy, GripperMeasure, HypothesisKind, NotRun, Observation, PeakPolicy,
};
use fare_proto::v1;

/// The committed decision as a client receives it.
fn wire(c: &FareController) -> v1::DecisionRecord {
    v1::DecisionRecord::from(&c.record())
}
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
    let mut last = Plan::Commit(Revision::Continue);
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
    use Revision::{Continue, Prefix, Reset};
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
    assert_eq!(plans, [Continue, Prefix { anchor: 1 }, Reset]);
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
    let r = wire(&c);
    assert!(r.triggered);
    assert_eq!(r.trigger_reason, v1::TriggerReason::Stagnation as i32);
    assert_eq!(r.choice, v1::Hypothesis::Reset as i32);
    assert_eq!(r.choice_basis, v1::ChoiceBasis::Verified as i32);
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
    let r = wire(&c);
    assert_eq!(
        (r.choice, r.choice_basis),
        (
            v1::Hypothesis::Prefix as i32,
            v1::ChoiceBasis::Unverified as i32
        )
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
    assert_eq!(
        drive(&mut c, &cfg, &[0.0; 6]),
        Plan::Commit(Revision::Continue)
    );
    let r = c.record();
    assert_eq!(r.not_run, vec![NotRun::Disabled]);
    assert!(r.record.is_none());
    assert_eq!(r.progress, Some(0.0));
    assert!(wire(&c)
        .skip_reasons
        .contains(&(v1::SkipReason::Disabled as i32)));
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
    assert_eq!(plan, Plan::Commit(Revision::Continue));
    c.commit().unwrap();
    let r = wire(&c);
    assert_eq!(r.progress, None);
    assert_eq!(r.progress_backend, "openai");
    assert_eq!(r.progress_invalid_reason, "timed out after 10 ms");
    assert!(r
        .skip_reasons
        .contains(&(v1::SkipReason::NoValidProgress as i32)));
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
    assert_eq!(c.decide(&input).unwrap(), Plan::Commit(Revision::Continue));
    c.abort();
    assert!(c.replay_record().is_none());
    assert_eq!(c.inner().phase(), fare_controller::Phase::NotStarted);
    assert_eq!(c.decide(&input).unwrap(), Plan::Commit(Revision::Continue));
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
