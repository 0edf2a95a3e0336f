//! FaRe recovery controller as pure, synchronous logic: the progress-aware
//! trigger, history-prefix anchor retrieval and hypothesis verification of the FaRe paper
//! (§III; defaults from §IV-B), with every ablation of Tables III-V as a config switch.
//!
//! The crate does no I/O and owns no model: it is driven sans-I/O by the server (see
//! [`Controller`]). It asks for hypotheses to be generated and takes the results back, so
//! scripted fakes can drive it in tests and [`replay()`] can re-run a recorded episode under
//! another config.
//!
//! # Indexing
//!
//! The session has executed `n` chunks. Chunk `i` was generated, executed as actions
//! `a_i`, and afterwards the robot observed `o_{i+1}` (its last keyframe is the "real
//! observation" of that step; `o_0` is the initial observation of the episode). The
//! progress of chunk `i` is `p_i = R(o_i, o_{i+1}, l)` (Eq. 2).
//!
//! - [`Controller::start_episode`] takes `o_0`; the server then generates chunk 0.
//! - At the boundary after `n >= 1` executed chunks, [`Controller::begin_step`] takes
//!   [`StepInput`] `{ a_{n-1}, o_n, p_{n-1} }` and decides for **decision step
//!   `t = n`**, the chunk about to be generated. The statistics of that decision
//!   (`P`, `P*`, `s`, `k`, `z`) include `p_{n-1}`, the latest progress known at step `t`
//!   (the paper's `beta_t = max{i < t : p_i > epsilon_p}` uses the same range);
//!   admissibility `g` is computed over `a_{n-1}`, "the preceding action chunk".
//! - Anchors are **cache positions**: chunk position `j` of the server's KV cache holds
//!   `a_j` and the real observation after it. Positions equal episode steps until the
//!   first committed Prefix or Reset; a Prefix with anchor `i*` keeps positions
//!   `0..=i*` (history through `o_{i*+1}` and `a_{i*}`), and the chunk generated at that
//!   step becomes position `i* + 1`; a Reset empties the cache and the new chunk is
//!   position 0. [`Revision::Prefix`]'s `anchor` is therefore what the server passes to its
//!   cache truncation ("keep segments through chunk `i*`").
//! - `ō_t` averages the latest real observations `o_t, o_{t-1}` (physical state, whatever
//!   the cache holds), and `d_i` compares it with the stored `o_{i+1}` of each candidate.
//!
//! # Equations, where they live
//!
//! | paper | code |
//! |---|---|
//! | Eq. 3 hop integration `P_t` | [`trigger::integrate_progress`] |
//! | `s_t`, `k_t`, `P*_t`, `z_t` | [`TriggerState::advance`], [`TriggerState::stagnation`] |
//! | `M_{t,b}`, `G_{t,b}`, `g_t` | [`motion::arm_motions`], [`motion::admissibility`] |
//! | `beta_t`, `r_min`, Eq. 4 `d_i`, `tau_v`, `i*` | [`anchor::retrieve_anchor`] |
//! | `ō_t` | [`vision::mean_observation`] |
//! | `e_q`, `m_q` | [`vision::max_view_mse`], [`motion::max_arm_displacement`] |
//! | Eq. 6 `J_q`, `argmax` | [`score::score`], [`score::select`] |
//!
//! Choices the paper leaves open (what counts as an intervention, counters / `P` / `P*`
//! after a recovery, cool-down, missing progress, displacement measures, resolution) are
//! named config values; the reasoning is in the [`config`] module docs.
//!
//! # Layout
//!
//! - [`config`]: [`FareConfig`] and its sections, paper defaults, [`Ablation`] presets.
//! - [`types`]: [`View`], [`Observation`], [`ActionChunk`], [`StepInput`],
//!   [`HypothesisResult`], [`Revision`], [`ViewSpec`].
//! - [`trigger`]: Eq. 3 and the stagnation counters.
//! - [`motion`]: [`ActionLayout`], displacement / gripper measures, admissibility, `m_q`.
//! - [`vision`]: pixel MSE, max over views, reference observation.
//! - [`anchor`]: history entries and anchor retrieval.
//! - [`score`]: Eq. 6 and the tie-break.
//! - [`record`]: [`DecisionRecord`] and its parts (the streamed/traced contract).
//! - [`controller`]: the sans-I/O [`Controller`] state machine.
//! - [`replay`](mod@replay): [`Recording`] and [`replay()`](fn@replay).
//! - [`error`]: [`Error`], [`ConfigError`], [`Phase`].

pub mod anchor;
pub mod config;
pub mod controller;
pub mod error;
pub mod motion;
pub mod record;
pub mod replay;
pub mod score;
pub mod settings;
pub mod trigger;
pub mod types;
pub mod vision;

pub use config::{
    Ablation, AfterRecoveryConfig, AnchorConfig, CounterPolicy, FareConfig, HypothesisSet,
    MotionConfig, ObservationConfig, PeakPolicy, PrefixProgressPolicy, ResetProgressPolicy,
    ScoreHorizon, ScoreTerms, TriggerConfig, VerificationConfig,
};
pub use controller::{Controller, Plan, StepPlan, Verdict};
pub use error::{ConfigError, Error, Phase};
pub use motion::{ActionLayout, ArmChannels, ArmMotion, DisplacementMeasure, GripperMeasure};
pub use record::{
    AnchorCandidate, AnchorRecord, CandidateStatus, ChoiceBasis, DecisionRecord, HypothesisScore,
    PostCommit, SkipReason, TermStatus, TermStatuses, TriggerCause, VerificationRecord,
};
pub use replay::{
    replay, MissingReason, RecordedStep, Recording, ReplayEnd, ReplayError, ReplayOutcome,
};
pub use trigger::TriggerState;
pub use types::{ActionChunk, HypothesisResult, Observation, Revision, StepInput, View, ViewSpec};
