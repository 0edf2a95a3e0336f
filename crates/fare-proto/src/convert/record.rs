//! What a step gives back, to the wire: the action chunk, the decision record (trigger and
//! skip reasons, arm motion, anchor candidates, hypothesis scores, the state after commit)
//! and the timing, as `From` impls on the wire messages. Infallible.

use super::hypothesis_to_proto;
use crate::domain::{
    ActionChunk, AnchorCandidate, ArmMotion, CandidateStatus, ChoiceBasis, DecisionRecord,
    HypothesisScore, PostCommit, ScoreTerms, SkipReason, StepOutput, TermStatus, Timing,
    TriggerReason,
};
use crate::v1;

impl From<&ActionChunk> for v1::ActionChunk {
    fn from(a: &ActionChunk) -> Self {
        Self {
            data: a.data.clone(),
            steps: a.steps as u32,
            channels: a.channels as u32,
        }
    }
}

impl From<TriggerReason> for v1::TriggerReason {
    fn from(r: TriggerReason) -> Self {
        match r {
            TriggerReason::None => Self::None,
            TriggerReason::Stagnation => Self::Stagnation,
            TriggerReason::PeakStall => Self::PeakStall,
            TriggerReason::Both => Self::Both,
            TriggerReason::Always => Self::Always,
        }
    }
}

impl From<SkipReason> for v1::SkipReason {
    fn from(r: SkipReason) -> Self {
        match r {
            SkipReason::NoValidProgress => Self::NoValidProgress,
            SkipReason::BudgetSpent => Self::BudgetSpent,
            SkipReason::Inadmissible => Self::Inadmissible,
            SkipReason::Disabled => Self::Disabled,
            SkipReason::FirstObservation => Self::FirstObservation,
            SkipReason::Cooldown => Self::Cooldown,
        }
    }
}

impl From<&ArmMotion> for v1::ArmMotion {
    fn from(a: &ArmMotion) -> Self {
        Self {
            arm: a.arm.clone(),
            displacement: a.displacement,
            gripper_variation: a.gripper_variation,
            blocks: a.blocks,
        }
    }
}

impl From<CandidateStatus> for v1::CandidateStatus {
    fn from(s: CandidateStatus) -> Self {
        match s {
            CandidateStatus::Chosen => Self::Chosen,
            CandidateStatus::Outranked => Self::Outranked,
            CandidateStatus::NoProgressBoundary => Self::NoProgressBoundary,
            CandidateStatus::AfterProgressBoundary => Self::AfterProgressBoundary,
            CandidateStatus::TooRecent => Self::TooRecent,
            CandidateStatus::TooDissimilar => Self::TooDissimilar,
        }
    }
}

impl From<&AnchorCandidate> for v1::AnchorCandidate {
    fn from(a: &AnchorCandidate) -> Self {
        Self {
            index: a.index,
            distance: a.distance,
            within_threshold: a.within_threshold,
            step: a.step,
            progress: a.progress,
            status: v1::CandidateStatus::from(a.status) as i32,
        }
    }
}

impl From<TermStatus> for v1::TermStatus {
    fn from(s: TermStatus) -> Self {
        match s {
            TermStatus::Active => Self::Active,
            TermStatus::Disabled => Self::Disabled,
            TermStatus::Unavailable => Self::Unavailable,
        }
    }
}

impl From<&ScoreTerms> for v1::ScoreTerms {
    fn from(t: &ScoreTerms) -> Self {
        Self {
            progress: v1::TermStatus::from(t.progress) as i32,
            visual: v1::TermStatus::from(t.visual) as i32,
            motion: v1::TermStatus::from(t.motion) as i32,
        }
    }
}

impl From<ChoiceBasis> for v1::ChoiceBasis {
    fn from(b: ChoiceBasis) -> Self {
        match b {
            ChoiceBasis::Nominal => Self::Nominal,
            ChoiceBasis::Verified => Self::Verified,
            ChoiceBasis::OnlyCandidate => Self::OnlyCandidate,
            ChoiceBasis::Unverified => Self::Unverified,
        }
    }
}

