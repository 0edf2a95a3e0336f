//! Episode-level scenarios driven by scripted fakes: the paper's Fig. 4 situation, slow
//! oscillation, admissibility deferral, the no-anchor path, ties, boundaries, the budget,
//! after-recovery policies and the history bound.

mod common;

use common::*;
use fare_controller::{
    ActionChunk, CandidateStatus, ChoiceBasis, Controller, CounterPolicy, DecisionRecord,
    FareConfig, HypothesisResult, Observation, PeakPolicy, PlanAction, PrefixProgressPolicy,
    ResetProgressPolicy, Revision, SkipReason, TermStatus, TriggerCause, View,
};

const TOL: f64 = 1e-6;

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < TOL, "{a} != {b}");
}

/// Drives one controller through scripted steps.
struct Driver {
    cfg: FareConfig,
    ctl: Controller,
}

impl Driver {
    fn new(cfg: FareConfig, o0: f32) -> Self {
        let mut ctl = Controller::new(cfg.clone()).unwrap();
        ctl.start_episode(obs(&cfg, o0)).unwrap();
        Self { cfg, ctl }
    }

    /// One step: executed `actions`, new observation value `o`, progress `p`; hypotheses
    /// (if asked for) follow `script`.
    fn step(
        &mut self,
        actions: ActionChunk,
        o: f32,
        p: Option<f32>,
        script: impl Fn(&Revision) -> Outcome,
    ) -> DecisionRecord {
        let cfg = self.cfg.clone();
        self.ctl
            .step_with(input(actions, obs(&cfg, o), p), |req| {
                results(&cfg, o, req, script)
            })
            .unwrap()
    }

    /// A step where every hypothesis is equally good (ties go to Continue).
    fn nominal(&mut self, o: f32, p: Option<f32>) -> DecisionRecord {
        self.step(moving(), o, p, same(Outcome::new(0.0, 0.0, 0.05)))
    }
}

