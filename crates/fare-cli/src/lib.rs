//! The library half of the `fare` binary: the demo client (driving `fare-sim`'s robot), the
//! terminal progress display, the model tools and the trace replay, kept here so the
//! end-to-end tests can drive them.
//!
//! # Layout
//! - [`demo`]: `fare demo`, streaming an episode of the simulator (`fare-sim`) to a server.
//! - [`display`]: spinners for `fare serve` (weights, warm-up, steps in flight).
//! - [`tools`]: `fare init-tiny`, `fare check-parity`, `fare progress-probe`.
//! - [`replay`](mod@replay): `fare replay`, a trace re-run under another FaRe config.

pub mod demo;
pub mod display;
pub mod replay;
pub mod tools;

use std::path::PathBuf;

/// Environment variable that overrides where the shared folder (fixtures) is.
pub const SHARED_DIR_ENV: &str = "FARE_SHARED_DIR";

/// The shared folder beside the repository root (`../shared`, fixtures in `fixtures/`), or
/// `$FARE_SHARED_DIR`. Panics with a clear message when it is missing (tests only).
pub fn shared_dir() -> PathBuf {
    let dir = std::env::var_os(SHARED_DIR_ENV).map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared")),
        PathBuf::from,
    );
    assert!(
        dir.is_dir(),
        "the shared folder {} is missing: put the fare `shared/` folder beside the repository \
         or set {SHARED_DIR_ENV}",
        dir.display()
    );
    dir
}
