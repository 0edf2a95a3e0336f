//! Validated domain types: what the server works with after a request passed validation,
//! and what it produces before it is turned back into wire messages.
//!
//! These types carry no tensors and depend on no model crate, so the engine crates and the
//! server can share them without pulling in candle. Images are decoded `image::RgbImage`s.
//! The controller's plain enums (policies, measures, statuses) are fare-controller's own types,
//! re-exported: that crate is pure (std + serde), so depending on it costs nothing, and the wire
//! and the controller cannot drift apart.

use std::sync::Arc;

use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use fare_controller::{
    CandidateStatus, CounterPolicy, DisplacementMeasure, GripperMeasure, PeakPolicy,
    PrefixProgressPolicy, ResetProgressPolicy, TermStatus,
};

/// An error naming the offending request field, e.g.
/// `observation.keyframes[2].views[1].height: expected 128, got 120`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    /// The field path, in the request's proto field names with indices.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl FieldError {
    /// Builds an error for `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// One camera the server expects, in camera order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Camera name, e.g. `cam_high`.
    pub name: String,
    /// Expected height in pixels.
    pub height: u32,
    /// Expected width in pixels.
    pub width: u32,
}

/// What a valid observation must look like: the cameras and the chunk shape. The server
/// sets the two counts per step from what the previous response asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObservationSpec {
    /// Cameras in order; every keyframe has one view per camera.
    pub cameras: Vec<CameraSpec>,
    /// Keyframes in this observation when it is not the first.
    pub keyframes_per_chunk: usize,
    /// T of the executed action chunk.
    pub actions_per_chunk: usize,
    /// C of every action chunk.
    pub action_channels: usize,
    /// Accept views at other sizes than their camera's (the encoder resizes them as
    /// LingBot-VA does); the websocket front end's sessions, whose clients send the
    /// simulator's size.
    pub any_view_size: bool,
}

/// Which observation of an episode is being validated: the initial frame has one keyframe
/// and no actions, later ones a full chunk of keyframes and the executed actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObservationKind {
    /// The first observation of a session (or the first after a server-side reset).
    Initial,
    /// An observation at a chunk boundary after at least one chunk was sent.
    ChunkBoundary,
}

/// The decoded views of all cameras at one instant, in camera order.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    /// One RGB image per camera.
    pub views: Vec<RgbImage>,
    /// Capture time in seconds on the client's clock.
    pub capture_time_s: f64,
}

/// Actions as a flat time-major array with its shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// Values, element (t, c) at `t * channels + c`, robot units.
    pub data: Vec<f32>,
    /// T.
    pub steps: usize,
    /// C.
    pub channels: usize,
}

impl ActionChunk {
    /// The actions of step `t` (all channels). Panics only on an out-of-range `t`,
    /// which callers avoid by iterating `0..steps`.
    pub fn step(&self, t: usize) -> &[f32] {
        &self.data[t * self.channels..(t + 1) * self.channels]
    }
}

/// A validated observation at a chunk boundary.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Keyframes, oldest first; the last is the current observation o_t. Shared because the
    /// progress estimator, the engine, the controller and the trace all read them.
    pub keyframes: Arc<Vec<Keyframe>>,
    /// What the robot executed for the previous chunk (None on the initial frame).
    pub executed_actions: Option<ActionChunk>,
    /// The measured robot state over the previous chunk (one row per executed step, in the
    /// action layout), if the client sent it; FaRe's motion measures read it instead of
    /// `executed_actions` when present.
    pub robot_state: Option<ActionChunk>,
    /// Client-reported progress p_t in [-1, 1], if any.
    pub client_progress: Option<f32>,
    /// The chunk index the client expects the response to carry, if it said.
    pub expected_chunk_index: Option<u64>,
}

impl Observation {
    /// The current observation o_t: the last keyframe (validation guarantees one exists).
    pub fn current(&self) -> &Keyframe {
        self.keyframes
            .last()
            .expect("a validated observation has at least one keyframe")
    }
}

pub use fare_controller::settings::HypothesisKind;

pub use fare_controller::settings::FareOverrides;

/// How the committed hypothesis was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChoiceBasis {
    /// No recovery: the nominal Continue.
    #[default]
    Nominal,
    /// Argmax of J.
    Verified,
    /// Only one hypothesis was available.
    OnlyCandidate,
    /// Verification disabled.
    Unverified,
}

