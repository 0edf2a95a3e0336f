//! Tests of `convert::record`: a step's decision to the wire.

use fare_controller::{
    AnchorCandidate, AnchorRecord, ArmMotion, CandidateStatus, ChoiceBasis, DecisionRecord,
    HypothesisScore, PostCommit, Revision, SkipReason, TermStatus, TermStatuses, TriggerCause,
    VerificationRecord,
};

use crate::domain::{NotRun, StepDecision};
use crate::v1;

/// A controller record of a verified recovery at step 4: Prefix chosen over Reset.
fn recovery() -> DecisionRecord {
    DecisionRecord {
        step: 4,
        cache_chunks: 4,
        progress: Some(0.25),
        accumulated_progress: 0.5,
        peak_progress_before: 0.6,
        peak_progress: 0.6,
        stagnation_steps: 2,
        peak_stall_steps: 3,
        stagnant: true,
        admissible: true,
        arms: vec![ArmMotion {
            arm: "left".into(),
            displacement: 0.01,
            gripper_variation: 0.0,
        }],
        blocking_arms: Vec::new(),
        triggered: true,
        trigger_causes: vec![TriggerCause::Stagnation, TriggerCause::PeakStall],
        skip_reasons: Vec::new(),
        interventions_used: 1,
        interventions_budget: Some(5),
        anchor: Some(AnchorRecord {
            beta: Some(2),
            current_position: 4,
            reference_observations: 1,
            candidates: vec![
                AnchorCandidate {
                    position: 1,
                    step: 1,
                    progress: Some(0.2),
                    distance: Some(0.01),
                    status: CandidateStatus::Chosen,
                },
                AnchorCandidate {
                    position: 3,
                    step: 3,
                    progress: None,
                    distance: None,
                    status: CandidateStatus::TooRecent,
                },
            ],
            anchor: Some(1),
        }),
        hypotheses_requested: vec![Revision::Prefix { anchor: 1 }, Revision::Reset],
        verification: Some(VerificationRecord {
            terms: TermStatuses {
                progress: TermStatus::Unavailable,
                visual: TermStatus::Active,
                motion: TermStatus::Active,
            },
            hypotheses: vec![
                HypothesisScore {
                    revision: Revision::Prefix { anchor: 1 },
                    predicted_progress: None,
                    visual_discrepancy: Some(0.1),
                    motion: 0.2,
                    progress_term: None,
                    visual_term: Some(-0.2),
                    motion_term: Some(0.0),
                    score: -0.2,
                },
                HypothesisScore {
                    revision: Revision::Reset,
                    predicted_progress: None,
                    visual_discrepancy: Some(0.3),
                    motion: 0.2,
                    progress_term: None,
                    visual_term: Some(-0.6),
                    motion_term: Some(0.0),
                    score: -0.6,
                },
            ],
        }),
        choice: Revision::Prefix { anchor: 1 },
        choice_basis: ChoiceBasis::Verified,
        after: PostCommit {
            accumulated_progress: 0.2,
            peak_progress: 0.2,
            stagnation_steps: 0,
            peak_stall_steps: 0,
            cache_chunks: 2,
            cooldown_remaining: 1,
        },
    }
}