/// Fig. 4 / §IV-E (simulated scenario): intermittent positive progress never beats the peak by more than
/// epsilon_p, so k reaches N_k while s never reaches N_s. Prefix wins with the paper's
/// scores J = 0.50 vs Continue 0.25 and Reset 0.33.
#[test]
fn fig4_intermittent_progress_triggers_by_k_and_prefix_wins() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    // (o_{i+1}, p_i) for chunks 0..=4.
    let steps = [
        (0.2, 0.3),
        (0.3, 0.2),
        (0.6, -0.2), // the failure: the scene jumps away
        (0.35, 0.1), // intermittent positive progress
        (0.25, -0.1),
    ];
    let expect_p = [0.3, 0.44, 0.352, 0.4168, 0.37512];
    let expect_sk = [(0, 0), (0, 0), (1, 1), (0, 2), (1, 3)];
    let mut last = None;
    for (i, &(o, p)) in steps.iter().enumerate() {
        let script = |r: &Revision| match r {
            // J = 0.375 - 2 * 0.0625 = 0.25.
            Revision::Continue => Outcome::new(0.375, 0.25, 0.05),
            // J = 0.5 - 0 = 0.50.
            Revision::Prefix { .. } => Outcome::new(0.5, 0.0, 0.05),
            // J = 0.36125 - 2 * 0.015625 = 0.33.
            Revision::Reset => Outcome::new(0.36125, 0.125, 0.05),
        };
        let rec = d.step(moving(), o, Some(p), script);
        assert_eq!(rec.step, i as u64 + 1);
        close(rec.accumulated_progress, expect_p[i]);
        assert_eq!(
            (rec.stagnation_steps, rec.peak_stall_steps),
            expect_sk[i],
            "step {}",
            rec.step
        );
        assert!(rec.stagnation_steps < 2, "s never reaches N_s");
        close(
            rec.peak_progress,
            expect_p[..=i].iter().cloned().fold(0.0, f64::max),
        );
        if i < 4 {
            assert!(!rec.triggered && !rec.stagnant, "step {}", rec.step);
            assert_eq!(rec.choice, Revision::Continue);
            assert_eq!(rec.choice_basis, ChoiceBasis::Nominal);
        }
        last = Some(rec);
    }
    let rec = last.unwrap();
    assert!(rec.triggered && rec.stagnant && rec.admissible);
    assert_eq!(rec.trigger_causes, vec![TriggerCause::PeakStall]);
    assert!(rec.skip_reasons.is_empty());

    // Anchor: beta = 3 (p_3 = 0.1), current position 5, ō = (0.35 + 0.25) / 2 = 0.3.
    let a = rec.anchor.as_ref().unwrap();
    assert_eq!(a.beta, Some(3));
    assert_eq!(a.current_position, 5);
    assert_eq!(a.reference_observations, 2);
    let st: Vec<_> = a.candidates.iter().map(|c| c.status).collect();
    assert_eq!(
        st,
        vec![
            CandidateStatus::Outranked,             // o_1 = 0.2: d = 0.01
            CandidateStatus::Chosen,                // o_2 = 0.3: d = 0
            CandidateStatus::TooDissimilar,         // o_3 = 0.6: d = 0.09 > 0.06
            CandidateStatus::Outranked,             // o_4 = 0.35: d = 0.0025
            CandidateStatus::AfterProgressBoundary, // i = 4 > beta
        ]
    );
    close(a.candidates[0].distance.unwrap(), 0.01);
    close(a.candidates[1].distance.unwrap(), 0.0);
    close(a.candidates[2].distance.unwrap(), 0.09);
    close(a.candidates[3].distance.unwrap(), 0.0025);
    assert_eq!(a.candidates[4].distance, None);
    assert_eq!(a.anchor, Some(1));

    // Verification: the paper's scores.
    let prefix = Revision::Prefix { anchor: 1 };
    assert_eq!(
        rec.hypotheses_requested,
        vec![Revision::Continue, prefix, Revision::Reset]
    );
    let v = rec.verification.as_ref().unwrap();
    assert_eq!(v.terms.progress, TermStatus::Active);
    assert_eq!(v.terms.visual, TermStatus::Active);
    assert_eq!(v.terms.motion, TermStatus::Active);
    let j: Vec<f64> = v.hypotheses.iter().map(|h| h.score).collect();
    close(j[0], 0.25);
    close(j[1], 0.50);
    close(j[2], 0.33);
    close(v.hypotheses[0].visual_discrepancy.unwrap(), 0.0625);
    close(v.hypotheses[0].motion, 0.05);
    assert_eq!(v.hypotheses[0].motion_term, Some(0.0));
    assert_eq!(rec.choice, prefix);
    assert_eq!(rec.choice_basis, ChoiceBasis::Verified);
    assert_eq!(rec.interventions_used, 1);
    assert_eq!(rec.interventions_budget, Some(5));

    // After the commit: positions 0..=1 kept, the new chunk is position 2. The cache
    // revision does not touch the progress statistics (paper defaults): s, k, P and
    // P* = max_j P_j stay what the progress history makes them.
    assert_eq!(rec.after.cache_chunks, 3);
    assert_eq!(
        (rec.after.stagnation_steps, rec.after.peak_stall_steps),
        (1, 3)
    );
    close(rec.after.accumulated_progress, 0.37512);
    close(rec.after.peak_progress, 0.44);
    assert_eq!(d.ctl.history_len(), 2);
    assert_eq!(d.ctl.cache_chunks(), Some(3));

    // The next step reports on cache position 2 (episode step 5). P = 0.37512 + 0.62488
    // * 0.2 = 0.500096 clears the kept peak 0.44 by more than epsilon_p: k restarts.
    let rec = d.nominal(0.3, Some(0.2));
    assert_eq!(rec.step, 6);
    assert_eq!(rec.cache_chunks, 3);
    close(rec.accumulated_progress, 0.500096);
    close(rec.peak_progress_before, 0.44);
    assert_eq!((rec.stagnation_steps, rec.peak_stall_steps), (0, 0));
    assert!(!rec.triggered);
    assert_eq!(d.ctl.history_len(), 3);
}

