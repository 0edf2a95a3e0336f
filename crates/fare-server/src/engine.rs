//! The engine boundary: what the session loop asks of the model, the controller and the
//! progress estimator. The gRPC layer never sees tensors; it holds session ids and talks to
//! a session actor (`session/mod.rs`), which drives these traits.
//!
//! # The step, and who does what
//! For each observation the session actor runs (see `session::SessionActor::step`):
//! 1. validate + decode the images (server, on the blocking pool);
//! 2. [`Engine::ingest`]: VAE-encode the keyframes and run cache construction for the executed
//!    chunk **on a branch** (the committed session is untouched until step 6);
//! 3. [`ProgressSource::executed`] (async) for p_t, while, when `speculative_continue` is
//!    on, [`Engine::generate`] already produces the Continue hypothesis from the branch;
//! 4. [`Controller::decide`]: Continue, commit one hypothesis directly (no verification), or
//!    verify a set of hypotheses (staged in the controller, not yet its state);
//! 5. generate the remaining hypotheses from the same branch (concurrently), decode their
//!    imagined first and last frames ([`Engine::imagined_views`]), ask
//!    [`ProgressSource::imagined`] for p^, and let [`Controller::choose`] pick one;
//! 6. [`Engine::commit`] installs the branch plus the chosen candidate, then
//!    [`Controller::commit`] makes the decided step the controller's (and at chunk 0 the
//!    progress episode starts on o_0). Any failure before this point leaves the session
//!    exactly as it was ([`Controller::abort`]);
//! 7. respond with the actions and [`Controller::record`], and with what the next
//!    observation must carry ([`Engine::next_observation`]: after a pinned chunk, one latent
//!    frame fewer of keyframes and executed steps; see fare-episode).
//!
//! # Determinism
//! Noise must be a function of the session seed and a [`NoiseKey`] (chunk index, hypothesis),
//! never of a shared sequential RNG: then speculation, concurrency between sessions and the
//! order in which hypotheses are generated cannot change any output.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use fare_proto::domain::{
    ActionChunk, CameraSpec, HypothesisKind, Keyframe, Observation, ObservationSpec, StepDecision,
};
use image::RgbImage;

use crate::config::{ArmLayout, Config, FareSettings, HypothesisNoise};
use crate::error::EngineError;

/// How GetServerInfo names the architecture.
pub const MODEL_FAMILY: &str = "lingbot-va (WanTransformer3DModel)";

/// What the next observation of a session must carry.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NextObservation {
    /// Keyframes (1: the initial frame).
    pub keyframes: usize,
    /// Steps of its executed actions (0: none, the initial frame).
    pub action_steps: usize,
}

impl NextObservation {
    /// Before the initial frame: one keyframe, no actions.
    pub const INITIAL: NextObservation = NextObservation {
        keyframes: 1,
        action_steps: 0,
    };
}

/// A boxed, sendable future (the async parts of the boundary are object-safe).
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// One action channel's meaning.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActionChannelInfo {
    /// Name, e.g. `left_x`.
    pub name: String,
    /// Arm.
    pub arm: String,
    /// `position`, `quaternion` or `gripper`.
    pub kind: String,
}

/// The model as GetServerInfo describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelDescription {
    /// `preset:small`, `dir:/models/x`.
    pub source: String,
    /// Architecture family.
    pub family: String,
    /// Layers (0 when unknown because the engine is not built).
    pub layers: u32,
    /// Width.
    pub width: u32,
    /// Heads.
    pub heads: u32,
    /// Video steps.
    pub video_steps: u32,
    /// Action steps.
    pub action_steps: u32,
    /// Video guidance.
    pub guidance: f32,
    /// Device.
    pub device: String,
    /// Attention window (the cache holds attn_window / 2 chunks).
    pub attn_window: u32,
    /// Padded text length.
    pub text_len: u32,
    /// K/V bytes one completed chunk adds to a cache (0 when unknown).
    pub kv_bytes_per_chunk: u64,
    /// Latent canvas height.
    pub latent_height: u32,
    /// Latent canvas width.
    pub latent_width: u32,
}

/// What the engine expects and produces: cameras, action layout, chunk shape, model.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineInfo {
    /// Cameras in order.
    pub cameras: Vec<CameraSpec>,
    /// The arms (channel indices into an action step).
    pub arms: Vec<ArmLayout>,
    /// Every channel of an action step, in order.
    pub channels: Vec<ActionChannelInfo>,
    /// Latent frames per chunk.
    pub frame_chunk_size: u32,
    /// Actions per latent frame.
    pub action_per_frame: u32,
    /// Keyframes per observation after an ordinary (unpinned) chunk.
    pub keyframes_per_chunk: u32,
    /// Video frames per latent frame (the VAE's temporal compression, 4).
    pub temporal_compression: u32,
    /// The model.
    pub model: ModelDescription,
}

