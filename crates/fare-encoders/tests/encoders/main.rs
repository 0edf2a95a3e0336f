//! fare-encoders' integration tests in one binary (as separate binaries, each compiled the
//! crate's generic image and tensor code again, at opt-level 3):
//! - `vae_parity`, `observation`: the Wan VAE against the reference fixtures;
//! - `text`: umT5 and the tokenizer against transformers;
//! - `presets_and_loading`: the preset shapes and checkpoint loading.
//!
//! `conv_impls` keeps its own binary: it switches a process-wide kernel.

mod common;
mod observation;
mod presets_and_loading;
mod text;
mod vae_parity;