/// Slow oscillation: p alternates +0.04 / -0.06. Every other step beats epsilon_p, so s
/// never reaches N_s, yet P never clears the peak by more than epsilon_p: k triggers.
#[test]
fn slow_oscillation_is_caught_by_k_only() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    let rec = d.nominal(0.2, Some(0.5));
    assert_eq!(rec.peak_stall_steps, 0);
    let ps = [0.04, -0.06, 0.04];
    let mut recs = Vec::new();
    for p in ps {
        recs.push(d.nominal(0.2, Some(p)));
    }
    close(recs[0].accumulated_progress, 0.52);
    close(recs[1].accumulated_progress, 0.4888);
    close(recs[2].accumulated_progress, 0.509248);
    let sk: Vec<_> = recs
        .iter()
        .map(|r| (r.stagnation_steps, r.peak_stall_steps))
        .collect();
    assert_eq!(sk, vec![(0, 1), (1, 2), (0, 3)]);
    assert!(!recs[1].triggered);
    assert!(recs[2].triggered);
    assert_eq!(recs[2].trigger_causes, vec![TriggerCause::PeakStall]);

    // The same sequence with k effectively off never triggers: s alone misses it.
    let mut cfg = FareConfig::default();
    cfg.trigger.n_k = 1000;
    let mut d = Driver::new(cfg, 0.1);
    d.nominal(0.2, Some(0.5));
    for _ in 0..10 {
        for p in [0.04, -0.06] {
            assert!(!d.nominal(0.2, Some(p)).triggered);
        }
    }
}

/// Persistent stagnation during a grasp is deferred (g = 0) and recovery happens at the
/// next boundary once the state is admissible.
#[test]
fn admissibility_defers_then_triggers() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    d.nominal(0.2, Some(0.5));
    let r = d.nominal(0.2, Some(0.0));
    assert!(!r.stagnant);
    // s = 2: stagnant, but the executed chunk closes the gripper while moving.
    let r = d.step(
        grasping(),
        0.2,
        Some(0.0),
        same(Outcome::new(0.0, 0.0, 0.05)),
    );
    assert!(r.stagnant && !r.admissible && !r.triggered);
    assert_eq!(r.trigger_causes, vec![TriggerCause::Stagnation]);
    assert_eq!(
        r.skip_reasons,
        vec![SkipReason::Inadmissible {
            arms: vec!["left".into()]
        }]
    );
    let left = &r.arms[0];
    close(left.displacement, 0.05);
    close(left.gripper_variation, 1.0);
    assert_eq!(r.arms[1].displacement, 0.0);
    assert_eq!(r.choice, Revision::Continue);
    assert_eq!(r.interventions_used, 0);
    assert_eq!(r.after.stagnation_steps, 2, "deferral keeps the counters");
    // Next boundary: admissible (gripper steady), still stagnant: recover.
    let r = d.nominal(0.2, Some(0.0));
    assert!(r.admissible && r.triggered);
    assert_eq!(
        r.trigger_causes,
        vec![TriggerCause::Stagnation, TriggerCause::PeakStall]
    );
    assert_eq!(r.interventions_used, 1);
    // Gripper change without arm motion is admissible too.
    let mut d = Driver::new(FareConfig::default(), 0.1);
    d.nominal(0.2, Some(0.0));
    let r = d.step(
        chunk(0.0, 1.0, 0.0),
        0.2,
        Some(0.0),
        same(Outcome::new(0.0, 0.0, 0.05)),
    );
    assert!(r.admissible && r.triggered);
}

/// No progress above epsilon_p ever: beta does not exist, so there is no Prefix.
#[test]
fn no_anchor_path() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    d.nominal(0.2, Some(0.0));
    let cfg = d.cfg.clone();
    let plan = d
        .ctl
        .begin_step(input(moving(), obs(&cfg, 0.2), Some(0.01)))
        .unwrap();
    assert_eq!(
        plan.action,
        PlanAction::Verify(vec![Revision::Continue, Revision::Reset])
    );
    d.ctl
        .submit_hypotheses(results(
            &cfg,
            0.2,
            &[Revision::Continue, Revision::Reset],
            |r| match r {
                Revision::Reset => Outcome::new(0.4, 0.0, 0.05),
                _ => Outcome::new(0.1, 0.0, 0.05),
            },
        ))
        .unwrap();
    let r = d.ctl.commit().unwrap();
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, None);
    assert_eq!(a.anchor, None);
    assert!(a
        .candidates
        .iter()
        .all(|c| c.status == CandidateStatus::NoProgressBoundary));
    assert_eq!(r.choice, Revision::Reset);
    // Reset: history emptied, the new chunk is position 0; P kept by default.
    assert_eq!(r.after.cache_chunks, 1);
    assert_eq!(d.ctl.history_len(), 0);
    let r = d.nominal(0.2, Some(0.5));
    assert_eq!(r.cache_chunks, 1);
    assert_eq!(d.ctl.history_len(), 1);
}