/// Status of the three terms of J at one verification.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScoreTerms {
    /// p^.
    pub progress: TermStatus,
    /// -lambda_c e.
    pub visual: TermStatus,
    /// -lambda_m [tau_m - m]_+ / tau_m.
    pub motion: TermStatus,
}

/// The controller state after a commit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PostCommit {
    /// P.
    pub accumulated_progress: f32,
    /// P*.
    pub peak_progress: f32,
    /// s.
    pub stagnation_steps: u32,
    /// k.
    pub peak_stall_steps: u32,
    /// Cache chunks after the commit (including the new chunk).
    pub cache_chunks: u64,
    /// Cool-down steps left.
    pub cooldown_remaining: u32,
}

/// A validated CreateSession request.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRequest {
    /// The instruction (non-empty, trimmed).
    pub instruction: String,
    /// The session's seed.
    pub seed: u64,
    /// Goal observation for the `goal` progress backend, if given.
    pub goal: Option<Keyframe>,
    /// FaRe overrides for this session.
    pub fare: FareOverrides,
    /// Per-session master switch (None: the server's setting).
    pub fare_enabled: Option<bool>,
    /// Views of any size (see [`ObservationSpec::any_view_size`]).
    pub any_view_size: bool,
}

/// Why the trigger fired.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TriggerReason {
    /// Not triggered.
    #[default]
    None,
    /// s_t >= N_s.
    Stagnation,
    /// k_t >= N_k.
    PeakStall,
    /// Both.
    Both,
    /// Trigger ablated: recovery considered every step.
    Always,
}

/// Why recovery was skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    /// No valid progress estimate.
    NoValidProgress,
    /// Intervention budget spent.
    BudgetSpent,
    /// Deferred: an arm is mid-grasp.
    Inadmissible,
    /// FaRe disabled for the session.
    Disabled,
    /// First observation of the episode.
    FirstObservation,
    /// In the cool-down after a recovery.
    Cooldown,
}

/// Admissibility inputs of one arm over the executed chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmMotion {
    /// Arm name.
    pub arm: String,
    /// M: end-effector displacement (metres).
    pub displacement: f32,
    /// G: gripper variation.
    pub gripper_variation: f32,
    /// M > tau_a and G > tau_g.
    pub blocks: bool,
}

/// One anchor candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorCandidate {
    /// Candidate cache position i.
    pub index: u64,
    /// d_i (None: not computed, the index constraints failed first).
    pub distance: Option<f32>,
    /// d_i <= tau_v.
    pub within_threshold: bool,
    /// Episode chunk index at which it was generated.
    pub step: u64,
    /// p_i.
    pub progress: Option<f32>,
    /// What became of it.
    pub status: CandidateStatus,
}

/// One scored hypothesis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HypothesisScore {
    /// Which hypothesis.
    pub hypothesis: HypothesisKind,
    /// p^ (None: no imagined progress).
    pub predicted_progress: Option<f32>,
    /// e (None: first frame not decoded).
    pub visual_discrepancy: Option<f32>,
    /// m.
    pub motion: f32,
    /// J.
    pub score: f32,
    /// Chunks kept in its cache before o_t is added.
    pub kept_chunks: u64,
    /// p^ contribution, if active.
    pub progress_term: Option<f32>,
    /// -lambda_c e contribution, if active.
    pub visual_term: Option<f32>,
    /// Motion contribution, if active.
    pub motion_term: Option<f32>,
}

