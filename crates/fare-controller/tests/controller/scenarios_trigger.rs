//! Episode-level scenarios driven by scripted fakes, on when recovery runs: the paper's
//! Fig. 4 situation, slow oscillation, admissibility deferral, the budget, the cool-down
//! and missing progress.

use crate::common::*;
use fare_controller::{
    CandidateStatus, ChoiceBasis, CounterPolicy, DecisionRecord, FareConfig, PeakPolicy, Revision,
    SkipReason, TermStatus, TriggerCause,
};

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
    assert_eq!(
        a.statuses(),
        [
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
    let r = d.step(grasping(), 0.2, Some(0.0), same(NEUTRAL));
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
    let r = d.step(chunk(0.0, 1.0, 0.0), 0.2, Some(0.0), same(NEUTRAL));
    assert!(r.admissible && r.triggered);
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
