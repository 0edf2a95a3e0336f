//! Every ablation row of Tables III-V, each showing the behaviour the paper describes.
//!
//! Common episode: o = 0.2 throughout, chunks 0 and 1 make progress (p = 0.5), then the
//! robot stalls (p = 0). With N_s = 2 the full method triggers at decision step 4 with
//! beta = 1 and anchor i* = 1 (all distances 0, ties to the more recent).

use crate::common::*;
use fare_controller::{
    Ablation, ChoiceBasis, Controller, FareConfig, Plan, Revision, SkipReason, StepPlan,
    TermStatus, TriggerCause,
};

const O: f32 = 0.2;
const PREFIX: Revision = Revision::Prefix { anchor: 1 };

/// Steps 1-3 of the common episode (nominal under the trigger), then opens step 4.
fn plan_at_stall(cfg: &FareConfig) -> (Controller, StepPlan) {
    let mut ctl = started_at(cfg, O);
    for p in [0.5, 0.5, 0.0] {
        let r = scripted_step(&mut ctl, cfg, moving(), O, Some(p), same(NEUTRAL));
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
        Plan::Verify(vec![Revision::Continue, PREFIX, Revision::Reset])
    );
}

/// Table III (i): hypotheses are generated and verified at every decision step,
/// regardless of progress, admissibility, or the budget.
#[test]
fn no_trigger_recovers_at_every_step() {
    let cfg = config(Ablation::NoTrigger);
    let mut ctl = started_at(&cfg, O);
    let mut records = Vec::new();
    for i in 0..8 {
        let p = match i {
            2 => None,      // missing progress does not stop it
            _ => Some(0.5), // steady progress does not stop it either
        };
        let actions = if i == 3 { grasping() } else { moving() };
        let plan = ctl.begin_step(input(actions, obs(&cfg, O), p)).unwrap();
        let Plan::Verify(req) = &plan.action else {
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
    let mut ctl = started_at(&cfg, O);
    let mut used = Vec::new();
    for _ in 0..8 {
        let r = scripted_step(
            &mut ctl,
            &cfg,
            moving(),
            O,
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
        Plan::Verify(vec![Revision::Continue, Revision::Reset])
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
    assert_eq!(plan.action, Plan::Commit(PREFIX));
    let r = ctl.commit().unwrap();
    assert_eq!(r.choice, PREFIX);
    assert_eq!(r.choice_basis, ChoiceBasis::Unverified);
    assert!(r.hypotheses_requested.is_empty() && r.verification.is_none());
    assert_eq!(r.interventions_used, 1);
    assert_eq!(r.after.cache_chunks, 3);

    // Without an anchor (no progress ever): Reset.
    let mut ctl = started_at(&cfg, O);
    scripted_step(&mut ctl, &cfg, moving(), O, Some(0.0), same(NEUTRAL));
    let plan = ctl
        .begin_step(input(moving(), obs(&cfg, O), Some(0.0)))
        .unwrap();
    assert_eq!(plan.action, Plan::Commit(Revision::Reset));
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
    assert_eq!(plan.action, Plan::Commit(Revision::Continue));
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
        assert_eq!(plan.action, Plan::Verify(expected), "{a:?}");
    }
    // {C, P} without an anchor leaves only Continue.
    let cfg = config(Ablation::HypothesesCP);
    let mut ctl = started_at(&cfg, O);
    scripted_step(&mut ctl, &cfg, moving(), O, Some(0.0), same(NEUTRAL));
    let plan = ctl
        .begin_step(input(moving(), obs(&cfg, O), Some(0.0)))
        .unwrap();
    assert_eq!(plan.action, Plan::Commit(Revision::Continue));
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
        let Plan::Verify(req) = plan.action else {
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

/// What a row must generate and score at a recovery step.
#[derive(Debug)]
struct Expected {
    /// Steps at which recovery runs.
    triggered: Vec<u64>,
    /// Hypotheses generated at the first recovery step and at the later ones.
    first: Vec<Revision>,
    later: Vec<Revision>,
    /// How the choice is made at a recovery step.
    basis: ChoiceBasis,
    /// Progress, visual, motion term statuses (None: nothing is scored).
    terms: Option<[TermStatus; 3]>,
}

/// Every row on one episode (p = 0.5 for chunks 0 and 1, then a stall; all hypotheses
/// equally good, so Continue wins where scores decide): which steps recover, which
/// hypotheses each recovery generates, how the choice is made and which score terms enter
/// J, for every recovery step.
#[test]
fn every_row_runs_an_episode() {
    use TermStatus::{Active as A, Disabled as D};
    const C: Revision = Revision::Continue;
    const R: Revision = Revision::Reset;
    let stall: Vec<u64> = vec![4, 5, 6, 7, 8]; // s = 2 at step 4, then every step (budget 5)
    let row = |triggered: &[u64], first: &[Revision], later: &[Revision], basis, terms| Expected {
        triggered: triggered.to_vec(),
        first: first.to_vec(),
        later: later.to_vec(),
        basis,
        terms,
    };
    let all = Some([A, A, A]);
    let v = ChoiceBasis::Verified;
    for a in Ablation::ALL {
        let e = match a {
            Ablation::Full | Ablation::HypothesesCPR | Ablation::TermsPVM => {
                row(&stall, &[C, PREFIX, R], &[C, PREFIX, R], v, all)
            }
            // Step 1 has no anchor (chunk 0 is one chunk back), step 2's is chunk 0.
            Ablation::NoTrigger => row(
                &(1..=12).collect::<Vec<_>>(),
                &[C, R],
                &[C, PREFIX, R],
                v,
                all,
            ),
            Ablation::NoPrefix | Ablation::HypothesesCR => row(&stall, &[C, R], &[C, R], v, all),
            Ablation::NoVerification => row(&stall, &[], &[], ChoiceBasis::Unverified, None),
            Ablation::HypothesesC => row(&stall, &[], &[], ChoiceBasis::OnlyCandidate, None),
            Ablation::HypothesesCP => row(&stall, &[C, PREFIX], &[C, PREFIX], v, all),
            Ablation::TermsP => row(&stall, &[C, PREFIX, R], &[C, PREFIX, R], v, Some([A, D, D])),
            Ablation::TermsPV => row(&stall, &[C, PREFIX, R], &[C, PREFIX, R], v, Some([A, A, D])),
            Ablation::TermsPM => row(&stall, &[C, PREFIX, R], &[C, PREFIX, R], v, Some([A, D, A])),
        };
        let cfg = config(a);
        let mut ctl = started_at(&cfg, O);
        let mut triggered = Vec::new();
        for i in 0..12 {
            let p = if i < 2 { 0.5 } else { 0.0 };
            let r = scripted_step(
                &mut ctl,
                &cfg,
                moving(),
                O,
                Some(p),
                same(Outcome::new(0.1, 0.0, 0.05)),
            );
            if !r.triggered {
                assert_eq!(
                    r.choice_basis,
                    ChoiceBasis::Nominal,
                    "{a:?} step {}",
                    r.step
                );
                assert!(r.hypotheses_requested.is_empty(), "{a:?} step {}", r.step);
                continue;
            }
            let expected = if triggered.is_empty() {
                &e.first
            } else {
                &e.later
            };
            let expected = match (a, r.step) {
                (Ablation::NoTrigger, 2) => vec![C, Revision::Prefix { anchor: 0 }, R],
                _ => expected.clone(),
            };
            triggered.push(r.step);
            let at = format!("{a:?} step {}", r.step);
            assert_eq!(r.hypotheses_requested, expected, "{at}");
            assert_eq!(r.choice_basis, e.basis, "{at}");
            match (e.terms, &r.verification) {
                (None, None) => {}
                (Some([p, vis, m]), Some(v)) => {
                    assert_eq!(
                        [v.terms.progress, v.terms.visual, v.terms.motion],
                        [p, vis, m],
                        "{at}"
                    );
                    let kinds: Vec<Revision> = v.hypotheses.iter().map(|h| h.revision).collect();
                    assert_eq!(kinds, expected, "{at}: one score per generated hypothesis");
                    for h in &v.hypotheses {
                        assert_eq!(h.progress_term.is_some(), p == A, "{at}");
                        assert_eq!(h.visual_term.is_some(), vis == A, "{at}");
                        assert_eq!(h.motion_term.is_some(), m == A, "{at}");
                        let sum = h.progress_term.unwrap_or(0.0)
                            + h.visual_term.unwrap_or(0.0)
                            + h.motion_term.unwrap_or(0.0);
                        assert_eq!(h.score, sum, "{at}");
                    }
                }
                (want, got) => panic!("{at}: terms {want:?}, verification {got:?}"),
            }
            // What is committed: Continue on equal scores, Prefix unverified, Continue alone.
            let choice = match a {
                Ablation::NoVerification => PREFIX,
                _ => Revision::Continue,
            };
            assert_eq!(r.choice, choice, "{at}");
        }
        assert_eq!(triggered, e.triggered, "{a:?}");
    }
}
