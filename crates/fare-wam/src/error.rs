//! The crate's error type.

/// Everything that can go wrong while loading or running the world-action model.
///
/// Messages name the offending item (config field, tensor name and expected shape, input
/// argument) so that a user can fix a checkpoint or a request without reading the code.
#[derive(Debug, thiserror::Error)]
pub enum WamError {
    /// A config file could not be read or parsed; `field` is the JSON path of the problem.
    #[error("config {source_name}: field `{field}`: {message}")]
    Config {
        /// Which config (file path or "run config").
        source_name: String,
        /// The offending field (JSON path, e.g. `patch_size[1]`).
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A tensor the model needs is not in the checkpoint.
    #[error("checkpoint: missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor {
        /// Reference name of the tensor.
        name: String,
        /// The shape the model expects.
        expected: Vec<usize>,
    },
    /// A tensor has the wrong shape.
    #[error("checkpoint: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// Reference name of the tensor.
        name: String,
        /// The shape the model expects.
        expected: Vec<usize>,
        /// The shape found in the file.
        found: Vec<usize>,
    },
    /// A tensor is stored in a dtype we do not load (only bf16, f16 and f32 are accepted).
    #[error(
        "checkpoint: tensor `{name}` has unsupported dtype {dtype} (expected bf16, f16 or f32)"
    )]
    TensorDtype {
        /// Reference name of the tensor.
        name: String,
        /// The dtype found in the file.
        dtype: String,
    },
    /// File-system or format problem while reading a checkpoint.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The file or folder involved.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A caller passed something inconsistent (wrong shape, unknown chunk, ...).
    #[error("invalid argument `{field}`: {message}")]
    InvalidArgument {
        /// The argument or field at fault.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// An error from candle (tensor op failed).
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// An I/O error.
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

/// Result alias for this crate.
pub type Result<T> = std::result::Result<T, WamError>;

impl WamError {
    /// Shorthand for an [`WamError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        WamError::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    /// Shorthand for a [`WamError::Config`] error.
    pub fn config(
        source_name: impl Into<String>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        WamError::Config {
            source_name: source_name.into(),
            field: field.into(),
            message: message.into(),
        }
    }
}
