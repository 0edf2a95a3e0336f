//! Typed errors of the crate: one enum, every variant names what was wrong.

use std::path::PathBuf;

/// Everything that can go wrong while loading, generating or running an encoder.
///
/// Input errors (`Camera*`, `FrameCount`, `Instruction*`) are raised before any state is
/// touched, so a rejected call leaves the streaming state exactly as it was.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    /// A tensor the architecture needs is absent from the checkpoint.
    #[error("missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor {
        /// Reference tensor name, e.g. `encoder.conv_in.weight`.
        name: String,
        /// The shape the configuration implies.
        expected: Vec<usize>,
    },
    /// A tensor exists but its shape disagrees with the configuration.
    #[error("tensor `{name}` has shape {actual:?}, expected {expected:?}")]
    TensorShape {
        /// Reference tensor name.
        name: String,
        /// The shape the configuration implies.
        expected: Vec<usize>,
        /// The shape stored in the file.
        actual: Vec<usize>,
    },
    /// A tensor is stored in a dtype we do not load (only bf16, f16 and f32 are accepted).
    #[error("tensor `{name}` has unsupported dtype {dtype} (expected bf16, f16 or f32, shape {expected:?})")]
    TensorDtype {
        /// Reference tensor name.
        name: String,
        /// The dtype found in the file.
        dtype: String,
        /// The shape the configuration implies.
        expected: Vec<usize>,
    },
    /// A `config.json` could not be read or is invalid; `field` names the offending key.
    #[error("invalid config {path}: field `{field}`: {reason}")]
    Config {
        /// The file (or `<memory>` for in-memory configs).
        path: String,
        /// The offending field.
        field: String,
        /// Why it is rejected.
        reason: String,
    },
    /// A file or folder could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A safetensors file is malformed.
    #[error("cannot read safetensors {path}: {reason}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        reason: String,
    },
    /// A frame has the wrong number of views.
    #[error("frame {frame}: expected {expected} camera views ({names}), got {actual}")]
    CameraCount {
        /// Index of the frame in the call.
        frame: usize,
        /// Number of cameras of the layout.
        expected: usize,
        /// Their names in order.
        names: String,
        /// Number of views given.
        actual: usize,
    },
    /// A view is empty or larger than the configured limit.
    #[error("frame {frame}: camera `{camera}` image is {width}x{height}: {reason}")]
    CameraSize {
        /// Index of the frame in the call.
        frame: usize,
        /// Camera name.
        camera: String,
        /// Width of the given image.
        width: u32,
        /// Height of the given image.
        height: u32,
        /// Why it is rejected.
        reason: String,
    },
    /// A call gave a number of frames the stream cannot take at this point.
    #[error("{0}")]
    FrameCount(String),
    /// A latent tensor handed to `decode` has the wrong shape.
    #[error("latents have shape {actual:?}, expected {expected}")]
    LatentShape {
        /// What the layout expects, in words.
        expected: String,
        /// The given shape.
        actual: Vec<usize>,
    },
    /// A camera layout is inconsistent (sizes not divisible by 16, wrong camera count, ...).
    #[error("invalid camera layout: {0}")]
    Layout(String),
    /// The tokenizer could not be loaded or failed on an input.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// The precomputed text-embedding file has no entry for this instruction.
    #[error("no precomputed embedding for instruction {0:?}")]
    UnknownInstruction(String),
    /// An unknown preset name.
    #[error("unknown preset `{0}` (expected `tiny`, `small` or `bench`)")]
    UnknownPreset(String),
    /// An error from candle (shapes inside the model, device errors).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Result alias of the crate.
pub type Result<T, E = EncoderError> = std::result::Result<T, E>;

impl EncoderError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn config(path: &str, field: &str, reason: impl Into<String>) -> Self {
        Self::Config {
            path: path.to_string(),
            field: field.to_string(),
            reason: reason.into(),
        }
    }
}
