//! fare-wam's integration tests in one binary (as separate binaries, each compiled and linked
//! the model's generic code again, at opt-level 3):
//! - `parity`, `parity_eviction`: the fixtures under `tests/fixtures` (the reference's, and
//!   patch 1x1x1 against the trainer's implementation);
//! - `cache_semantics`: truncation against replay, snapshot isolation, determinism;
//! - `cache_bf16`: a bf16 model's cache (half the bytes, snapshots and truncation as in f32);
//! - `loader`: checkpoints, good and broken.

mod cache_bf16;
mod cache_semantics;
mod loader;
mod parity;
mod parity_eviction;