/// Progress only in the last chunk: beta = t - 1 is too recent for r_min = 2.
#[test]
fn anchor_too_recent_gives_no_prefix_and_r_min_boundary() {
    // p: 0.0 then 0.5 at chunk 1, then stall. At step 4: beta = 1, 4 - 1 = 3 >= 2.
    // At step 3 (s = 1 only) nothing triggers; make it trigger with N_s = 1.
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut d = Driver::new(cfg.clone(), 0.1);
    d.nominal(0.2, Some(0.5)); // step 1: chunk 0 p = 0.5
    let r = d.nominal(0.2, Some(0.0)); // step 2: s = 1 -> trigger; beta = 0, 2 - 0 = 2 >= r_min
    assert!(r.triggered);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, Some(0));
    assert_eq!(a.anchor, Some(0), "distance exactly r_min is allowed");
    assert_eq!(
        a.candidates[1].status,
        CandidateStatus::AfterProgressBoundary
    );

    // r_min = 3: the same situation has no admissible anchor.
    cfg.anchor.r_min = 3;
    let mut d = Driver::new(cfg, 0.1);
    d.nominal(0.2, Some(0.5));
    let r = d.nominal(0.2, Some(0.0));
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.anchor, None);
    assert_eq!(a.candidates[0].status, CandidateStatus::TooRecent);
    assert_eq!(
        r.hypotheses_requested,
        vec![Revision::Continue, Revision::Reset]
    );
}

/// tau_v is inclusive: d = tau_v keeps the candidate, d just above drops it.
#[test]
fn tau_v_boundary_in_the_controller() {
    let run = |tau_v: f64| {
        let mut cfg = FareConfig::default();
        cfg.trigger.n_s = 1;
        cfg.anchor.tau_v = tau_v;
        cfg.anchor.reference_observations = 1;
        let mut d = Driver::new(cfg, 0.0);
        d.nominal(0.25, Some(0.5)); // o_1 = 0.25
        d.nominal(0.5, Some(0.0)) // o_2 = 0.5: d_0 = 0.0625 exactly
    };
    let r = run(0.0625);
    assert_eq!(r.anchor.as_ref().unwrap().anchor, Some(0));
    assert_eq!(
        r.anchor.as_ref().unwrap().candidates[0].distance,
        Some(0.0625)
    );
    let r = run(0.0624);
    assert_eq!(r.anchor.as_ref().unwrap().anchor, None);
    assert_eq!(
        r.anchor.as_ref().unwrap().candidates[0].status,
        CandidateStatus::TooDissimilar
    );
}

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

