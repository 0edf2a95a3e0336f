//! Typed errors. Every input error names the offending field (a path such as
//! `hypotheses[1].first_frame.views[2]`) so the server can turn it into an
//! `INVALID_ARGUMENT` message without guessing.
//!
//! Invariant kept by the whole crate: a call that returns an error changes no state.

use crate::types::Revision;
use thiserror::Error;

/// A configuration value is unusable (out of range, inconsistent with another value).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{field}: {reason}")]
pub struct ConfigError {
    /// Dotted path of the offending config field, e.g. `trigger.epsilon_p`.
    pub field: String,
    /// Why the value was rejected.
    pub reason: String,
}

impl ConfigError {
    /// A rejection of `field` for `reason`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Where the controller is in its per-step protocol (see [`crate::Controller`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// `start_episode` has not been called: there is no history yet.
    NotStarted,
    /// Ready for `begin_step`.
    Idle,
    /// `begin_step` asked for hypotheses; waiting for `submit_hypotheses`.
    AwaitingHypotheses,
    /// The choice is known; waiting for `commit`.
    AwaitingCommit,
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Phase::NotStarted => "not started",
            Phase::Idle => "idle",
            Phase::AwaitingHypotheses => "awaiting hypotheses",
            Phase::AwaitingCommit => "awaiting commit",
        })
    }
}

/// Errors returned by the controller. None of them changes the controller's state.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum Error {
    /// The configuration given to [`crate::Controller::new`] or [`crate::replay()`] is invalid.
    #[error("invalid config: {0}")]
    Config(#[from] ConfigError),

    /// A call needs the episode history (at least `o_0`) but none exists.
    #[error("empty history: start_episode(o_0) must be called before {call}")]
    EmptyHistory {
        /// The call that was refused.
        call: &'static str,
    },

    /// A call arrived out of protocol order (e.g. `commit` before `begin_step`).
    #[error("{call} is not allowed while the controller is {phase}")]
    WrongPhase {
        /// The call that was refused.
        call: &'static str,
        /// The phase the controller is in.
        phase: Phase,
    },

    /// A progress value is NaN, infinite or outside `[-1, 1]`.
    #[error("{field}: progress must be finite and in [-1, 1], got {value}")]
    ProgressOutOfRange {
        /// Offending field.
        field: String,
        /// The rejected value.
        value: f32,
    },

    /// An observation has the wrong number of views.
    #[error("{field}: expected {expected} views, got {got}")]
    ViewCount {
        /// Offending field.
        field: String,
        /// Views in the config.
        expected: usize,
        /// Views given.
        got: usize,
    },

    /// A view's size differs from the configured working resolution.
    #[error(
        "{field}: expected {expected_width}x{expected_height}x{expected_channels} (WxHxC), \
         got {width}x{height}x{channels}"
    )]
    ViewShape {
        /// Offending field.
        field: String,
        /// Configured width.
        expected_width: usize,
        /// Configured height.
        expected_height: usize,
        /// Configured channels.
        expected_channels: usize,
        /// Given width.
        width: usize,
        /// Given height.
        height: usize,
        /// Given channels.
        channels: usize,
    },

    /// A view's data length is not `width * height * channels`, or a size is zero.
    #[error("{field}: {reason}")]
    ViewData {
        /// Offending field.
        field: String,
        /// What is wrong.
        reason: String,
    },

    /// A pixel is NaN, infinite or outside `[0, 1]`.
    #[error("{field}.data[{index}]: pixel must be finite and in [0, 1], got {value}")]
    PixelOutOfRange {
        /// Offending field.
        field: String,
        /// Flat index into `data`.
        index: usize,
        /// The rejected value.
        value: f32,
    },

    /// An action chunk has the wrong shape.
    #[error("{field}: {reason}")]
    ActionShape {
        /// Offending field.
        field: String,
        /// What is wrong (expected vs given).
        reason: String,
    },

    /// An action value is NaN or infinite.
    #[error("{field}.data[{index}]: action value must be finite, got {value}")]
    ActionValue {
        /// Offending field.
        field: String,
        /// Flat index into `data`.
        index: usize,
        /// The rejected value.
        value: f32,
    },

    /// A requested hypothesis has no result.
    #[error("hypotheses: no result for requested hypothesis {revision}")]
    MissingHypothesis {
        /// The hypothesis that was requested but not given.
        revision: Revision,
    },

    /// A result was given for a hypothesis that was not requested.
    #[error("hypotheses[{index}].revision: {revision} was not requested")]
    UnexpectedHypothesis {
        /// Index in the submitted list.
        index: usize,
        /// The unrequested hypothesis.
        revision: Revision,
    },

    /// Two results were given for the same hypothesis.
    #[error("hypotheses[{index}].revision: duplicate result for {revision}")]
    DuplicateHypothesis {
        /// Index of the second occurrence in the submitted list.
        index: usize,
        /// The duplicated hypothesis.
        revision: Revision,
    },

    /// Two views that must have the same shape do not (only from the public math helpers).
    #[error("{field}: shapes differ: {left} vs {right}")]
    ShapeMismatch {
        /// Which comparison failed.
        field: String,
        /// Left shape as `WxHxC`.
        left: String,
        /// Right shape as `WxHxC`.
        right: String,
    },
}
