//! The library half of the `fare` binary, the deployable daemon: the plain gRPC client and
//! its demo, the terminal progress display, the model tools, the cost benchmark and the trace
//! replay, kept here so the end-to-end tests and the lab (`fare-lab`) can drive them.
//!
//! # Layout
//! - [`client`]: a plain gRPC client of a server (layout, views on the wire, record names).
//! - [`demo`]: `fare demo`, synthetic camera frames streamed to a server, a row per chunk.
//! - [`bench`](mod@bench): `fare bench`, the cost of a chunk, a step and a recovery.
//! - [`local`]: a server inside the process (`fare bench`, the lab's commands).
//! - [`display`]: spinners for `fare serve` (weights, warm-up, steps in flight).
//! - [`tools`]: `fare init-tiny`, `fare check-parity`, `fare progress-probe`.
//! - [`replay`](mod@replay): `fare replay`, a trace re-run under another FaRe config.
//! - [`stats`]: intervals, quantiles, the paired bootstrap and McNemar's test.

pub mod bench;
pub mod client;
pub mod demo;
pub mod display;
pub mod local;
pub mod replay;
pub mod stats;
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

/// The options both binaries (`fare`, `fare-lab`) take before their command.
#[derive(Debug, Clone, clap::Args)]
pub struct GlobalArgs {
    /// Log filter (tracing env-filter syntax), e.g. `info` or `fare_server=debug`.
    #[arg(long, env = "FARE_LOG", default_value = "info", global = true)]
    pub log: String,
}

impl GlobalArgs {
    /// Logs to stderr under `--log` (`info` when it does not parse).
    pub fn init_tracing(&self) {
        init_tracing(&self.log);
    }

    /// Logs to stderr under `--log`, at `warn` where it was left at `info`: for the commands
    /// whose progress bars are their display and whose in-process servers would talk over
    /// them.
    pub fn init_quiet_tracing(&self) {
        init_tracing(if self.log == "info" {
            "warn"
        } else {
            &self.log
        });
    }
}

/// A multi-threaded tokio runtime, for the commands that talk to servers or run one.
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    use anyhow::Context as _;
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// Logs to stderr under `filter` (tracing env-filter syntax; `info` when it does not parse).
fn init_tracing(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}
