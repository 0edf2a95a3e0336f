//! fare-wam's integration tests in one binary (as separate binaries, each compiled and linked
//! the model's generic code again, at opt-level 3):
//! - `parity`, `parity_eviction`: the reference fixtures under `tests/fixtures`;
//! - `cache_semantics`: truncation against replay, snapshot isolation, determinism;
//! - `loader`: checkpoints, good and broken.

mod cache_semantics;
mod loader;
mod parity;
mod parity_eviction;
