//! What long-running work is doing, for progress displays: warm-up stages (loading or
//! generating weights, the warm-up pass) and the stages of each step. The library never
//! draws anything; the `fare` binary turns these reports into terminal spinners, tests can
//! record them.

use std::fmt;
use std::sync::Mutex;

/// A stage of one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepStage {
    /// Validating and decoding the images.
    Decode,
    /// VAE-encoding the keyframes and running cache construction.
    Encode,
    /// Waiting for p_t (Continue may be generating meanwhile).
    Progress,
    /// Generating this many hypotheses.
    Generate {
        /// Hypotheses being generated.
        hypotheses: usize,
    },
    /// Decoding imagined frames and scoring hypotheses.
    Verify,
    /// Installing the chosen hypothesis.
    Commit,
}

impl fmt::Display for StepStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Decode => f.write_str("decoding images"),
            Self::Encode => f.write_str("encoding keyframes, cache construction"),
            Self::Progress => f.write_str("waiting for progress"),
            Self::Generate { hypotheses: 1 } => f.write_str("generating the chunk"),
            Self::Generate { hypotheses } => write!(f, "generating {hypotheses} hypotheses"),
            Self::Verify => f.write_str("decoding imagined frames, scoring"),
            Self::Commit => f.write_str("committing"),
        }
    }
}

/// One report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Activity {
    /// A warm-up stage started (e.g. "generating transformer weights (preset small)").
    WarmUp {
        /// What is being done.
        stage: String,
    },
    /// Warm-up is over (successfully or not).
    WarmUpDone,
    /// A step reached a stage.
    Step {
        /// Session id.
        session: String,
        /// Chunk index of the step.
        chunk: u64,
        /// The stage.
        stage: StepStage,
    },
    /// A step finished (committed or failed).
    StepDone {
        /// Session id.
        session: String,
        /// Chunk index of the step.
        chunk: u64,
    },
}

/// Receives activity reports. Implementations must be cheap and never block: they are called
/// from the engine's blocking threads and from session actors.
pub trait ActivitySink: Send + Sync {
    /// One report.
    fn report(&self, activity: Activity);
}

/// A sink that keeps every report (for tests).
#[derive(Debug, Default)]
pub struct RecordingSink {
    reports: Mutex<Vec<Activity>>,
}

impl RecordingSink {
    /// Everything reported so far.
    pub fn reports(&self) -> Vec<Activity> {
        self.reports
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }
}

impl ActivitySink for RecordingSink {
    fn report(&self, activity: Activity) {
        self.reports
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .push(activity);
    }
}