/// The controller's decision record for one step (mirrors `fare.v1.DecisionRecord`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// p_t (None: no valid estimate).
    pub progress: Option<f32>,
    /// Backend that gave p_t.
    pub progress_backend: String,
    /// P_t.
    pub accumulated_progress: f32,
    /// P*.
    pub peak_progress: f32,
    /// s_t.
    pub stagnation_steps: u32,
    /// k_t.
    pub peak_stall_steps: u32,
    /// z_t.
    pub stagnating: bool,
    /// g_t.
    pub admissible: bool,
    /// Per-arm admissibility inputs.
    pub arms: Vec<ArmMotion>,
    /// Whether recovery was attempted.
    pub triggered: bool,
    /// Why.
    pub trigger_reason: TriggerReason,
    /// Why recovery was skipped.
    pub skip_reasons: Vec<SkipReason>,
    /// beta_t.
    pub beta: Option<u64>,
    /// Anchor candidates with d_i.
    pub anchor_candidates: Vec<AnchorCandidate>,
    /// i*.
    pub anchor: Option<u64>,
    /// Scored hypotheses.
    pub hypotheses: Vec<HypothesisScore>,
    /// The committed hypothesis.
    pub choice: HypothesisKind,
    /// Interventions so far, including this step.
    pub interventions: u32,
    /// Free-text notes.
    pub notes: Vec<String>,
    /// Decision step t.
    pub step: u64,
    /// Cache chunks before the decision.
    pub cache_chunks_before: u64,
    /// P* before this step's update.
    pub peak_progress_before: f32,
    /// The intervention budget, when it binds.
    pub interventions_budget: Option<u32>,
    /// How the choice was made.
    pub choice_basis: ChoiceBasis,
    /// Hypotheses asked for.
    pub hypotheses_requested: Vec<HypothesisKind>,
    /// Score-term statuses, when hypotheses were scored.
    pub score_terms: Option<ScoreTerms>,
    /// Cache position of the chunk about to be generated (anchor search).
    pub anchor_current_position: Option<u64>,
    /// Why p_t is absent, when it is.
    pub progress_invalid_reason: String,
    /// The state after the commit.
    pub after: Option<PostCommit>,
}

impl DecisionRecord {
    /// The record of a step where recovery was not considered at all (no progress yet, or
    /// FaRe disabled): Continue, with the given skip reasons.
    pub fn continue_only(progress_backend: &str, skip_reasons: Vec<SkipReason>) -> Self {
        Self {
            progress: None,
            progress_backend: progress_backend.to_owned(),
            accumulated_progress: 0.0,
            peak_progress: 0.0,
            stagnation_steps: 0,
            peak_stall_steps: 0,
            stagnating: false,
            admissible: true,
            arms: Vec::new(),
            triggered: false,
            trigger_reason: TriggerReason::None,
            skip_reasons,
            beta: None,
            anchor_candidates: Vec::new(),
            anchor: None,
            hypotheses: Vec::new(),
            choice: HypothesisKind::Continue,
            interventions: 0,
            notes: Vec::new(),
            step: 0,
            cache_chunks_before: 0,
            peak_progress_before: 0.0,
            interventions_budget: None,
            choice_basis: ChoiceBasis::Nominal,
            hypotheses_requested: Vec::new(),
            score_terms: None,
            anchor_current_position: None,
            progress_invalid_reason: String::new(),
            after: None,
        }
    }
}

/// Where the time of a step went, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Decode, validation, VAE encode and cache construction.
    pub encode_ms: f64,
    /// Generation and commit.
    pub model_ms: f64,
    /// Progress wait beyond the overlap with generation.
    pub progress_ms: f64,
    /// Queue waits.
    pub queue_ms: f64,
    /// Arrival to response.
    pub total_ms: f64,
}

/// The result of one step, before it becomes a `fare.v1.StepResponse`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepOutput {
    /// Session id.
    pub session_id: String,
    /// Chunk index.
    pub chunk_index: u64,
    /// The action chunk.
    pub actions: ActionChunk,
    /// The decision record.
    pub decision: DecisionRecord,
    /// Timing.
    pub timing: Timing,
    /// Chunk segments in the committed cache after the step.
    pub cache_chunks: u64,
    /// Bytes of the committed cache after the step.
    pub cache_bytes: u64,
    /// Steps of the pinned latent frame left out of `actions`.
    pub pinned_steps: u32,
    /// The pinned frame's steps as the model holds them (robot units, `pinned_steps` x
    /// channels; empty when not pinned): not actions to execute. LingBot-VA's websocket
    /// replies carry them as latent frame 0 of the first chunk.
    #[serde(default)]
    pub pinned_actions: Vec<f32>,
    /// Keyframes the next observation must carry.
    pub next_keyframes: u32,
    /// Executed-action steps the next observation must carry.
    pub next_action_steps: u32,
    /// This is the response of an earlier request sent again (a retry of the chunk just
    /// committed with the same observation); nothing was recomputed or committed.
    #[serde(default)]
    pub replayed: bool,
}
