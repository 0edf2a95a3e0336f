//! The per-step decision record: everything the controller computed and why it chose what
//! it chose. The server streams it to clients and stores it in traces; field names are a
//! stable contract (the server maps them to protobuf), so they are snake_case, enums are
//! tagged, and every field says which paper symbol it carries.
//!
//! Indexing: a record for decision step `t` (= chunks executed so far) reports the
//! statistics after the progress value of the transition that just finished,
//! `p_{t-1} = R(o_{t-1}, o_t, l)`. See the crate docs.

use crate::motion::ArmMotion;
use crate::types::Revision;
use serde::{Deserialize, Serialize};

/// Why recovery ran at this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TriggerCause {
    /// `s_t >= N_s` (consecutive local non-progress).
    Stagnation,
    /// `k_t >= N_k` (no new peak for too long).
    PeakStall,
    /// The trigger is disabled (Table III (i)): recovery at every decision step.
    EveryStep,
}

/// Why recovery did not run although it might have.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum SkipReason {
    /// `p_{t-1}` was unavailable: no evidence at this step; counters were held.
    NoValidProgress,
    /// `z_t = 1` but `g_t = 0`: some arm moved while its gripper changed.
    Inadmissible {
        /// Arms with `M > tau_a` and `G > tau_g`.
        arms: Vec<String>,
    },
    /// `z_t = 1` but a cool-down after the previous recovery is running.
    CoolDown {
        /// Decision steps still blocked, this one included.
        remaining: u32,
    },
    /// `z_t = 1` (or every-step mode) but the episode's interventions are used up.
    BudgetSpent {
        /// Interventions so far.
        used: u32,
        /// The budget.
        budget: u32,
    },
}

/// Why an anchor candidate was not chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CandidateStatus {
    /// The anchor `i*`.
    Chosen,
    /// Admissible but another candidate had a smaller `d_i` (or the same and is more recent).
    Outranked,
    /// No transition had `p_i > epsilon_p`, so `beta_t` does not exist.
    NoProgressBoundary,
    /// `i > beta_t`: after the last meaningful progress.
    AfterProgressBoundary,
    /// `current - i < r_min`.
    TooRecent,
    /// `d_i > tau_v`.
    TooDissimilar,
}

/// One history chunk considered as an anchor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorCandidate {
    /// Cache position `i` (what [`Revision::Prefix::anchor`] would be).
    pub position: usize,
    /// Episode step at which this chunk was generated.
    pub step: u64,
    /// `p_i`, the progress of its transition (`None` = unavailable).
    pub progress: Option<f64>,
    /// `d_i = max_v MSE(ō_t^v, o_{i+1}^v)` (Eq. 4); computed only for candidates that pass
    /// the index constraints.
    pub distance: Option<f64>,
    /// Outcome for this candidate.
    pub status: CandidateStatus,
}

/// Anchor retrieval (§III-B) at one recovery step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorRecord {
    /// `beta_t = max{i < t : p_i > epsilon_p}` (cache position), if any.
    pub beta: Option<usize>,
    /// Cache position of the chunk about to be generated (`t` in cache positions).
    pub current_position: usize,
    /// How many real observations `ō_t` averaged.
    pub reference_observations: usize,
    /// Every retained history chunk, oldest first.
    pub candidates: Vec<AnchorCandidate>,
    /// `i*`, the chosen anchor (`None` = no Prefix hypothesis).
    pub anchor: Option<usize>,
}

impl AnchorRecord {
    /// Each candidate's outcome, oldest first.
    pub fn statuses(&self) -> Vec<CandidateStatus> {
        self.candidates.iter().map(|c| c.status).collect()
    }
}

/// Whether a score term entered `J`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TermStatus {
    /// Used for every hypothesis.
    Active,
    /// Switched off by config (Table V).
    Disabled,
    /// Enabled but some hypothesis lacked its input, so dropped for all of them.
    Unavailable,
}

/// Status of the three terms of Eq. 6 at one verification.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TermStatuses {
    /// `p̂_q`.
    pub progress: TermStatus,
    /// `-lambda_c e_q`.
    pub visual: TermStatus,
    /// `-lambda_m [tau_m - m_q]_+ / tau_m`.
    pub motion: TermStatus,
}

