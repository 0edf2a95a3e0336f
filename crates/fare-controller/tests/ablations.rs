//! Every ablation row of Tables III-V, each showing the behaviour the paper describes.
//!
//! Common episode: o = 0.2 throughout, chunks 0 and 1 make progress (p = 0.5), then the
//! robot stalls (p = 0). With N_s = 2 the full method triggers at decision step 4 with
//! beta = 1 and anchor i* = 1 (all distances 0, ties to the more recent).

mod common;

use common::*;
use fare_controller::{
    Ablation, ChoiceBasis, Controller, DecisionRecord, FareConfig, PlanAction, Revision,
    SkipReason, StepPlan, TermStatus, TriggerCause,
};

const O: f32 = 0.2;
const PREFIX: Revision = Revision::Prefix { anchor: 1 };

fn controller(cfg: &FareConfig) -> Controller {
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    ctl.start_episode(obs(cfg, O)).unwrap();
    ctl
}

fn run_step(
    ctl: &mut Controller,
    cfg: &FareConfig,
    p: Option<f32>,
    script: impl Fn(&Revision) -> Outcome,
) -> DecisionRecord {
    ctl.step_with(input(moving(), obs(cfg, O), p), |req| {
        results(cfg, O, req, script)
    })
    .unwrap()
}

/// Steps 1-3 of the common episode (nominal under the trigger), then opens step 4.
fn plan_at_stall(cfg: &FareConfig) -> (Controller, StepPlan) {
    let mut ctl = controller(cfg);
    for p in [0.5, 0.5, 0.0] {
        let r = run_step(&mut ctl, cfg, Some(p), same(Outcome::new(0.0, 0.0, 0.05)));
        if cfg.trigger.enabled {
            assert!(!r.triggered, "step {}", r.step);
        }
    }
    let plan = ctl
        .begin_step(input(moving(), obs(cfg, O), Some(0.0)))
        .unwrap();
    assert_eq!(plan.step, 4);
    (ctl, plan)
}

fn config(a: Ablation) -> FareConfig {
    FareConfig::default().with_ablation(a)
}

#[test]
fn full_method_verifies_all_three() {
    let cfg = config(Ablation::Full);
    let (_, plan) = plan_at_stall(&cfg);
    assert_eq!(
        plan.action,
        PlanAction::Verify(vec![Revision::Continue, PREFIX, Revision::Reset])
    );
}

/// Table III (i): hypotheses are generated and verified at every decision step,
/// regardless of progress, admissibility, or the budget.
#[test]
fn no_trigger_recovers_at_every_step() {
    let cfg = config(Ablation::NoTrigger);
    let mut ctl = controller(&cfg);
    let mut records = Vec::new();
    for i in 0..8 {
        let p = match i {
            2 => None,      // missing progress does not stop it
            _ => Some(0.5), // steady progress does not stop it either
        };
        let actions = if i == 3 { grasping() } else { moving() };
        let plan = ctl.begin_step(input(actions, obs(&cfg, O), p)).unwrap();
        let PlanAction::Verify(req) = &plan.action else {
            panic!(
                "step {}: expected verification, got {:?}",
                plan.step, plan.action
            )
        };
        ctl.submit_hypotheses(results(&cfg, O, req, same(Outcome::new(0.1, 0.0, 0.05))))
            .unwrap();
        records.push(ctl.commit().unwrap());
    }
    for r in &records {
        assert!(r.triggered, "step {}", r.step);
        assert_eq!(r.trigger_causes, vec![TriggerCause::EveryStep]);
        assert!(r.skip_reasons.is_empty());
        assert_eq!(r.interventions_budget, None);
        assert_eq!(r.choice_basis, ChoiceBasis::Verified);
    }
    assert!(!records[3].admissible, "recorded, but not gating");
    // Step 1 has no anchor yet (chunk 0 is one chunk back); later steps do.
    assert_eq!(
        records[0].hypotheses_requested,
        vec![Revision::Continue, Revision::Reset]
    );
    assert!(records[2]
        .hypotheses_requested
        .iter()
        .any(|r| matches!(r, Revision::Prefix { .. })));
    assert_eq!(
        records[7].interventions_used, 8,
        "more than the budget of 5"
    );

    // With the budget made binding, it stops after five.
    let mut cfg = cfg;
    cfg.trigger.budget_without_trigger = true;
    let mut ctl = controller(&cfg);
    let mut used = Vec::new();
    for _ in 0..8 {
        let r = run_step(
            &mut ctl,
            &cfg,
            Some(0.5),
            same(Outcome::new(0.1, 0.0, 0.05)),
        );
        used.push((r.triggered, r.interventions_used));
        if !r.triggered {
            assert_eq!(
                r.skip_reasons,
                vec![SkipReason::BudgetSpent { used: 5, budget: 5 }]
            );
        }
    }
    assert_eq!(used.iter().filter(|(t, _)| *t).count(), 5);
}

