//! The lab beside the daemon: what measures and trains the system, kept out of the deployable
//! `fare` binary (no simulator, no charts, no benchmark harness there). The `fare-lab`
//! binary runs these; the end-to-end tests drive them as a library.
//!
//! # Layout
//! - [`closed_loop`]: one episode of the simulated robot (`fare-sim`) against a server.
//! - [`demo`]: `fare-lab demo`, streaming an episode of the simulator to a server.
//! - [`bench_effect`]: `fare-lab bench-effect`, FaRe against the base model in closed loop.
//! - [`plot`]: `fare-lab plot`, the paper's Fig. 4 for a traced episode.
//! - [`grm`]: `fare-lab progress-serve` and `fare-lab progress-eval`, the learned progress model.
//! - [`progress_data`]: `fare-lab progress-data`, frames of fare-sim labelled with their true
//!   progress.
//!
//! The plain gRPC client, the in-process server and the statistics come from the daemon's
//! library (`fare_cli::client`, `fare_cli::local`, `fare_cli::stats`).

pub mod bench_effect;
pub mod closed_loop;
pub mod demo;
pub mod grm;
pub mod plot;
pub mod progress_data;