/// One scored hypothesis (Eq. 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HypothesisScore {
    /// Which hypothesis.
    pub revision: Revision,
    /// `p̂_q = R(o_t, ô_{t,H}, l)` as given (`None` = unavailable).
    pub predicted_progress: Option<f64>,
    /// `e_q = max_v MSE(o_t^v, ô_{t,1}^v)` (`None` = no first frame given).
    pub visual_discrepancy: Option<f64>,
    /// `m_q`, the maximum arm displacement in the predicted chunk.
    pub motion: f64,
    /// The progress contribution `p̂_q` if the term is active.
    pub progress_term: Option<f64>,
    /// The visual contribution `-lambda_c e_q` if the term is active.
    pub visual_term: Option<f64>,
    /// The motion contribution `-lambda_m [tau_m - m_q]_+ / tau_m` if the term is active.
    pub motion_term: Option<f64>,
    /// `J_q`, the sum of the active contributions.
    pub score: f64,
}

/// Hypothesis verification (§III-C) at one recovery step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VerificationRecord {
    /// Which terms entered the scores.
    pub terms: TermStatuses,
    /// One score per requested hypothesis, in request order.
    pub hypotheses: Vec<HypothesisScore>,
}

/// How the committed hypothesis was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChoiceBasis {
    /// No recovery at this step: the nominal Continue.
    Nominal,
    /// Argmax of `J_q` over the generated hypotheses.
    Verified,
    /// Recovery ran but only one hypothesis was available (e.g. `{C}`, or `{C, P}`
    /// without an anchor); it is committed without generating or scoring.
    OnlyCandidate,
    /// Verification disabled (Table III (iii)): Prefix if an anchor exists, else Reset.
    Unverified,
}

/// The trigger state after the commit (what the next step starts from).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PostCommit {
    /// `P` after the after-recovery policies.
    pub accumulated_progress: f64,
    /// `P*` after the after-recovery policies.
    pub peak_progress: f64,
    /// `s` after the after-recovery policies.
    pub stagnation_steps: u32,
    /// `k` after the after-recovery policies.
    pub peak_stall_steps: u32,
    /// Chunks in the cache once the chosen revision is applied and the new chunk written.
    pub cache_chunks: usize,
    /// Decision steps still blocked by a cool-down.
    pub cooldown_remaining: u32,
}

/// Everything decided at one chunk boundary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// Decision step `t`: chunks executed so far, i.e. the episode index of the chunk about
    /// to be generated.
    pub step: u64,
    /// Chunks in the cache before the decision.
    pub cache_chunks: usize,
    /// `p_{t-1}` as given (`None` = unavailable).
    pub progress: Option<f64>,
    /// `P`, accumulated progress after `p_{t-1}` (Eq. 3).
    pub accumulated_progress: f64,
    /// `P*` before this step's update (what `k` compares against).
    pub peak_progress_before: f64,
    /// `P*` after this step's update.
    pub peak_progress: f64,
    /// `s`.
    pub stagnation_steps: u32,
    /// `k`.
    pub peak_stall_steps: u32,
    /// `z = [s >= N_s or k >= N_k]` (0 when progress is unavailable).
    pub stagnant: bool,
    /// `g`, the admissibility gate over the executed chunk `a_{t-1}`.
    pub admissible: bool,
    /// `M_b`, `G_b` per arm over `a_{t-1}`.
    pub arms: Vec<ArmMotion>,
    /// The arms with `M_b > tau_a` and `G_b > tau_g`: those that close the gate (`g = 0`
    /// exactly when this is not empty).
    #[serde(default)]
    pub blocking_arms: Vec<String>,
    /// Whether recovery ran (`r_t = 1`).
    pub triggered: bool,
    /// What made `z = 1` (or `every_step` without the trigger); kept when a skip reason
    /// then blocked recovery, so a deferral shows what it deferred.
    pub trigger_causes: Vec<TriggerCause>,
    /// Why it did not run although `z = 1` or the progress was missing.
    pub skip_reasons: Vec<SkipReason>,
    /// Interventions used in the episode, this step included.
    pub interventions_used: u32,
    /// The budget, `None` when it does not bind (every-step mode by default).
    pub interventions_budget: Option<u32>,
    /// Anchor retrieval, when recovery ran and Prefix is enabled.
    pub anchor: Option<AnchorRecord>,
    /// The hypotheses the server was asked to generate (empty when none).
    pub hypotheses_requested: Vec<Revision>,
    /// Scores, when hypotheses were generated.
    pub verification: Option<VerificationRecord>,
    /// The committed hypothesis.
    pub choice: Revision,
    /// How it was chosen.
    pub choice_basis: ChoiceBasis,
    /// The state the next step starts from.
    pub after: PostCommit,
}
