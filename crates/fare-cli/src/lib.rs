//! The library half of the `fare` binary: the demo client (driving `fare-sim`'s robot), the
//! terminal progress display, the model tools and the trace replay, kept here so the
//! end-to-end tests can drive them.
//!
//! # Layout
//! - [`closed_loop`]: one episode of the simulated robot against a server (demo and bench).
//! - [`bench`](mod@bench): `fare bench`, the cost of a chunk, a step and a recovery.
//! - [`bench_effect`]: `fare bench-effect`, FaRe against the base model in closed loop.
//! - [`demo`]: `fare demo`, streaming an episode of the simulator (`fare-sim`) to a server.
//! - [`local`]: a server inside the process (bench-effect, demo --model-dir).
//! - [`display`]: spinners for `fare serve` (weights, warm-up, steps in flight).
//! - [`tools`]: `fare init-tiny`, `fare check-parity`, `fare progress-probe`.
//! - [`replay`](mod@replay): `fare replay`, a trace re-run under another FaRe config.
//! - [`plot`]: `fare plot`, the paper's Fig. 4 for a traced episode.
//! - [`grm`]: `fare progress-serve` and `fare progress-eval`, the learned progress model.
//! - [`progress_data`]: `fare progress-data`, frames of fare-sim labelled with their true progress.

pub mod bench;
pub mod bench_effect;
pub mod closed_loop;
pub mod demo;
pub mod display;
pub mod grm;
pub mod local;
pub mod plot;
pub mod progress_data;
pub mod replay;
pub mod tools;

use std::path::PathBuf;

/// The reference parity fixture committed with the repository
/// (`crates/fare-wam/tests/fixtures/lingbot-va-tiny`, see its README): the default folder of
/// `fare check-parity`. The path is the source tree's, fixed at build time.
pub fn reference_fixture_dir() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../fare-wam/tests/fixtures/lingbot-va-tiny"
    ))
}
