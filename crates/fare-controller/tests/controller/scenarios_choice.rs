//! Episode-level scenarios driven by scripted fakes, on what recovery commits and what it
//! leaves: ties, a missing p̂, the after-recovery policies, the default working resolution
//! end to end, and the record and plan contracts with the server.

use crate::common::*;
use fare_controller::{
    Controller, CounterPolicy, DecisionRecord, FareConfig, HypothesisResult, Observation,
    PeakPolicy, Plan, PrefixProgressPolicy, ResetProgressPolicy, Revision, SkipReason, TermStatus,
    View,
};

/// Equal scores go to the hypothesis that revises less.
#[test]
fn ties_prefer_less_revision() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let setup = || {
        let mut d = Driver::new(cfg.clone(), 0.2);
        d.nominal(0.2, Some(0.5));
        d
    };
    let mut d = setup();
    let r = d.step(moving(), 0.2, Some(0.0), same(Outcome::new(0.3, 0.0, 0.05)));
    assert_eq!(r.hypotheses_requested.len(), 3);
    let j: Vec<f64> = r
        .verification
        .as_ref()
        .unwrap()
        .hypotheses
        .iter()
        .map(|h| h.score)
        .collect();
    assert!(j.iter().all(|&x| x == j[0]), "{j:?}");
    assert_eq!(r.choice, Revision::Continue);
    // Prefix and Reset tie above Continue: Prefix.
    let mut d = setup();
    let r = d.step(moving(), 0.2, Some(0.0), |q: &Revision| match q {
        Revision::Continue => Outcome::new(0.1, 0.0, 0.05),
        _ => Outcome::new(0.3, 0.0, 0.05),
    });
    assert_eq!(r.choice, Revision::Prefix { anchor: 0 });
}

/// A missing p̂ for one hypothesis drops the progress term for all, and the record says so.
#[test]
fn unavailable_predicted_progress_uses_remaining_terms() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut d = Driver::new(cfg, 0.25);
    d.nominal(0.25, Some(0.5));
    let r = d.step(moving(), 0.25, Some(0.0), |q: &Revision| match q {
        Revision::Continue => Outcome {
            p_hat: None,
            frame_offset: Some(0.25), // e = 0.0625 -> -0.125
            dx: 0.05,
        },
        Revision::Prefix { .. } => Outcome::new(0.9, 0.125, 0.05), // -0.03125
        Revision::Reset => Outcome::new(-0.5, 0.0, 0.05),          // 0
    });
    let v = r.verification.as_ref().unwrap();
    assert_eq!(v.terms.progress, TermStatus::Unavailable);
    assert_eq!(v.terms.visual, TermStatus::Active);
    assert!(v.hypotheses.iter().all(|h| h.progress_term.is_none()));
    assert_eq!(v.hypotheses[1].predicted_progress, Some(0.9f32 as f64));
    close(v.hypotheses[0].score, -0.125);
    close(v.hypotheses[1].score, -0.03125);
    close(v.hypotheses[2].score, 0.0);
    assert_eq!(r.choice, Revision::Reset);

    // No first frames: the visual term is unavailable.
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut d = Driver::new(cfg, 0.25);
    d.nominal(0.25, Some(0.5));
    let r = d.step(moving(), 0.25, Some(0.0), |_: &Revision| Outcome {
        p_hat: Some(0.2),
        frame_offset: None,
        dx: 0.05,
    });
    let v = r.verification.as_ref().unwrap();
    assert_eq!(v.terms.visual, TermStatus::Unavailable);
    assert!(v.hypotheses.iter().all(|h| h.visual_discrepancy.is_none()));
}