impl EngineInfo {
    /// Engine info from the configuration alone: cameras, layouts and the chunk procedure
    /// (the model's sizes are filled in by the engine that loads it).
    pub fn from_config(cfg: &Config) -> EngineInfo {
        let run = &cfg.model.run;
        EngineInfo {
            cameras: cfg.cameras.views.clone(),
            arms: cfg.actions.arms.clone(),
            channels: EngineInfo::channels_from_arms(&cfg.actions.arms, cfg.actions.channels),
            frame_chunk_size: run.frame_chunk_size as u32,
            action_per_frame: run.action_per_frame as u32,
            keyframes_per_chunk: cfg.keyframes_per_chunk() as u32,
            temporal_compression: cfg.cameras.temporal_compression,
            model: ModelDescription {
                source: cfg.model.source_label(),
                family: MODEL_FAMILY.into(),
                layers: 0,
                width: 0,
                heads: 0,
                video_steps: run.video_steps as u32,
                action_steps: run.action_steps as u32,
                guidance: run.guidance as f32,
                device: cfg.model.device.clone(),
                attn_window: run.attn_window as u32,
                text_len: run.text_len as u32,
                kv_bytes_per_chunk: 0,
                latent_height: run.lat_h as u32,
                latent_width: run.lat_w as u32,
            },
        }
    }

    /// Actions per chunk (T).
    pub fn actions_per_chunk(&self) -> usize {
        self.frame_chunk_size as usize * self.action_per_frame as usize
    }

    /// Action steps of a pinned chunk's pinned latent frame (left out of its response).
    pub fn pinned_action_steps(&self) -> usize {
        self.action_per_frame as usize
    }

    /// Keyframes of the observation after a pinned chunk: its latent frames but the pinned
    /// one, times the temporal compression.
    pub fn keyframes_after_pinned_chunk(&self) -> usize {
        (self.frame_chunk_size as usize).saturating_sub(1) * self.temporal_compression as usize
    }

    /// What the observation after a chunk must carry: after a pinned chunk one latent frame
    /// fewer of keyframes and of executed actions.
    pub fn next_after(&self, pinned: bool) -> NextObservation {
        if pinned {
            NextObservation {
                keyframes: self.keyframes_after_pinned_chunk(),
                action_steps: self.actions_per_chunk() - self.pinned_action_steps(),
            }
        } else {
            NextObservation {
                keyframes: self.keyframes_per_chunk as usize,
                action_steps: self.actions_per_chunk(),
            }
        }
    }

    /// What a valid observation looks like.
    pub fn observation_spec(&self) -> ObservationSpec {
        ObservationSpec {
            cameras: self.cameras.clone(),
            keyframes_per_chunk: self.keyframes_per_chunk as usize,
            actions_per_chunk: self.actions_per_chunk(),
            action_channels: self.channels.len(),
            any_view_size: false,
        }
    }

    /// Channel descriptions for an arm layout: `<arm>_x|y|z`, `<arm>_qw|qx|qy|qz`, `<arm>_gripper`.
    /// Channels not covered by an arm are named `channel_<i>` with kind `other`.
    pub fn channels_from_arms(arms: &[ArmLayout], channels: usize) -> Vec<ActionChannelInfo> {
        let mut out: Vec<ActionChannelInfo> = (0..channels)
            .map(|i| ActionChannelInfo {
                name: format!("channel_{i}"),
                arm: String::new(),
                kind: "other".into(),
            })
            .collect();
        for arm in arms {
            let mut set = |ch: usize, suffix: &str, kind: &str| {
                if let Some(c) = out.get_mut(ch) {
                    *c = ActionChannelInfo {
                        name: format!("{}_{suffix}", arm.name),
                        arm: arm.name.clone(),
                        kind: kind.into(),
                    };
                }
            };
            for (ch, s) in arm.position.iter().zip(["x", "y", "z"]) {
                set(*ch, s, "position");
            }
            // RoboTwin (SAPIEN) poses store quaternions as w, x, y, z.
            for (ch, s) in arm.quaternion.iter().zip(["qw", "qx", "qy", "qz"]) {
                set(*ch, s, "quaternion");
            }
            set(arm.gripper, "gripper", "gripper");
        }
        out
    }
}

