//! [`GrmError`]: what loading a model or running it can fail with.

use std::path::PathBuf;

/// A loading or inference failure. Every message names the file and the field or tensor
/// (loading) or the input (inference) at fault.
#[derive(Debug, thiserror::Error)]
pub enum GrmError {
    /// A file of the model folder cannot be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// `config.json` is not valid JSON of the expected shape, or a value is out of range.
    #[error("{file}: {field}: {detail}")]
    Config {
        /// The config file (`config` for an in-memory config).
        file: String,
        /// The field, e.g. `top[0]` or `format`.
        field: String,
        /// What is wrong.
        detail: String,
    },
    /// `model.safetensors` cannot be parsed.
    #[error("{file}: {detail}")]
    Weights {
        /// The weights file.
        file: String,
        /// What is wrong.
        detail: String,
    },
    /// One tensor is missing, unexpected, or has the wrong shape, dtype or values.
    #[error("{file}: tensor `{tensor}`: {detail}")]
    Tensor {
        /// The weights file (`tensors` for in-memory tensors).
        file: String,
        /// The tensor's name, e.g. `top.conv0.weight`.
        tensor: String,
        /// What is wrong.
        detail: String,
    },
    /// An input image cannot be used (e.g. it is empty).
    #[error("{field}: {detail}")]
    Input {
        /// The input, e.g. `items[0].views[2]`.
        field: String,
        /// What is wrong.
        detail: String,
    },
    /// The forward pass failed or gave a non-finite value.
    #[error("inference failed: {detail}")]
    Inference {
        /// What went wrong.
        detail: String,
    },
}
