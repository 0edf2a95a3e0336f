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
    CounterPolicy, DisplacementMeasure, GripperMeasure, PeakPolicy, PrefixProgressPolicy,
    ResetProgressPolicy,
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

/// Actions as a flat time-major array with its shape (`data[t * channels + c]`, robot
/// units): fare-controller's own type, so the wire, the session loop and the controller
/// share one action chunk.
pub use fare_controller::ActionChunk;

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

/// Why the FaRe controller did not run at a step at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NotRun {
    /// The episode's first observation: nothing was executed yet.
    FirstObservation,
    /// FaRe is off for the session (`fare.enabled = false`, or the session's switch).
    Disabled,
}

/// What was decided at one step, as the server reports it: fare-controller's own
/// [`fare_controller::DecisionRecord`] when the controller ran, and what only the server
/// knows (which progress backend answered, why p_t is missing, how many chunks each
/// hypothesis kept). fare-proto converts it straight to `fare.v1.DecisionRecord`; traces and
/// the websocket front end store it as it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepDecision {
    /// Decision step t: the chunk this step produced.
    pub step: u64,
    /// p_t as the server received it (None: no valid estimate).
    pub progress: Option<f64>,
    /// The backend that gave p_t, or failed to.
    pub progress_backend: String,
    /// Why p_t is absent, when it is.
    pub progress_invalid_reason: String,
    /// Why the controller did not run (empty when it ran).
    pub not_run: Vec<NotRun>,
    /// The controller's record of the step, when it ran.
    pub record: Option<fare_controller::DecisionRecord>,
    /// Chunks each scored hypothesis kept, in the order of the record's scores.
    pub kept_chunks: Vec<u64>,
    /// Free-text notes from whoever decided (the wire adds the ones its skip reasons and
    /// dropped score terms call for).
    pub notes: Vec<String>,
}

impl StepDecision {
    /// A step at which the controller did not run: Continue, for the reasons given.
    pub fn not_run(step: u64, progress_backend: &str, not_run: Vec<NotRun>) -> Self {
        Self {
            step,
            progress: None,
            progress_backend: progress_backend.to_owned(),
            progress_invalid_reason: String::new(),
            not_run,
            record: None,
            kept_chunks: Vec::new(),
            notes: Vec::new(),
        }
    }

    /// Whether recovery ran (`r_t = 1`).
    pub fn triggered(&self) -> bool {
        self.record.as_ref().is_some_and(|r| r.triggered)
    }

    /// The committed revision (Continue when the controller did not run).
    pub fn choice(&self) -> fare_controller::Revision {
        self.record
            .as_ref()
            .map_or(fare_controller::Revision::Continue, |r| r.choice)
    }

    /// Interventions used so far, this step included (0 before the controller ran).
    pub fn interventions(&self) -> u32 {
        self.record.as_ref().map_or(0, |r| r.interventions_used)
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
    /// What was decided.
    pub decision: StepDecision,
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