#[test]
fn a_controller_record_goes_to_the_wire_field_by_field() {
    let d = StepDecision {
        step: 4,
        progress: Some(0.25),
        progress_backend: "client".into(),
        progress_invalid_reason: String::new(),
        not_run: Vec::new(),
        record: Some(recovery()),
        kept_chunks: vec![2, 0],
        notes: vec!["from the decider".into()],
    };
    let w = v1::DecisionRecord::from(&d);
    assert_eq!(w.progress, Some(0.25));
    assert_eq!(w.progress_backend, "client");
    assert_eq!((w.accumulated_progress, w.peak_progress), (0.5, 0.6));
    assert_eq!(w.peak_progress_before, 0.6);
    assert_eq!((w.stagnation_steps, w.peak_stall_steps), (2, 3));
    assert!(w.stagnating && w.admissible && w.triggered);
    assert_eq!(w.trigger_reason, v1::TriggerReason::Both as i32);
    assert!(w.skip_reasons.is_empty());
    assert_eq!(w.arms.len(), 1);
    assert!(!w.arms[0].blocks);
    assert_eq!(
        (w.beta, w.anchor, w.anchor_current_position),
        (Some(2), Some(1), Some(4))
    );
    assert_eq!(
        w.anchor_candidates[0].status,
        v1::CandidateStatus::Chosen as i32
    );
    assert!(w.anchor_candidates[0].within_threshold);
    assert_eq!(w.anchor_candidates[1].distance, None);
    assert!(!w.anchor_candidates[1].within_threshold);
    assert_eq!(
        w.anchor_candidates[1].status,
        v1::CandidateStatus::TooRecent as i32
    );
    assert_eq!(w.hypotheses.len(), 2);
    assert_eq!(w.hypotheses[0].hypothesis, v1::Hypothesis::Prefix as i32);
    assert_eq!(w.hypotheses[0].kept_chunks, 2);
    assert_eq!(w.hypotheses[0].visual_term, Some(-0.2));
    assert_eq!(w.hypotheses[1].hypothesis, v1::Hypothesis::Reset as i32);
    assert_eq!(w.hypotheses[1].kept_chunks, 0);
    assert_eq!(w.choice, v1::Hypothesis::Prefix as i32);
    assert_eq!(w.choice_basis, v1::ChoiceBasis::Verified as i32);
    assert_eq!(
        w.hypotheses_requested,
        vec![v1::Hypothesis::Prefix as i32, v1::Hypothesis::Reset as i32]
    );
    assert_eq!(
        w.score_terms.unwrap().progress,
        v1::TermStatus::Unavailable as i32
    );
    assert_eq!((w.interventions, w.interventions_budget), (1, Some(5)));
    assert_eq!(w.cache_chunks_before, 4);
    let after = w.after.unwrap();
    assert_eq!((after.cache_chunks, after.cooldown_remaining), (2, 1));
    assert_eq!(w.notes[0], "from the decider");
    assert!(
        w.notes[1].starts_with("the progress term was not computable"),
        "{:?}",
        w.notes
    );
}

#[test]
fn skip_reasons_become_wire_reasons_with_their_details_in_notes() {
    let mut r = recovery();
    r.triggered = false;
    r.verification = None;
    r.blocking_arms = vec!["left".into()];
    r.admissible = false;
    r.skip_reasons = vec![
        SkipReason::Inadmissible {
            arms: vec!["left".into()],
        },
        SkipReason::BudgetSpent { used: 5, budget: 5 },
    ];
    let mut d = StepDecision::not_run(4, "goal", Vec::new());
    d.record = Some(r);
    let w = v1::DecisionRecord::from(&d);
    use v1::SkipReason::{BudgetSpent, Inadmissible};
    assert_eq!(
        w.skip_reasons().collect::<Vec<_>>(),
        [Inadmissible, BudgetSpent]
    );
    assert!(w.arms[0].blocks && !w.admissible);
    assert_eq!(
        w.notes,
        vec![
            "deferred: arm(s) left moving while the gripper changes".to_owned(),
            "intervention budget spent: 5 of 5".to_owned(),
        ]
    );
}

#[test]
fn a_step_without_the_controller_is_a_nominal_continue() {
    let mut d = StepDecision::not_run(0, "none", vec![NotRun::FirstObservation, NotRun::Disabled]);
    d.progress_invalid_reason = "first observation".into();
    let w = v1::DecisionRecord::from(&d);
    use v1::SkipReason::{Disabled, FirstObservation};
    assert_eq!(
        w.skip_reasons().collect::<Vec<_>>(),
        [FirstObservation, Disabled]
    );
    assert_eq!(w.choice, v1::Hypothesis::Continue as i32);
    assert_eq!(w.choice_basis, v1::ChoiceBasis::Nominal as i32);
    assert!(w.admissible && !w.triggered && w.after.is_none());
    assert_eq!(w.progress_invalid_reason, "first observation");
    assert!(!d.triggered());
    assert_eq!(d.choice(), fare_controller::Revision::Continue);
}