/// After-recovery policies: rolling P back to the anchor, zeroing it on Reset, keeping
/// the peak and the counters.
#[test]
fn after_recovery_policies() {
    let prefix_wins = |q: &Revision| match q {
        Revision::Prefix { .. } => Outcome::new(0.9, 0.0, 0.05),
        _ => NEUTRAL,
    };
    let reset_wins = |q: &Revision| match q {
        Revision::Reset => Outcome::new(0.9, 0.0, 0.05),
        _ => NEUTRAL,
    };
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    cfg.after_recovery.prefix_progress = PrefixProgressPolicy::RollBackToAnchor;
    let mut d = Driver::new(cfg.clone(), 0.2);
    d.nominal(0.2, Some(0.5)); // P = 0.5 after chunk 0
    d.nominal(0.2, Some(0.5)); // P = 0.75 after chunk 1 -> beta = 1
    let r = d.step(moving(), 0.2, Some(-0.2), prefix_wins); // P = 0.6 at step 3
    close(r.accumulated_progress, 0.6);
    assert_eq!(r.choice, Revision::Prefix { anchor: 1 });
    close(r.after.accumulated_progress, 0.75);
    close(r.after.peak_progress, 0.75);

    // P zeroed on Reset; the paper's peak and counters are kept (defaults)...
    cfg.after_recovery.prefix_progress = PrefixProgressPolicy::Keep;
    cfg.after_recovery.reset_progress = ResetProgressPolicy::Zero;
    let mut d = Driver::new(cfg.clone(), 0.2);
    d.nominal(0.2, Some(0.5));
    let r = d.step(moving(), 0.2, Some(0.0), reset_wins);
    assert_eq!(r.choice, Revision::Reset);
    assert_eq!(r.after.accumulated_progress, 0.0);
    close(r.after.peak_progress, 0.5);
    assert_eq!((r.after.stagnation_steps, r.after.peak_stall_steps), (1, 1));
    // ...or reset with it: P* := P = 0, s = k = 0.
    cfg.after_recovery.peak = PeakPolicy::ResetToCurrent;
    cfg.after_recovery.counters = CounterPolicy::Reset;
    let mut d = Driver::new(cfg, 0.2);
    d.nominal(0.2, Some(0.5));
    let r = d.step(moving(), 0.2, Some(0.0), reset_wins);
    assert_eq!(r.choice, Revision::Reset);
    assert_eq!(
        (r.after.accumulated_progress, r.after.peak_progress),
        (0.0, 0.0)
    );
    assert_eq!((r.after.stagnation_steps, r.after.peak_stall_steps), (0, 0));
}

/// The default working resolution end to end: `d_i` and `e_q` are means over the
/// pixels of each view at its configured size (cam_high 80x64, wrists 40x32), and the
/// maximum over views. A patch of 8x8 pixels weighs 4x more in a wrist view than in the
/// top view, so a wrong size, a mean over the wrong count or a sum instead of a maximum
/// over views gives another number.
#[test]
fn default_working_resolution_end_to_end() {
    use Revision::{Continue, Prefix, Reset};
    let cfg = FareConfig::default();
    let sizes: Vec<(usize, usize)> = cfg
        .observation
        .views
        .iter()
        .map(|v| (v.width, v.height))
        .collect();
    assert_eq!(sizes, vec![(80, 64), (40, 32), (40, 32)]);
    // Every view 0.5, with an 8x8 patch at `patch` in the top and left wrist views.
    let scene = |patch: f32| {
        Observation::new(
            cfg.observation
                .views
                .iter()
                .enumerate()
                .map(|(v, s)| {
                    let mut view = View::filled(s.width, s.height, s.channels, 0.5).unwrap();
                    if v < 2 {
                        for y in 0..8 {
                            for x in 0..8 {
                                for c in 0..3 {
                                    view.data[(y * s.width + x) * 3 + c] = patch;
                                }
                            }
                        }
                    }
                    view
                })
                .collect(),
        )
    };
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    ctl.start_episode(scene(0.5)).unwrap();
    let nominal = |ctl: &mut Controller, o: Observation, p: f32| {
        ctl.step_with(input(moving(), o, Some(p)), |_| Vec::new())
            .unwrap()
    };
    assert!(!nominal(&mut ctl, scene(0.5), 0.5).triggered); // o_1, p_0 > eps: beta = 0
    assert!(!nominal(&mut ctl, scene(0.5), 0.0).triggered); // o_2, s = 1
                                                            // o_3 with the patch at 1.0; s = 2 triggers.
    let plan = ctl
        .begin_step(input(moving(), scene(1.0), Some(0.0)))
        .unwrap();
    let Plan::Verify(req) = plan.action else {
        panic!("expected verification, got {:?}", plan.action)
    };
    assert_eq!(req, [Continue, Prefix { anchor: 0 }, Reset]);
    // Every hypothesis imagines the scene without the patch: e_q = max_v MSE(o_3, ô) is
    // the wrist's 8*8*3 * 0.5^2 / (40*32*3) = 0.0125 (the top view gives 0.003125).
    let results: Vec<HypothesisResult> = req
        .iter()
        .map(|r| HypothesisResult {
            revision: *r,
            first_frame: Some(scene(0.5)),
            predicted_progress: Some(0.1),
            actions: moving(),
        })
        .collect();
    ctl.submit_hypotheses(results).unwrap();
    let r = ctl.commit().unwrap();
    // ō_3 = (o_2 + o_3) / 2 has the patch at 0.75: d_0 = 8*8*3 * 0.25^2 / 3840 = 0.003125.
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, Some(0));
    assert_eq!(a.anchor, Some(0));
    close(a.candidates[0].distance.unwrap(), 0.003125);
    let v = r.verification.as_ref().unwrap();
    for h in &v.hypotheses {
        close(h.visual_discrepancy.unwrap(), 0.0125);
        close(h.visual_term.unwrap(), -0.025);
    }
    // Memory: 3 history observations + 2 recent ones of 80*64*3 + 2 * 40*32*3 floats.
    let per_obs = (80 * 64 * 3 + 2 * 40 * 32 * 3) * 4;
    assert_eq!(scene(0.5).bytes(), per_obs);
    assert_eq!(ctl.memory_bytes(), 5 * per_obs);
}

