//! `fare-lab demo`: drives a server with the simulated robot of [`fare_sim`].
//!
//! It asks the server for its cameras and action layout, builds a matching scene, opens a
//! session with the goal view, streams one episode over StreamSession (the initial frame,
//! then per chunk the keyframes captured while the chunk ran, the executed actions and the
//! oracle progress hop), and prints one table row per chunk: round-trip latency, server
//! time, p_t, P_t, the trigger and the committed hypothesis. The episode loop itself is
//! [`crate::closed_loop`], shared with `fare-lab bench-effect`; the episode ends when the block
//! rests on the pad.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use fare_sim::FailureConfig;

use crate::closed_loop::{run_episode, Connection, EpisodeSpec};
pub use fare_cli::client::{WireEncoding, ACTION_DT_S};
pub use fare_cli::demo::{apply_fare_overrides, fare_overrides};
pub use fare_cli::demo::{DemoRow, SessionOptions, TABLE_HEADER};

/// `fare-lab demo`'s settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The session (the seed is the scene's too).
    pub session: SessionOptions,
    /// Folder for the demo's own record (rows, goal and per-chunk top views); None: none.
    pub trace_dir: Option<PathBuf>,
    /// Show a progress bar (on a terminal).
    pub progress_bar: bool,
    /// Execution failures injected into the scene.
    pub failures: FailureConfig,
}

/// Runs one demo episode and writes the table to `out`. Returns the rows.
pub async fn run(opts: &DemoOptions, out: &mut (dyn Write + Send)) -> Result<Vec<DemoRow>> {
    let mut conn = Connection::connect(&opts.session.server, opts.session.api_key.clone()).await?;
    writeln!(out, "fare-lab demo: {}", conn.describe())?;
    if let Some(dir) = &opts.trace_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let goal = conn
            .scene(opts.session.seed, &opts.failures)
            .goal()
            .render(&conn.cameras);
        goal[0].save(dir.join("goal_view0.png"))?;
    }
    let spec = EpisodeSpec {
        seed: opts.session.seed,
        instruction: opts.session.instruction.clone(),
        failures: opts.failures.clone(),
        max_chunks: opts.session.chunks,
        max_steps: None,
        end_on_success: true,
        fare: opts.session.fare.clone(),
        fare_enabled: opts.session.fare_enabled,
        encoding: opts.session.encoding,
        robot_state: true,
    };
    writeln!(
        out,
        "{:?}, seed {}, failures: {}",
        opts.session.instruction,
        opts.session.seed,
        failures_label(&opts.failures)
    )?;
    writeln!(out, "{TABLE_HEADER}")?;
    let bar = if opts.progress_bar {
        indicatif::ProgressBar::new(u64::from(opts.session.chunks))
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} chunk {pos}/{len} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.enable_steady_tick(Duration::from_millis(120));
    let cams = conn.cameras.clone();
    let mut rows = Vec::new();
    let ep = run_episode(&mut conn, &spec, |c, sim| {
        let row = DemoRow::new(
            c.chunk,
            c.rtt,
            &c.decision,
            c.timing.total_ms,
            c.cache_chunks,
            c.executed_steps as u32,
            Some(c.phi),
        );
        bar.suspend(|| writeln!(out, "{}", row.line()))?;
        if let Some(dir) = &opts.trace_dir {
            sim.render(&cams)[0].save(dir.join(format!("chunk{:03}_view0.png", c.chunk)))?;
            let mut f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join("demo.jsonl"))?;
            writeln!(f, "{}", serde_json::to_string(&row)?)?;
        }
        rows.push(row);
        bar.inc(1);
        Ok(())
    })
    .await?;
    bar.finish_and_clear();
    let mean_rtt = rows.iter().map(|r| r.rtt_ms).sum::<f64>() / rows.len().max(1) as f64;
    let failures: Vec<String> = ep
        .events
        .iter()
        .filter_map(|e| e.kind.failure().map(|k| format!("{k} at step {}", e.step)))
        .collect();
    writeln!(
        out,
        "done: {} chunks, mean round trip {mean_rtt:.1} ms, {} triggers, {} interventions, oracle progress {:.3}, {}{}",
        rows.len(),
        rows.iter().filter(|r| r.triggered).count(),
        ep.interventions,
        ep.final_phi,
        match ep.success_step {
            Some(s) => format!("success at step {s}"),
            None => format!("no success in {} steps", ep.steps),
        },
        if failures.is_empty() { String::new() } else { format!("; injected: {}", failures.join(", ")) },
    )?;
    Ok(rows)
}

/// A failure configuration's short description.
pub fn failures_label(f: &FailureConfig) -> String {
    if f.is_none() {
        return "none".into();
    }
    let on: Vec<String> = [
        ("grasp_miss", f.grasp_miss.probability),
        ("slip", f.slip.probability),
        ("release_nudge", f.release_nudge.probability),
    ]
    .iter()
    .filter(|(_, p)| *p > 0.0)
    .map(|(k, p)| format!("{k} p={p:.2}"))
    .collect();
    on.join(", ")
}