/// Everything the engine needs to open a session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// Server-assigned id.
    pub id: String,
    /// Instruction.
    pub instruction: String,
    /// Seed of the session's noise.
    pub seed: u64,
    /// Goal observation, if given.
    pub goal: Option<Arc<Keyframe>>,
    /// FaRe settings in effect (server settings plus overrides; `enabled` included).
    pub fare: FareSettings,
}

/// Identifies the noise of one generation: same seed and key, same noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct NoiseKey {
    /// The chunk being generated.
    pub chunk_index: u64,
    /// The hypothesis being generated.
    pub hypothesis: HypothesisKind,
}

impl NoiseKey {
    /// The noise key of hypothesis `h` at `chunk_index` under `fare.hypothesis_noise`.
    pub fn new(policy: HypothesisNoise, chunk_index: u64, h: HypothesisKind) -> NoiseKey {
        NoiseKey {
            chunk_index,
            hypothesis: match policy {
                HypothesisNoise::Shared => HypothesisKind::Continue,
                HypothesisNoise::PerHypothesis => h,
            },
        }
    }
}

/// Which cache a hypothesis generates from: FaRe's revision of the causal history.
pub use fare_controller::Revision;

/// What the controller decided for this step: `Commit(Continue)` on the nominal path,
/// `Commit(q)` without verification, `Verify(list)` (Continue first) to generate, score and
/// commit the best.
pub use fare_controller::Plan;

/// What a generated hypothesis looks like to the controller and the client.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateSummary {
    /// Which hypothesis.
    pub plan: Revision,
    /// The action chunk for the robot, [steps, channels], robot units: the chunk without
    /// its pinned latent frame's steps when the chunk is pinned.
    pub actions: ActionChunk,
    /// Chunk segments its cache keeps before this chunk's writes.
    pub kept_chunks: u64,
    /// Steps of the pinned latent frame left out of `actions` (0 when not pinned).
    pub pinned_steps: u32,
    /// The leading steps of `actions` that m_q is taken over (`fare.score_horizon`).
    pub scored_steps: u32,
    /// The pinned frame's steps in robot units (`pinned_steps` x channels; empty when not
    /// pinned): not for the robot; see [`fare_proto::domain::StepOutput::pinned_actions`].
    pub pinned_actions: Vec<f32>,
}

impl CandidateSummary {
    /// The steps m_q is taken over: the first [`Self::scored_steps`] of `actions`.
    pub fn scored_actions(&self) -> ActionChunk {
        let steps = (self.scored_steps as usize).min(self.actions.steps);
        ActionChunk {
            data: self.actions.data[..steps * self.actions.channels].to_vec(),
            steps,
            channels: self.actions.channels,
        }
    }
}

/// Decoded imagined frames of a candidate, for verification.
#[derive(Debug, Clone, PartialEq)]
pub struct ImaginedViews {
    /// ô_{t,1}: the first imagined frame, one image per camera (for e_q).
    pub first: Vec<RgbImage>,
    /// ô_{t,H}: the imagined frame at the scoring horizon (`fare.score_horizon`), one image
    /// per camera (for p^_q).
    pub horizon: Vec<RgbImage>,
}

/// The committed cache after a step (fare-episode's type: what an episode's cache holds).
pub use fare_episode::CacheStats;

/// The model side of the boundary: owns the weights; per-session state is passed in.
///
/// All methods are blocking (tensor work) and are only called from the engine pool, never
/// on the async runtime. `&self` is shared by every session.
pub trait Engine: Send + Sync + 'static {
    /// The committed per-session state: KV cache, VAE stream, text embedding, history.
    type Session: Send + 'static;
    /// The session plus one ingested observation, immutable; hypotheses generate from it
    /// concurrently (snapshot semantics: O(1) to make, no tensor copies).
    type Branch: Send + Sync + 'static;
    /// One generated hypothesis with its cache writes (not yet visible to the session).
    type Candidate: Send + 'static;

    /// Cameras, layouts, model description.
    fn info(&self) -> &EngineInfo;
    /// Loads or generates weights and runs a warm-up pass. Health says SERVING after it.
    fn warm_up(&self) -> Result<(), EngineError>;
    /// Opens a session (encodes the instruction, prepares the goal).
    fn open_session(&self, spec: &SessionSpec) -> Result<Self::Session, EngineError>;
    /// Encodes the observation and runs cache construction with its executed chunk on a
    /// branch; `session` is not modified.
    fn ingest(
        &self,
        session: &Self::Session,
        obs: &Observation,
    ) -> Result<Self::Branch, EngineError>;
    /// Generates one hypothesis from the branch with the noise of `noise`.
    fn generate(
        &self,
        branch: &Self::Branch,
        plan: Revision,
        noise: NoiseKey,
    ) -> Result<Self::Candidate, EngineError>;
    /// The candidate's actions and cache shape.
    fn summary<'c>(&self, candidate: &'c Self::Candidate) -> &'c CandidateSummary;
    /// Decodes the candidate's first and last imagined frames (VAE decode), for verification.
    fn imagined_views(&self, candidate: &Self::Candidate) -> Result<ImaginedViews, EngineError>;
    /// Makes the branch and the chosen candidate the session's committed state.
    fn commit(
        &self,
        session: &mut Self::Session,
        branch: Arc<Self::Branch>,
        candidate: Self::Candidate,
    ) -> Result<CacheStats, EngineError>;
    /// The committed cache's size.
    fn cache_stats(&self, session: &Self::Session) -> CacheStats;
    /// What the session's next observation must carry (keyframes, executed steps). The
    /// default: one keyframe before the first step, then the full chunk every time.
    fn next_observation(&self, session: &Self::Session) -> NextObservation {
        if self.cache_stats(session).chunks == 0 {
            NextObservation::INITIAL
        } else {
            self.info().next_after(false)
        }
    }
}

