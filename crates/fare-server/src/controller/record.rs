//! The conversion of fare-controller's committed [`fare_controller::DecisionRecord`] into the
//! wire-side [`fare_proto::domain::DecisionRecord`]: trigger reasons, skip reasons and their
//! notes, arm motion, anchor candidates, hypothesis scores and the post-commit state.

use fare_controller::{Revision, TriggerCause};
use fare_proto::domain::{
    AnchorCandidate, ArmMotion, ChoiceBasis, DecisionRecord, HypothesisKind, HypothesisScore,
    PostCommit, ScoreTerms, SkipReason, TriggerReason,
};

use super::FareController;

fn kind(r: Revision) -> HypothesisKind {
    r.into()
}

fn opt32(v: Option<f64>) -> Option<f32> {
    v.map(|x| x as f32)
}

impl FareController {
    /// The wire record of a committed fare-controller record.
    pub(super) fn convert(
        &self,
        r: &fare_controller::DecisionRecord,
        backend: &str,
        invalid_reason: &str,
        kept: &[(Revision, u64)],
    ) -> DecisionRecord {
        let causes = &r.trigger_causes;
        let trigger_reason = if causes.contains(&TriggerCause::EveryStep) {
            TriggerReason::Always
        } else {
            match (
                causes.contains(&TriggerCause::Stagnation),
                causes.contains(&TriggerCause::PeakStall),
            ) {
                (true, true) => TriggerReason::Both,
                (true, false) => TriggerReason::Stagnation,
                (false, true) => TriggerReason::PeakStall,
                (false, false) => TriggerReason::None,
            }
        };
        let mut notes = Vec::new();
        let skip_reasons = r
            .skip_reasons
            .iter()
            .map(|s| match s {
                fare_controller::SkipReason::NoValidProgress => SkipReason::NoValidProgress,
                fare_controller::SkipReason::Inadmissible { arms } => {
                    notes.push(format!(
                        "deferred: arm(s) {} moving while the gripper changes",
                        arms.join(", ")
                    ));
                    SkipReason::Inadmissible
                }
                fare_controller::SkipReason::CoolDown { remaining } => {
                    notes.push(format!("cool-down: {remaining} step(s) left"));
                    SkipReason::Cooldown
                }
                fare_controller::SkipReason::BudgetSpent { used, budget } => {
                    notes.push(format!("intervention budget spent: {used} of {budget}"));
                    SkipReason::BudgetSpent
                }
            })
            .collect();
        if let Some(v) = &r.verification {
            let t = &v.terms;
            for (name, status) in [
                ("progress", t.progress),
                ("visual", t.visual),
                ("motion", t.motion),
            ] {
                if status == fare_controller::TermStatus::Unavailable {
                    notes.push(format!(
                        "the {name} term was not computable for every hypothesis: dropped for all"
                    ));
                }
            }
        }
        let anchor = r.anchor.as_ref();
        DecisionRecord {
            progress: opt32(r.progress),
            progress_backend: backend.to_owned(),
            accumulated_progress: r.accumulated_progress as f32,
            peak_progress: r.peak_progress as f32,
            stagnation_steps: r.stagnation_steps,
            peak_stall_steps: r.peak_stall_steps,
            stagnating: r.stagnant,
            admissible: r.admissible,
            arms: r
                .arms
                .iter()
                .map(|a| ArmMotion {
                    arm: a.arm.clone(),
                    displacement: a.displacement as f32,
                    gripper_variation: a.gripper_variation as f32,
                    blocks: a.displacement > self.tau_a && a.gripper_variation > self.tau_g,
                })
                .collect(),
            triggered: r.triggered,
            trigger_reason,
            skip_reasons,
            beta: anchor.and_then(|a| a.beta).map(|b| b as u64),
            anchor_candidates: anchor
                .map(|a| {
                    a.candidates
                        .iter()
                        .map(|c| AnchorCandidate {
                            index: c.position as u64,
                            distance: opt32(c.distance),
                            within_threshold: c.distance.is_some()
                                && c.status != fare_controller::CandidateStatus::TooDissimilar,
                            step: c.step,
                            progress: opt32(c.progress),
                            status: c.status,
                        })
                        .collect()
                })
                .unwrap_or_default(),
            anchor: anchor.and_then(|a| a.anchor).map(|a| a as u64),
            hypotheses: r
                .verification
                .as_ref()
                .map(|v| {
                    v.hypotheses
                        .iter()
                        .map(|h| HypothesisScore {
                            hypothesis: kind(h.revision),
                            predicted_progress: opt32(h.predicted_progress),
                            visual_discrepancy: opt32(h.visual_discrepancy),
                            motion: h.motion as f32,
                            score: h.score as f32,
                            kept_chunks: kept
                                .iter()
                                .find(|(rev, _)| *rev == h.revision)
                                .map_or(0, |(_, k)| *k),
                            progress_term: opt32(h.progress_term),
                            visual_term: opt32(h.visual_term),
                            motion_term: opt32(h.motion_term),
                        })
                        .collect()
                })
                .unwrap_or_default(),
            choice: kind(r.choice),
            interventions: r.interventions_used,
            notes,
            step: r.step,
            cache_chunks_before: r.cache_chunks as u64,
            peak_progress_before: r.peak_progress_before as f32,
            interventions_budget: r.interventions_budget,
            choice_basis: match r.choice_basis {
                fare_controller::ChoiceBasis::Nominal => ChoiceBasis::Nominal,
                fare_controller::ChoiceBasis::Verified => ChoiceBasis::Verified,
                fare_controller::ChoiceBasis::OnlyCandidate => ChoiceBasis::OnlyCandidate,
                fare_controller::ChoiceBasis::Unverified => ChoiceBasis::Unverified,
            },
            hypotheses_requested: r.hypotheses_requested.iter().map(|q| kind(*q)).collect(),
            score_terms: r.verification.as_ref().map(|v| ScoreTerms {
                progress: v.terms.progress,
                visual: v.terms.visual,
                motion: v.terms.motion,
            }),
            anchor_current_position: anchor.map(|a| a.current_position as u64),
            progress_invalid_reason: invalid_reason.to_owned(),
            after: Some(PostCommit {
                accumulated_progress: r.after.accumulated_progress as f32,
                peak_progress: r.after.peak_progress as f32,
                stagnation_steps: r.after.stagnation_steps,
                peak_stall_steps: r.after.peak_stall_steps,
                cache_chunks: r.after.cache_chunks as u64,
                cooldown_remaining: r.after.cooldown_remaining,
            }),
        }
    }
}