/// The record's JSON field names are a contract with the server.
#[test]
fn decision_record_field_names_are_stable() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut d = Driver::new(cfg, 0.2);
    d.nominal(0.2, Some(0.5));
    let r = d.nominal(0.2, Some(0.0));
    let v = serde_json::to_value(&r).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    let mut expected = vec![
        "step",
        "cache_chunks",
        "progress",
        "accumulated_progress",
        "peak_progress_before",
        "peak_progress",
        "stagnation_steps",
        "peak_stall_steps",
        "stagnant",
        "admissible",
        "arms",
        "blocking_arms",
        "triggered",
        "trigger_causes",
        "skip_reasons",
        "interventions_used",
        "interventions_budget",
        "anchor",
        "hypotheses_requested",
        "verification",
        "choice",
        "choice_basis",
        "after",
    ];
    let mut got = keys.clone();
    got.sort_unstable();
    expected.sort_unstable();
    assert_eq!(got, expected);
    assert_eq!(v["trigger_causes"][0], "stagnation");
    assert_eq!(v["choice"]["kind"], "continue");
    assert_eq!(v["anchor"]["candidates"][0]["status"], "chosen");
    assert_eq!(v["verification"]["terms"]["progress"], "active");
    assert_eq!(v["choice_basis"], "verified");
    let back: DecisionRecord = serde_json::from_value(v).unwrap();
    assert_eq!(back, r);
    let skip = serde_json::to_value(SkipReason::BudgetSpent { used: 5, budget: 5 }).unwrap();
    assert_eq!(
        skip,
        serde_json::json!({"reason": "budget_spent", "used": 5, "budget": 5})
    );
}

/// The server moves a controller into its session task and traces plans.
#[test]
fn controller_is_send_sync_and_plans_serialize() {
    fn assert_send_sync<T: Send + Sync + 'static>() {}
    assert_send_sync::<Controller>();
    let plan = Plan::Verify(vec![Revision::Continue, Revision::Prefix { anchor: 2 }]);
    assert_eq!(
        serde_json::to_value(&plan).unwrap(),
        serde_json::json!({
            "action": "verify",
            "revisions": [{"kind": "continue"}, {"kind": "prefix", "anchor": 2}]
        })
    );
    let commit = Plan::Commit(Revision::Reset);
    let back: Plan = serde_json::from_str(&serde_json::to_string(&commit).unwrap()).unwrap();
    assert_eq!(back, commit);
}