/// Table III (ii): the reconstructed-prefix hypothesis is removed; only Continue and Reset.
#[test]
fn no_prefix_keeps_continue_and_reset() {
    let cfg = config(Ablation::NoPrefix);
    let (mut ctl, plan) = plan_at_stall(&cfg);
    assert_eq!(
        plan.action,
        PlanAction::Verify(vec![Revision::Continue, Revision::Reset])
    );
    ctl.submit_hypotheses(results(
        &cfg,
        O,
        &[Revision::Continue, Revision::Reset],
        same(Outcome::new(0.1, 0.0, 0.05)),
    ))
    .unwrap();
    let r = ctl.commit().unwrap();
    assert!(r.anchor.is_none(), "no retrieval without Prefix");
}

/// Table III (iii): commit the recovered prefix when an anchor exists, else a full reset,
/// without generating or scoring anything.
#[test]
fn no_verification_commits_prefix_else_reset() {
    let cfg = config(Ablation::NoVerification);
    let (mut ctl, plan) = plan_at_stall(&cfg);
    assert_eq!(plan.action, PlanAction::Commit(PREFIX));
    let r = ctl.commit().unwrap();
    assert_eq!(r.choice, PREFIX);
    assert_eq!(r.choice_basis, ChoiceBasis::Unverified);
    assert!(r.hypotheses_requested.is_empty() && r.verification.is_none());
    assert_eq!(r.interventions_used, 1);
    assert_eq!(r.after.cache_chunks, 3);

    // Without an anchor (no progress ever): Reset.
    let mut ctl = controller(&cfg);
    run_step(
        &mut ctl,
        &cfg,
        Some(0.0),
        same(Outcome::new(0.0, 0.0, 0.05)),
    );
    let plan = ctl
        .begin_step(input(moving(), obs(&cfg, O), Some(0.0)))
        .unwrap();
    assert_eq!(plan.action, PlanAction::Commit(Revision::Reset));
    // Submitting hypotheses is a protocol error here.
    assert!(ctl.submit_hypotheses(vec![]).is_err());
    let r = ctl.commit().unwrap();
    assert_eq!(r.choice, Revision::Reset);
    assert_eq!(r.after.cache_chunks, 1);
}

/// Table IV row 1: {Continue} only. Verification of a single hypothesis is its commit,
/// so nothing is generated and execution equals the base policy.
#[test]
fn hypotheses_continue_only() {
    let cfg = config(Ablation::HypothesesC);
    let (mut ctl, plan) = plan_at_stall(&cfg);
    assert_eq!(plan.action, PlanAction::Commit(Revision::Continue));
    let r = ctl.commit().unwrap();
    assert!(r.triggered);
    assert_eq!(r.choice_basis, ChoiceBasis::OnlyCandidate);
    assert_eq!(r.after.cache_chunks, 5, "history untouched");
}