/// A progress estimate: valid with a value in [-1, 1], or invalid with the reason. A progress
/// failure never fails a step; the controller treats it as "no valid progress".
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum ProgressEstimate {
    /// A value.
    Valid {
        /// p in [-1, 1].
        value: f32,
        /// Backend name.
        backend: String,
    },
    /// No value.
    Invalid {
        /// Backend name.
        backend: String,
        /// Why (timeout, unparsable answer, no goal, backend none, ...).
        reason: String,
    },
}

impl ProgressEstimate {
    /// The value when valid.
    pub fn value(&self) -> Option<f32> {
        match self {
            Self::Valid { value, .. } => Some(*value),
            Self::Invalid { .. } => None,
        }
    }

    /// The backend name.
    pub fn backend(&self) -> &str {
        match self {
            Self::Valid { backend, .. } | Self::Invalid { backend, .. } => backend,
        }
    }

    /// An invalid estimate.
    pub fn invalid(backend: &str, reason: impl Into<String>) -> Self {
        Self::Invalid {
            backend: backend.to_owned(),
            reason: reason.into(),
        }
    }
}

/// The inputs of p_t = R(o_t, o_{t+1}, l) for the executed chunk.
#[derive(Debug, Clone)]
pub struct ExecutedQuery {
    /// The chunk just executed.
    pub chunk_index: u64,
    /// The observation before the chunk ran (the previous o_t).
    pub before: Arc<Keyframe>,
    /// The observation after it (the new o_t).
    pub after: Arc<Keyframe>,
    /// The client-reported value, if any.
    pub client_progress: Option<f32>,
}

/// The inputs of p^_q = R(o_t, ô_{t,H}, l) for one hypothesis.
#[derive(Debug, Clone)]
pub struct ImaginedQuery {
    /// Which hypothesis.
    pub hypothesis: HypothesisKind,
    /// o_t.
    pub current: Arc<Keyframe>,
    /// The last imagined frame, one image per camera.
    pub imagined: Arc<Vec<RgbImage>>,
}

/// A session's progress estimator (both roles). Async: it may call a remote model.
pub trait ProgressSource: Send + Sync {
    /// Called once with the episode's first observation o_0, before any estimate (GRM's
    /// reference start image, the goal backend's d_0).
    fn start_episode(&self, _first: Arc<Keyframe>) {}
    /// Backend name of the executed role.
    fn executed_backend(&self) -> &str;
    /// Backend name of the imagined role.
    fn imagined_backend(&self) -> &str;
    /// p_t for the executed chunk.
    fn executed(&self, query: ExecutedQuery) -> BoxFuture<'_, ProgressEstimate>;
    /// p^ for several hypotheses at once (one deadline for the batch), in query order.
    fn imagined(&self, queries: Vec<ImaginedQuery>) -> BoxFuture<'_, Vec<ProgressEstimate>>;
}

/// Makes a session's progress estimator (the `goal` backend needs the session's goal).
pub trait ProgressFactory: Send + Sync + 'static {
    /// Backend names per role, as configured.
    fn backends(&self) -> (String, String);
    /// The estimator for one session.
    fn for_session(&self, spec: &SessionSpec) -> Result<Arc<dyn ProgressSource>, EngineError>;
}

