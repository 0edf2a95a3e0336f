//! Tests of `convert::record`: a decision record to the wire.

use crate::domain::{
    AnchorCandidate, CandidateStatus, ChoiceBasis, DecisionRecord, HypothesisKind, HypothesisScore,
    ScoreTerms, SkipReason, TermStatus,
};
use crate::v1;

#[test]
fn decision_record_round_trips_to_wire() {
    let mut d = DecisionRecord::continue_only("client", vec![SkipReason::BudgetSpent]);
    d.progress = Some(0.25);
    d.choice = HypothesisKind::Prefix;
    d.hypotheses.push(HypothesisScore {
        hypothesis: HypothesisKind::Prefix,
        predicted_progress: None,
        visual_discrepancy: Some(0.1),
        motion: 0.2,
        score: -0.2,
        kept_chunks: 3,
        progress_term: None,
        visual_term: Some(-0.2),
        motion_term: Some(0.0),
    });
    d.choice_basis = ChoiceBasis::Verified;
    d.score_terms = Some(ScoreTerms {
        progress: TermStatus::Unavailable,
        visual: TermStatus::Active,
        motion: TermStatus::Active,
    });
    d.anchor_candidates.push(AnchorCandidate {
        index: 1,
        distance: None,
        within_threshold: false,
        step: 1,
        progress: Some(0.2),
        status: CandidateStatus::TooRecent,
    });
    let w = v1::DecisionRecord::from(&d);
    assert_eq!(w.choice, v1::Hypothesis::Prefix as i32);
    assert_eq!(w.skip_reasons, vec![v1::SkipReason::BudgetSpent as i32]);
    assert_eq!(w.hypotheses[0].kept_chunks, 3);
    assert_eq!(w.hypotheses[0].visual_term, Some(-0.2));
    assert_eq!(w.progress, Some(0.25));
    assert_eq!(w.choice_basis, v1::ChoiceBasis::Verified as i32);
    assert_eq!(
        w.score_terms.unwrap().progress,
        v1::TermStatus::Unavailable as i32
    );
    assert_eq!(
        w.anchor_candidates[0].status,
        v1::CandidateStatus::TooRecent as i32
    );
    assert_eq!(w.anchor_candidates[0].distance, None);
}
