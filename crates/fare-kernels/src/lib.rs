//! Vectorised CPU kernels where candle is slow: activations, norms, softmax attention.
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