/// Makes a session's FaRe controller. It sits beside [`ProgressFactory`], not inside
/// [`Engine`]: the engine is about the model, and the controller never sees a tensor.
pub trait ControllerFactory: Send + Sync + 'static {
    /// A fresh controller for one session (`spec.fare` holds its settings, overrides
    /// applied and validated).
    fn for_session(&self, spec: &SessionSpec) -> Result<Box<dyn Controller>, EngineError>;
}

/// The `none` backend for both roles: every estimate is invalid, so recovery never triggers.
/// (This is the real `none` semantics, not a stand-in.)
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

/// The name of the `none` backend.
const NONE_BACKEND: &str = "none";

impl ProgressSource for NoProgress {
    fn executed_backend(&self) -> &str {
        NONE_BACKEND
    }
    fn imagined_backend(&self) -> &str {
        NONE_BACKEND
    }
    fn executed(&self, _query: ExecutedQuery) -> BoxFuture<'_, ProgressEstimate> {
        Box::pin(async { ProgressEstimate::invalid(NONE_BACKEND, "progress backend is none") })
    }
    fn imagined(&self, queries: Vec<ImaginedQuery>) -> BoxFuture<'_, Vec<ProgressEstimate>> {
        Box::pin(async move {
            queries
                .iter()
                .map(|_| ProgressEstimate::invalid(NONE_BACKEND, "progress backend is none"))
                .collect()
        })
    }
}

impl ProgressFactory for NoProgress {
    fn backends(&self) -> (String, String) {
        (NONE_BACKEND.into(), NONE_BACKEND.into())
    }
    fn for_session(&self, _spec: &SessionSpec) -> Result<Arc<dyn ProgressSource>, EngineError> {
        Ok(Arc::new(NoProgress))
    }
}

/// The inputs of one decision.
#[derive(Debug)]
pub struct StepInput<'a> {
    /// The chunk this step produces (0 for the initial frame).
    pub chunk_index: u64,
    /// The validated observation (keyframes, executed actions).
    pub observation: &'a Observation,
    /// p_t (invalid on the initial frame).
    pub progress: &'a ProgressEstimate,
    /// Chunk segments of the committed cache before this step.
    pub cache_chunks: u64,
}

/// One generated hypothesis as the controller scores it.
#[derive(Debug)]
pub struct HypothesisOutcome<'a> {
    /// The candidate's summary (plan, actions, kept chunks).
    pub summary: &'a CandidateSummary,
    /// Its imagined first and last frames.
    pub imagined: &'a ImaginedViews,
    /// p^ for it.
    pub predicted_progress: &'a ProgressEstimate,
}

/// The FaRe controller of one session, sans-I/O: it is told what happened and answers with
/// what to do; it never blocks and never does I/O.
///
/// A step is `decide`, then `choose` when the plan verifies, then `commit` once the engine
/// committed the chosen candidate: nothing the controller reports (record, interventions,
/// replay record) changes before `commit`. A step that fails before it is `abort`ed and leaves
/// the controller as it was (a later `decide` also drops what an unfinished step staged).
pub trait Controller: Send + 'static {
    /// Takes the step's inputs (progress, executed actions, views) and plans the step.
    fn decide(&mut self, input: &StepInput<'_>) -> Result<Plan, EngineError>;
    /// Scores verified hypotheses against o_t and returns the index of the one to commit.
    fn choose(
        &mut self,
        current: &Keyframe,
        outcomes: &[HypothesisOutcome<'_>],
    ) -> Result<usize, EngineError>;
    /// Makes the decided step the controller's state (after the engine's commit).
    fn commit(&mut self) -> Result<(), EngineError>;
    /// Drops the decided step: the controller is as it was before `decide`.
    fn abort(&mut self);
    /// The decision record of the latest committed step.
    fn record(&self) -> StepDecision;
    /// Recoveries committed so far.
    fn interventions(&self) -> u32;
    /// What the latest step gave the controller and what it committed, in a form an offline
    /// replay can feed back (`fare replay`); stored in traces. None: nothing to replay.
    fn replay_record(&self) -> Option<serde_json::Value> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robotwin_channel_names() {
        let cfg = crate::config::Config::embedded().unwrap();
        let ch = EngineInfo::channels_from_arms(&cfg.actions.arms, cfg.actions.channels);
        assert_eq!(ch.len(), 16);
        assert_eq!(ch[0].name, "left_x");
        assert_eq!(ch[3].name, "left_qw");
        assert_eq!(ch[6].name, "left_qz");
        assert_eq!(ch[7].kind, "gripper");
        assert_eq!(ch[15].name, "right_gripper");
        assert_eq!(ch[11].arm, "right");
    }
}
