//! What a step gives back, to the wire: the action chunk, the decision (fare-controller's
//! record: trigger and skip reasons, arm motion, anchor candidates, hypothesis scores, the
//! state after commit; and the server's context) and the timing, as `From` impls on the
//! wire messages. Infallible.

use fare_controller::{
    AnchorCandidate, CandidateStatus, ChoiceBasis, HypothesisScore, PostCommit, Revision,
    SkipReason, TermStatus, TriggerCause,
};

use super::hypothesis_to_proto;
use crate::domain::{ActionChunk, HypothesisKind, NotRun, StepDecision, StepOutput, Timing};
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

/// How the wire names what made `z = 1`.
fn trigger_reason(causes: &[TriggerCause]) -> v1::TriggerReason {
    if causes.contains(&TriggerCause::EveryStep) {
        return v1::TriggerReason::Always;
    }
    match (
        causes.contains(&TriggerCause::Stagnation),
        causes.contains(&TriggerCause::PeakStall),
    ) {
        (true, true) => v1::TriggerReason::Both,
        (true, false) => v1::TriggerReason::Stagnation,
        (false, true) => v1::TriggerReason::PeakStall,
        (false, false) => v1::TriggerReason::None,
    }
}

/// A skip reason on the wire, and the note that carries its details.
fn skip_reason(s: &SkipReason) -> (v1::SkipReason, Option<String>) {
    match s {
        SkipReason::NoValidProgress => (v1::SkipReason::NoValidProgress, None),
        SkipReason::Inadmissible { arms } => (
            v1::SkipReason::Inadmissible,
            Some(format!(
                "deferred: arm(s) {} moving while the gripper changes",
                arms.join(", ")
            )),
        ),
        SkipReason::CoolDown { remaining } => (
            v1::SkipReason::Cooldown,
            Some(format!("cool-down: {remaining} step(s) left")),
        ),
        SkipReason::BudgetSpent { used, budget } => (
            v1::SkipReason::BudgetSpent,
            Some(format!("intervention budget spent: {used} of {budget}")),
        ),
    }
}

fn not_run(n: NotRun) -> v1::SkipReason {
    match n {
        NotRun::FirstObservation => v1::SkipReason::FirstObservation,
        NotRun::Disabled => v1::SkipReason::Disabled,
    }
}

fn candidate_status(s: CandidateStatus) -> v1::CandidateStatus {
    match s {
        CandidateStatus::Chosen => v1::CandidateStatus::Chosen,
        CandidateStatus::Outranked => v1::CandidateStatus::Outranked,
        CandidateStatus::NoProgressBoundary => v1::CandidateStatus::NoProgressBoundary,
        CandidateStatus::AfterProgressBoundary => v1::CandidateStatus::AfterProgressBoundary,
        CandidateStatus::TooRecent => v1::CandidateStatus::TooRecent,
        CandidateStatus::TooDissimilar => v1::CandidateStatus::TooDissimilar,
    }
}

fn term_status(s: TermStatus) -> i32 {
    (match s {
        TermStatus::Active => v1::TermStatus::Active,
        TermStatus::Disabled => v1::TermStatus::Disabled,
        TermStatus::Unavailable => v1::TermStatus::Unavailable,
    }) as i32
}

fn choice_basis(b: ChoiceBasis) -> v1::ChoiceBasis {
    match b {
        ChoiceBasis::Nominal => v1::ChoiceBasis::Nominal,
        ChoiceBasis::Verified => v1::ChoiceBasis::Verified,
        ChoiceBasis::OnlyCandidate => v1::ChoiceBasis::OnlyCandidate,
        ChoiceBasis::Unverified => v1::ChoiceBasis::Unverified,
    }
}

fn revision(r: Revision) -> i32 {
    hypothesis_to_proto(HypothesisKind::from(r)) as i32
}

fn f32s(v: Option<f64>) -> Option<f32> {
    v.map(|x| x as f32)
}

fn anchor_candidate(c: &AnchorCandidate) -> v1::AnchorCandidate {
    v1::AnchorCandidate {
        index: c.position as u64,
        distance: f32s(c.distance),
        within_threshold: c.distance.is_some() && c.status != CandidateStatus::TooDissimilar,
        step: c.step,
        progress: f32s(c.progress),
        status: candidate_status(c.status) as i32,
    }
}