/// At most five interventions per episode. With the paper's definitions (`s_t`, `k_t` and
/// `P*_t` are functions of the progress history, untouched by a recovery) a persistent
/// stall fires at every step from `N_s` on: steps 2, 3, 4, 5, 6. The named alternative
/// (counters and peak reset after each recovery) fires every `N_s` steps: 2, 4, 6, 8, 10.
#[test]
fn budget_of_five() {
    let stall = |cfg: FareConfig| {
        let mut d = Driver::new(cfg, 0.1);
        let records: Vec<DecisionRecord> = (0..14).map(|_| d.nominal(0.2, Some(0.0))).collect();
        (d, records)
    };
    let triggered = |records: &[DecisionRecord]| -> Vec<u64> {
        records
            .iter()
            .filter(|r| r.triggered)
            .map(|r| r.step)
            .collect()
    };

    let (mut d, records) = stall(FareConfig::default());
    assert_eq!(triggered(&records), vec![2, 3, 4, 5, 6]);
    for r in &records {
        // s_t counts every stalled step of the episode, recoveries or not.
        assert_eq!(r.stagnation_steps as u64, r.step, "step {}", r.step);
        assert_eq!(r.after.stagnation_steps as u64, r.step, "step {}", r.step);
        assert!(r.interventions_used <= 5);
        if r.step > 6 {
            assert!(r.stagnant && !r.triggered);
            assert_eq!(
                r.skip_reasons,
                vec![SkipReason::BudgetSpent { used: 5, budget: 5 }],
                "step {}",
                r.step
            );
        }
    }
    assert_eq!(d.ctl.interventions_used(), 5);
    // A new episode restores the budget.
    let cfg = d.cfg.clone();
    d.ctl.start_episode(obs(&cfg, 0.1)).unwrap();
    assert_eq!(d.ctl.interventions_used(), 0);

    let mut cfg = FareConfig::default();
    cfg.after_recovery.counters = CounterPolicy::Reset;
    cfg.after_recovery.peak = PeakPolicy::ResetToCurrent;
    let (_, records) = stall(cfg);
    assert_eq!(triggered(&records), vec![2, 4, 6, 8, 10]);
    assert_eq!(
        (
            records[1].after.stagnation_steps,
            records[2].stagnation_steps
        ),
        (0, 1)
    );
}

/// A cool-down blocks the configured number of decision steps after a recovery.
#[test]
fn cooldown_blocks_steps_after_recovery() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    cfg.trigger.cooldown_steps = 2;
    let mut d = Driver::new(cfg, 0.1);
    assert!(d.nominal(0.2, Some(0.0)).triggered);
    let r = d.nominal(0.2, Some(0.0));
    assert_eq!(r.skip_reasons, vec![SkipReason::CoolDown { remaining: 2 }]);
    let r = d.nominal(0.2, Some(0.0));
    assert_eq!(r.skip_reasons, vec![SkipReason::CoolDown { remaining: 1 }]);
    assert!(d.nominal(0.2, Some(0.0)).triggered);
}

/// Missing progress holds the counters and gives a skip reason.
#[test]
fn missing_progress_holds_state() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    d.nominal(0.2, Some(0.5));
    let before = d.nominal(0.2, Some(0.0));
    let r = d.nominal(0.2, None);
    assert_eq!(r.progress, None);
    assert_eq!(r.skip_reasons, vec![SkipReason::NoValidProgress]);
    assert!(!r.triggered && !r.stagnant);
    assert_eq!(r.accumulated_progress, before.accumulated_progress);
    assert_eq!(r.stagnation_steps, before.stagnation_steps);
    assert_eq!(r.peak_stall_steps, before.peak_stall_steps);
    // The next valid stall triggers (s = 2).
    let r = d.nominal(0.2, Some(0.0));
    assert_eq!(r.stagnation_steps, 2);
    assert!(r.triggered);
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
        _ => Outcome::new(0.0, 0.0, 0.05),
    };
    let reset_wins = |q: &Revision| match q {
        Revision::Reset => Outcome::new(0.9, 0.0, 0.05),
        _ => Outcome::new(0.0, 0.0, 0.05),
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

/// The history keeps at most `history_capacity` chunks; older ones cannot be anchors.
#[test]
fn history_is_bounded() {
    let mut cfg = small_config();
    cfg.observation.history_capacity = 4;
    cfg.trigger.n_k = 1000; // only the final stall may trigger
    let mut d = Driver::new(cfg, 0.1);
    let first = d.ctl.memory_bytes();
    for i in 0..20 {
        d.nominal(0.2, Some(if i % 2 == 0 { 0.5 } else { 0.1 }));
        assert!(d.ctl.history_len() <= 4);
    }
    assert_eq!(d.ctl.history_len(), 4);
    // 4 history observations + 2 recent ones of 2 * (4x3x3) + (4x3x3) floats.
    let per_obs = 3 * 4 * 3 * 3 * std::mem::size_of::<f32>();
    assert_eq!(d.ctl.memory_bytes(), 6 * per_obs);
    assert!(first < d.ctl.memory_bytes());
    // A trigger now only lists retained chunks as candidates.
    let r = d.nominal(0.2, Some(0.0));
    let r = if r.triggered {
        r
    } else {
        d.nominal(0.2, Some(0.0))
    };
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.candidates.len(), 4);
    assert!(a
        .candidates
        .iter()
        .all(|c| c.position >= a.current_position - 4));
}