impl From<&PostCommit> for v1::PostCommit {
    fn from(p: &PostCommit) -> Self {
        Self {
            accumulated_progress: p.accumulated_progress,
            peak_progress: p.peak_progress,
            stagnation_steps: p.stagnation_steps,
            peak_stall_steps: p.peak_stall_steps,
            cache_chunks: p.cache_chunks,
            cooldown_remaining: p.cooldown_remaining,
        }
    }
}

impl From<&HypothesisScore> for v1::HypothesisScore {
    fn from(h: &HypothesisScore) -> Self {
        Self {
            hypothesis: hypothesis_to_proto(h.hypothesis) as i32,
            predicted_progress: h.predicted_progress,
            visual_discrepancy: h.visual_discrepancy,
            motion: h.motion,
            score: h.score,
            kept_chunks: h.kept_chunks,
            progress_term: h.progress_term,
            visual_term: h.visual_term,
            motion_term: h.motion_term,
        }
    }
}

impl From<&DecisionRecord> for v1::DecisionRecord {
    fn from(d: &DecisionRecord) -> Self {
        Self {
            progress: d.progress,
            progress_backend: d.progress_backend.clone(),
            accumulated_progress: d.accumulated_progress,
            peak_progress: d.peak_progress,
            stagnation_steps: d.stagnation_steps,
            peak_stall_steps: d.peak_stall_steps,
            stagnating: d.stagnating,
            admissible: d.admissible,
            arms: d.arms.iter().map(Into::into).collect(),
            triggered: d.triggered,
            trigger_reason: v1::TriggerReason::from(d.trigger_reason) as i32,
            skip_reasons: d
                .skip_reasons
                .iter()
                .map(|r| v1::SkipReason::from(*r) as i32)
                .collect(),
            beta: d.beta,
            anchor_candidates: d.anchor_candidates.iter().map(Into::into).collect(),
            anchor: d.anchor,
            hypotheses: d.hypotheses.iter().map(Into::into).collect(),
            choice: hypothesis_to_proto(d.choice) as i32,
            interventions: d.interventions,
            notes: d.notes.clone(),
            step: d.step,
            cache_chunks_before: d.cache_chunks_before,
            peak_progress_before: d.peak_progress_before,
            interventions_budget: d.interventions_budget,
            choice_basis: v1::ChoiceBasis::from(d.choice_basis) as i32,
            hypotheses_requested: d
                .hypotheses_requested
                .iter()
                .map(|h| hypothesis_to_proto(*h) as i32)
                .collect(),
            score_terms: d.score_terms.as_ref().map(Into::into),
            anchor_current_position: d.anchor_current_position,
            progress_invalid_reason: d.progress_invalid_reason.clone(),
            after: d.after.as_ref().map(Into::into),
        }
    }
}

impl From<&Timing> for v1::Timing {
    fn from(t: &Timing) -> Self {
        Self {
            encode_ms: t.encode_ms,
            model_ms: t.model_ms,
            progress_ms: t.progress_ms,
            queue_ms: t.queue_ms,
            total_ms: t.total_ms,
        }
    }
}

impl From<&StepOutput> for v1::StepResponse {
    fn from(s: &StepOutput) -> Self {
        Self {
            session_id: s.session_id.clone(),
            chunk_index: s.chunk_index,
            actions: Some((&s.actions).into()),
            decision: Some((&s.decision).into()),
            timing: Some((&s.timing).into()),
            cache_chunks: s.cache_chunks,
            cache_bytes: s.cache_bytes,
            pinned_steps: s.pinned_steps,
            next_keyframes: s.next_keyframes,
            next_action_steps: s.next_action_steps,
            replayed: s.replayed,
        }
    }
}