fn hypothesis_score(h: &HypothesisScore, kept_chunks: u64) -> v1::HypothesisScore {
    v1::HypothesisScore {
        hypothesis: revision(h.revision),
        predicted_progress: f32s(h.predicted_progress),
        visual_discrepancy: f32s(h.visual_discrepancy),
        motion: h.motion as f32,
        score: h.score as f32,
        kept_chunks,
        progress_term: f32s(h.progress_term),
        visual_term: f32s(h.visual_term),
        motion_term: f32s(h.motion_term),
    }
}

fn post_commit(p: &PostCommit) -> v1::PostCommit {
    v1::PostCommit {
        accumulated_progress: p.accumulated_progress as f32,
        peak_progress: p.peak_progress as f32,
        stagnation_steps: p.stagnation_steps,
        peak_stall_steps: p.peak_stall_steps,
        cache_chunks: p.cache_chunks as u64,
        cooldown_remaining: p.cooldown_remaining,
    }
}

/// The wire record: fare-controller's record (f64 values narrowed to the wire's f32; skip
/// reasons and dropped score terms also explained in `notes`) and the server's context. A
/// step at which the controller did not run is a Continue with its `not_run` reasons.
impl From<&StepDecision> for v1::DecisionRecord {
    fn from(d: &StepDecision) -> Self {
        let mut w = v1::DecisionRecord {
            progress: f32s(d.progress),
            progress_backend: d.progress_backend.clone(),
            step: d.step,
            admissible: true,
            progress_invalid_reason: d.progress_invalid_reason.clone(),
            skip_reasons: d.not_run.iter().map(|n| not_run(*n) as i32).collect(),
            choice: v1::Hypothesis::Continue as i32,
            choice_basis: v1::ChoiceBasis::Nominal as i32,
            ..Default::default()
        };
        let mut notes = Vec::new();
        if let Some(r) = &d.record {
            w.accumulated_progress = r.accumulated_progress as f32;
            w.peak_progress = r.peak_progress as f32;
            w.peak_progress_before = r.peak_progress_before as f32;
            w.stagnation_steps = r.stagnation_steps;
            w.peak_stall_steps = r.peak_stall_steps;
            w.stagnating = r.stagnant;
            w.admissible = r.admissible;
            w.arms = r
                .arms
                .iter()
                .map(|a| v1::ArmMotion {
                    arm: a.arm.clone(),
                    displacement: a.displacement as f32,
                    gripper_variation: a.gripper_variation as f32,
                    blocks: r.blocking_arms.contains(&a.arm),
                })
                .collect();
            w.triggered = r.triggered;
            w.trigger_reason = trigger_reason(&r.trigger_causes) as i32;
            for s in &r.skip_reasons {
                let (reason, note) = skip_reason(s);
                w.skip_reasons.push(reason as i32);
                notes.extend(note);
            }
            if let Some(a) = &r.anchor {
                w.beta = a.beta.map(|b| b as u64);
                w.anchor_candidates = a.candidates.iter().map(anchor_candidate).collect();
                w.anchor = a.anchor.map(|i| i as u64);
                w.anchor_current_position = Some(a.current_position as u64);
            }
            if let Some(v) = &r.verification {
                w.hypotheses = v
                    .hypotheses
                    .iter()
                    .enumerate()
                    .map(|(i, h)| hypothesis_score(h, d.kept_chunks.get(i).copied().unwrap_or(0)))
                    .collect();
                let t = &v.terms;
                w.score_terms = Some(v1::ScoreTerms {
                    progress: term_status(t.progress),
                    visual: term_status(t.visual),
                    motion: term_status(t.motion),
                });
                for (name, status) in [
                    ("progress", t.progress),
                    ("visual", t.visual),
                    ("motion", t.motion),
                ] {
                    if status == TermStatus::Unavailable {
                        notes.push(format!(
                            "the {name} term was not computable for every hypothesis: dropped for all"
                        ));
                    }
                }
            }
            w.choice = revision(r.choice);
            w.interventions = r.interventions_used;
            w.cache_chunks_before = r.cache_chunks as u64;
            w.interventions_budget = r.interventions_budget;
            w.choice_basis = choice_basis(r.choice_basis) as i32;
            w.hypotheses_requested = r
                .hypotheses_requested
                .iter()
                .map(|q| revision(*q))
                .collect();
            w.after = Some(post_commit(&r.after));
        }
        w.notes = d.notes.iter().cloned().chain(notes).collect();
        w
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