/// Views: d_i is the maximum over views, so one mismatching camera drops a candidate.
#[test]
fn anchor_distance_is_max_over_views() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    cfg.anchor.reference_observations = 1;
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    ctl.start_episode(obs(&cfg, 0.5)).unwrap();
    let s = |c: &mut Controller, o, p| {
        c.step_with(input(moving(), o, Some(p)), |req| {
            results(&cfg, 0.5, req, same(Outcome::new(0.0, 0.0, 0.05)))
        })
        .unwrap()
    };
    // o_1: wrist camera far off (d = 0.3^2 = 0.09), others equal to the later reference.
    s(&mut ctl, obs_per_view(&cfg, &[0.5, 0.5, 0.8]), 0.5);
    // o_2: all views match within 0.1 (d = 0.01).
    s(&mut ctl, obs_per_view(&cfg, &[0.6, 0.5, 0.5]), 0.5);
    let r = s(&mut ctl, obs(&cfg, 0.5), 0.0);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, Some(1));
    assert_eq!(a.candidates[0].status, CandidateStatus::TooDissimilar);
    close(a.candidates[0].distance.unwrap(), 0.09);
    assert_eq!(a.candidates[1].status, CandidateStatus::Chosen);
    close(a.candidates[1].distance.unwrap(), 0.01);
    assert_eq!(
        a.candidates[2].status,
        CandidateStatus::AfterProgressBoundary
    );
    assert_eq!(a.anchor, Some(1));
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

/// The default working resolution end to end: `d_i` and `e_q` are means over the
/// pixels of each view at its configured size (cam_high 80x64, wrists 40x32), and the
/// maximum over views. A patch of 8x8 pixels weighs 4x more in a wrist view than in the
/// top view, so a wrong size, a mean over the wrong count or a sum instead of a maximum
/// over views gives another number.
#[test]
fn default_working_resolution_end_to_end() {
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
    let PlanAction::Verify(req) = plan.action else {
        panic!("expected verification, got {:?}", plan.action)
    };
    assert_eq!(
        req,
        vec![
            Revision::Continue,
            Revision::Prefix { anchor: 0 },
            Revision::Reset
        ]
    );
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

/// `beta_t = t - 1`: the latest chunk made progress (`p > epsilon_p`) yet `P` stays within
/// `epsilon_p` of the peak, so `k` triggers. The boundary is the last chunk, which is too
/// recent for `r_min = 2`; the anchor comes from the older chunks.
#[test]
fn beta_is_the_last_chunk_when_it_progressed() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    // p_0 = 0.9: P = 0.9. Then p = 0.05 (> eps) three times: P = 0.905, 0.90975, 0.914263,
    // each within eps of the peak: k = 1, 2, 3, s = 0.
    let steps = [(0.25, 0.9), (0.5, 0.05), (0.625, 0.05), (0.625, 0.05)];
    let mut last = None;
    for (o, p) in steps {
        last = Some(d.nominal(o, Some(p)));
    }
    let r = last.unwrap();
    assert_eq!(r.step, 4);
    assert!(r.triggered);
    assert_eq!(r.trigger_causes, vec![TriggerCause::PeakStall]);
    assert_eq!((r.stagnation_steps, r.peak_stall_steps), (0, 3));
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.current_position, 4);
    assert_eq!(a.beta, Some(3), "beta_t = t - 1");
    // ō = (0.625 + 0.625) / 2; d = 0.140625, 0.015625, 0, (too recent).
    let st: Vec<_> = a.candidates.iter().map(|c| c.status).collect();
    assert_eq!(
        st,
        vec![
            CandidateStatus::TooDissimilar,
            CandidateStatus::Outranked,
            CandidateStatus::Chosen,
            CandidateStatus::TooRecent,
        ]
    );
    close(a.candidates[0].distance.unwrap(), 0.140625);
    close(a.candidates[1].distance.unwrap(), 0.015625);
    assert_eq!(a.candidates[2].distance, Some(0.0));
    assert_eq!(a.candidates[3].distance, None);
    assert_eq!(a.anchor, Some(2));
}

