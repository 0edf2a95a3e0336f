//! Property tests over random episodes and configs:
//! - Eq. 3 agrees with its product form;
//! - a rejected input never changes the state, the committed choice is the argmax, and the
//!   cache bookkeeping holds under every ablation and after-recovery policy.
//!
//! The agreement with a reference model of the trigger and of anchor retrieval is in
//! `properties_reference.rs`.

use crate::common::*;
use fare_controller::trigger::integrate_progress;
use fare_controller::{
    Ablation, ActionChunk, ChoiceBasis, CounterPolicy, DecisionRecord, FareConfig,
    HypothesisResult, PeakPolicy, Plan, PrefixProgressPolicy, ResetProgressPolicy, Revision,
    StepInput,
};
use proptest::prelude::*;

/// One random chunk boundary.
#[derive(Debug, Clone)]
struct Step {
    p: Option<f32>,
    /// Observation value per view.
    o: [f32; 3],
    dx: f32,
    gripper_closes: bool,
    /// Per hypothesis kind (C, P, R): p̂, first-frame value, predicted motion.
    outcomes: [(Option<f32>, Option<f32>, f32); 3],
    /// Index of a corruption to try before the real input (None = none).
    corrupt: Option<u8>,
}

fn progress() -> impl Strategy<Value = Option<f32>> {
    prop_oneof![
        1 => Just(None),
        2 => Just(Some(0.0)),
        1 => Just(Some(1.0)),
        1 => Just(Some(-1.0)),
        8 => (-1.0f32..=1.0).prop_map(Some),
    ]
}

fn step() -> impl Strategy<Value = Step> {
    let outcome = (
        prop::option::weighted(0.9, -1.0f32..=1.0),
        prop::option::weighted(0.9, 0.0f32..=1.0),
        0.0f32..0.03,
    );
    (
        progress(),
        [0.0f32..=1.0, 0.0f32..=1.0, 0.0f32..=1.0],
        prop_oneof![Just(0.0f32), 0.0f32..0.1],
        prop::bool::weighted(0.2),
        [outcome.clone(), outcome.clone(), outcome],
        prop::option::weighted(0.15, 0u8..8),
    )
        .prop_map(|(p, o, dx, gripper_closes, outcomes, corrupt)| Step {
            p,
            o,
            dx,
            gripper_closes,
            outcomes,
            corrupt,
        })
}

fn config() -> impl Strategy<Value = FareConfig> {
    (
        prop::sample::select(Ablation::ALL.to_vec()),
        1u32..4,
        1u32..5,
        0u32..7,
        0u32..3,
        any::<bool>(),
        any::<[bool; 4]>(),
        1usize..4,
        1usize..6,
    )
        .prop_map(
            |(ablation, n_s, n_k, budget, cooldown, budget_binds, policies, r_min, cap)| {
                let mut cfg = small_config().with_ablation(ablation);
                cfg.trigger.n_s = n_s;
                cfg.trigger.n_k = n_k;
                cfg.trigger.max_interventions = budget;
                cfg.trigger.cooldown_steps = cooldown;
                cfg.trigger.budget_without_trigger = budget_binds;
                cfg.anchor.r_min = r_min;
                cfg.observation.history_capacity = cap;
                let a = &mut cfg.after_recovery;
                if policies[0] {
                    a.counters = CounterPolicy::Keep;
                }
                if policies[1] {
                    a.peak = PeakPolicy::Keep;
                }
                if policies[2] {
                    a.prefix_progress = PrefixProgressPolicy::RollBackToAnchor;
                }
                if policies[3] {
                    a.reset_progress = ResetProgressPolicy::Zero;
                }
                cfg
            },
        )
}

fn step_input(cfg: &FareConfig, s: &Step) -> StepInput {
    let g1 = if s.gripper_closes { 0.0 } else { 1.0 };
    input(chunk(s.dx, 1.0, g1), obs_per_view(cfg, &s.o), s.p)
}

fn hypothesis_results(cfg: &FareConfig, s: &Step, req: &[Revision]) -> Vec<HypothesisResult> {
    req.iter()
        .map(|r| {
            let (p_hat, frame, dx) = s.outcomes[r.degree() as usize];
            HypothesisResult {
                revision: *r,
                first_frame: frame.map(|v| obs(cfg, v)),
                predicted_progress: p_hat,
                actions: chunk(dx, 1.0, 1.0),
            }
        })
        .collect()
}