/// Table IV rows 2-4.
#[test]
fn hypothesis_subsets() {
    let cases = [
        (Ablation::HypothesesCP, vec![Revision::Continue, PREFIX]),
        (
            Ablation::HypothesesCR,
            vec![Revision::Continue, Revision::Reset],
        ),
        (
            Ablation::HypothesesCPR,
            vec![Revision::Continue, PREFIX, Revision::Reset],
        ),
    ];
    for (a, expected) in cases {
        let (_, plan) = plan_at_stall(&config(a));
        assert_eq!(plan.action, PlanAction::Verify(expected), "{a:?}");
    }
    // {C, P} without an anchor leaves only Continue.
    let cfg = config(Ablation::HypothesesCP);
    let mut ctl = controller(&cfg);
    run_step(
        &mut ctl,
        &cfg,
        Some(0.0),
        same(Outcome::new(0.0, 0.0, 0.05)),
    );
    let plan = ctl
        .begin_step(input(moving(), obs(&cfg, O), Some(0.0)))
        .unwrap();
    assert_eq!(plan.action, PlanAction::Commit(Revision::Continue));
}

/// Table V: each score-term subset changes which hypothesis wins.
///
/// Continue: p̂ 0.5, e 0.0625 (visual -0.125), moving.
/// Prefix:   p̂ 0.45, e 0, static (motion -0.1).
/// Reset:    p̂ 0.4, e 0, moving.
/// P: C 0.5 > P 0.45 > R 0.4            -> Continue
/// P+V: P 0.45 > R 0.4 > C 0.375        -> Prefix
/// P+M: C 0.5 > R 0.4 > P 0.35          -> Continue
/// P+V+M: R 0.4 > C 0.375 > P 0.35      -> Reset
#[test]
fn score_term_subsets() {
    let script = |q: &Revision| match q {
        Revision::Continue => Outcome::new(0.5, 0.25, 0.05),
        Revision::Prefix { .. } => Outcome::new(0.45, 0.0, 0.0),
        Revision::Reset => Outcome::new(0.4, 0.0, 0.05),
    };
    let cases = [
        (
            Ablation::TermsP,
            Revision::Continue,
            [
                TermStatus::Active,
                TermStatus::Disabled,
                TermStatus::Disabled,
            ],
            [0.5, 0.45, 0.4],
        ),
        (
            Ablation::TermsPV,
            PREFIX,
            [TermStatus::Active, TermStatus::Active, TermStatus::Disabled],
            [0.375, 0.45, 0.4],
        ),
        (
            Ablation::TermsPM,
            Revision::Continue,
            [TermStatus::Active, TermStatus::Disabled, TermStatus::Active],
            [0.5, 0.35, 0.4],
        ),
        (
            Ablation::TermsPVM,
            Revision::Reset,
            [TermStatus::Active, TermStatus::Active, TermStatus::Active],
            [0.375, 0.35, 0.4],
        ),
    ];
    for (a, choice, terms, j) in cases {
        let cfg = config(a);
        let (mut ctl, plan) = plan_at_stall(&cfg);
        let PlanAction::Verify(req) = plan.action else {
            panic!("{a:?}: expected verification")
        };
        let verdict = ctl
            .submit_hypotheses(results(&cfg, O, &req, script))
            .unwrap();
        assert_eq!(verdict.choice, choice, "{a:?}");
        let t = verdict.verification.terms;
        assert_eq!([t.progress, t.visual, t.motion], terms, "{a:?}");
        for (h, expected) in verdict.verification.hypotheses.iter().zip(j) {
            assert!((h.score - expected).abs() < 1e-6, "{a:?} {h:?}");
            assert_eq!(h.visual_term.is_some(), t.visual == TermStatus::Active);
            assert_eq!(h.motion_term.is_some(), t.motion == TermStatus::Active);
        }
        let r = ctl.commit().unwrap();
        assert_eq!(r.choice, choice);
    }
}

/// Every row builds a working controller and differs from the full method exactly where
/// its table says.
#[test]
fn every_row_runs_an_episode() {
    for a in Ablation::ALL {
        let cfg = config(a);
        let mut ctl = controller(&cfg);
        let mut triggered = 0;
        for i in 0..12 {
            let p = if i < 2 { 0.5 } else { 0.0 };
            let r = run_step(&mut ctl, &cfg, Some(p), same(Outcome::new(0.1, 0.0, 0.05)));
            triggered += u32::from(r.triggered);
        }
        if a == Ablation::NoTrigger {
            assert_eq!(triggered, 12, "{a:?}");
        } else {
            assert!((1..=5).contains(&triggered), "{a:?}: {triggered}");
        }
    }
}