/// After a committed Prefix the anchor search runs over cache positions: the kept prefix
/// `0..=i*` and the chunks generated since, whose positions restart at `i* + 1`; the
/// discarded suffix is gone, and `r_min` counts retained chunks.
#[test]
fn anchor_search_after_a_committed_prefix() {
    let mut d = Driver::new(FareConfig::default(), 0.5);
    let prefix_wins = |q: &Revision| match q {
        Revision::Prefix { .. } => Outcome::new(0.9, 0.0, 0.05),
        _ => Outcome::new(0.0, 0.0, 0.05),
    };
    // (o_{i+1}, p_i) for chunks 0..=2: progress, progress, stall.
    d.nominal(0.5, Some(0.5));
    d.nominal(0.625, Some(0.5));
    d.nominal(0.75, Some(0.0));
    // Step 4: s = 2. ō = (0.75 + 0.625) / 2 = 0.6875: d_0 = 0.03515625, d_1 = 0.00390625.
    let r = d.step(moving(), 0.625, Some(0.0), prefix_wins);
    assert!(r.triggered);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(
        (a.beta, a.anchor, a.current_position),
        (Some(1), Some(1), 4)
    );
    assert_eq!(r.choice, Revision::Prefix { anchor: 1 });
    assert_eq!(r.after.cache_chunks, 3);
    assert_eq!(d.ctl.history_len(), 2);

    // Step 5: the chunk generated at step 4 is cache position 2; s = 3 triggers again.
    let r = d.step(moving(), 0.625, Some(0.0), prefix_wins);
    assert!(r.triggered);
    assert_eq!(r.cache_chunks, 3);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.current_position, 3);
    let seen: Vec<(usize, u64)> = a.candidates.iter().map(|c| (c.position, c.step)).collect();
    assert_eq!(
        seen,
        vec![(0, 0), (1, 1), (2, 4)],
        "positions 2 and 3 of steps 2, 3 are gone"
    );
    assert_eq!(a.beta, Some(1));
    // ō = (0.625 + 0.625) / 2: d_0 = 0.015625, d_1 = 0 (3 - 1 = 2 >= r_min in positions).
    let st: Vec<_> = a.candidates.iter().map(|c| c.status).collect();
    assert_eq!(
        st,
        vec![
            CandidateStatus::Outranked,
            CandidateStatus::Chosen,
            CandidateStatus::AfterProgressBoundary,
        ]
    );
    close(a.candidates[0].distance.unwrap(), 0.015625);
    assert_eq!(a.anchor, Some(1));
    assert_eq!(r.after.cache_chunks, 3);

    // Progress in the chunk after the revision moves beta onto its new position.
    let r = d.nominal(0.625, Some(0.5)); // step 6: position 2 (step 5) progressed
    assert!(!r.triggered);
    d.nominal(0.625, Some(0.0));
    let r = d.step(moving(), 0.625, Some(0.0), prefix_wins); // step 8: s = 2
    assert!(r.triggered);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.current_position, 5);
    assert_eq!(a.beta, Some(2));
    assert_eq!(a.anchor, Some(2), "equal distances: the more recent");
}

/// The server moves a controller into its session task and traces plans.
#[test]
fn controller_is_send_sync_and_plans_serialize() {
    fn assert_send_sync<T: Send + Sync + 'static>() {}
    assert_send_sync::<Controller>();
    let plan = PlanAction::Verify(vec![Revision::Continue, Revision::Prefix { anchor: 2 }]);
    assert_eq!(
        serde_json::to_value(&plan).unwrap(),
        serde_json::json!({
            "action": "verify",
            "revisions": [{"kind": "continue"}, {"kind": "prefix", "anchor": 2}]
        })
    );
    let commit = PlanAction::Commit(Revision::Reset);
    let back: PlanAction = serde_json::from_str(&serde_json::to_string(&commit).unwrap()).unwrap();
    assert_eq!(back, commit);
}