/// A broken copy of a valid input.
fn corrupted(mut i: StepInput, which: u8) -> StepInput {
    match which {
        0 => i.progress = Some(f32::NAN),
        1 => i.progress = Some(1.5),
        2 => {
            i.observation.views.pop();
        }
        3 => i.observation.views[0].width += 1,
        4 => i.observation.views[1].data[0] = 2.0,
        5 => i.executed_actions = ActionChunk::new(vec![0.0; T * (C - 1)], T, C - 1),
        6 => {
            i.executed_actions.data.pop();
        }
        _ => i.executed_actions.data[0] = f32::INFINITY,
    }
    i
}

/// Runs an episode, checking the per-step invariants; returns the records.
fn run(cfg: &FareConfig, steps: &[Step]) -> Result<Vec<DecisionRecord>, TestCaseError> {
    let mut ctl = started_at(cfg, 0.5);
    let mut records: Vec<DecisionRecord> = Vec::new();
    let budget_binds = cfg.trigger.enabled || cfg.trigger.budget_without_trigger;
    for s in steps {
        if let Some(which) = s.corrupt {
            let before = ctl.clone();
            prop_assert!(ctl
                .begin_step(corrupted(step_input(cfg, s), which))
                .is_err());
            prop_assert_eq!(&ctl, &before);
        }
        let plan = ctl.begin_step(step_input(cfg, s)).unwrap();
        if let Plan::Verify(req) = &plan.action {
            prop_assert!(req.len() >= 2);
            if s.corrupt.is_some() {
                // A result set with one missing entry is rejected without a change.
                let before = ctl.clone();
                let mut partial = hypothesis_results(cfg, s, req);
                partial.pop();
                prop_assert!(ctl.submit_hypotheses(partial).is_err());
                prop_assert_eq!(&ctl, &before);
            }
            let verdict = ctl
                .submit_hypotheses(hypothesis_results(cfg, s, req))
                .unwrap();
            prop_assert!(req.contains(&verdict.choice));
            let best = verdict
                .verification
                .hypotheses
                .iter()
                .map(|h| h.score)
                .fold(f64::NEG_INFINITY, f64::max);
            let chosen = verdict
                .verification
                .hypotheses
                .iter()
                .find(|h| h.revision == verdict.choice)
                .unwrap();
            prop_assert_eq!(chosen.score, best, "argmax");
        }
        let r = ctl.commit().unwrap();

        // The budget binds whatever the config.
        if budget_binds {
            prop_assert!(r.interventions_used <= cfg.trigger.max_interventions);
        }
        if !cfg.trigger.enabled && !budget_binds {
            prop_assert!(r.triggered);
        }
        if !r.triggered {
            prop_assert_eq!(r.choice, Revision::Continue);
            prop_assert_eq!(r.choice_basis, ChoiceBasis::Nominal);
        }
        // Cache bookkeeping.
        if let Some(prev) = records.last() {
            prop_assert_eq!(r.cache_chunks, prev.after.cache_chunks);
        }
        if let Revision::Prefix { anchor } = r.choice {
            prop_assert!(anchor + cfg.anchor.r_min <= r.cache_chunks);
            prop_assert_eq!(r.after.cache_chunks, anchor + 2);
        }
        if r.choice == Revision::Reset {
            prop_assert_eq!(r.after.cache_chunks, 1);
        }
        prop_assert!(ctl.history_len() <= cfg.observation.history_capacity);
        records.push(r);
    }
    Ok(records)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    /// Eq. 3 in product form: a step with `p >= 0` multiplies the remaining share `1 - P`
    /// by `1 - p`, one with `p < 0` multiplies the attained share `P` by `1 + p`.
    #[test]
    fn eq3_matches_its_product_form(ps in prop::collection::vec(-1.0f64..=1.0, 1..60)) {
        let (mut p_acc, mut remaining, mut attained) = (0.0, 1.0, 0.0);
        for p in ps {
            p_acc = integrate_progress(p_acc, p);
            if p >= 0.0 {
                remaining *= 1.0 - p;
                attained = 1.0 - remaining;
            } else {
                attained *= 1.0 + p;
                remaining = 1.0 - attained;
            }
            prop_assert!((p_acc - attained).abs() < 1e-9, "{} vs {}", p_acc, attained);
        }
    }

    /// Episode invariants under random configs (every ablation and after-recovery policy),
    /// progress, motions and hypothesis results: rejected inputs change nothing, the
    /// committed choice is the argmax, and the cache bookkeeping holds.
    #[test]
    fn episode_invariants(cfg in config(), steps in prop::collection::vec(step(), 1..40)) {
        run(&cfg, &steps)?;
    }
}
