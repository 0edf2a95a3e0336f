//! `fare demo`: drives a server with the synthetic robot of [`fare_sim`].
//!
//! It asks the server for its cameras and action layout, builds a matching scene, opens a
//! session with the goal view, streams one episode over StreamSession (the initial frame,
//! then per chunk the keyframes captured while the chunk ran, the executed actions and the
//! oracle progress hop), and prints one table row per chunk: round-trip latency, server
//! time, p_t, P_t, the trigger and the committed hypothesis. The episode loop itself is
//! [`crate::closed_loop`], shared with `fare bench-effect`; the episode ends when the block
//! rests on the pad.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use fare_proto::overrides::{self, OverrideValue};
use fare_proto::v1;
use fare_sim::FailureConfig;

use crate::closed_loop::{
    deferral, hypothesis_name, run_episode, trigger_name, ChunkOutcome, Connection, EpisodeSpec,
};
pub use crate::closed_loop::{WireEncoding, ACTION_DT_S};

/// Demo settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Server address, e.g. `http://127.0.0.1:50051` (a bare host:port gets `http://`).
    pub server: String,
    /// Chunks to run (the initial frame's response is chunk 0).
    pub chunks: u32,
    /// Scene and session seed.
    pub seed: u64,
    /// Instruction.
    pub instruction: String,
    /// Folder for the demo's own record (rows, goal and per-chunk top views); None: none.
    pub trace_dir: Option<PathBuf>,
    /// API key for servers that require one.
    pub api_key: Option<String>,
    /// Wire encoding of views.
    pub encoding: WireEncoding,
    /// Show a progress bar (on a terminal).
    pub progress_bar: bool,
    /// Per-session FaRe overrides sent at CreateSession (see [`fare_overrides`]).
    pub fare: Option<v1::FareSettings>,
    /// Per-session master switch (None: the server's).
    pub fare_enabled: Option<bool>,
    /// Execution failures injected into the scene.
    pub failures: FailureConfig,
}

/// Parses `KEY=VALUE` FaRe overrides for CreateSession: the switches `trigger`, `prefix`,
/// `verification`, `score_progress`, `score_visual`, `score_motion`, `budget_without_trigger`
/// (true/false), the thresholds `epsilon_p`, `tau_a`, `tau_g`, `tau_v`, `lambda_c`,
/// `lambda_m`, `tau_m` (numbers), the counts `n_s`, `n_k`, `r_min`, `max_interventions`,
/// `cooldown_steps`, and `hypotheses=continue,prefix,reset` (a subset).
pub fn fare_overrides(pairs: &[String]) -> Result<Option<v1::FareSettings>> {
    if pairs.is_empty() {
        return Ok(None);
    }
    let mut f = v1::FareSettings::default();
    apply_fare_overrides(&mut f, pairs)?;
    Ok(Some(f))
}

/// Sets each `KEY=VALUE` of `pairs` in `f` (on top of what it holds); errors name the key.
pub fn apply_fare_overrides(f: &mut v1::FareSettings, pairs: &[String]) -> Result<()> {
    for kv in pairs {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--fare {kv:?}: expected KEY=VALUE"))?;
        overrides::set(f, k.trim(), &OverrideValue::Text(v.trim().to_owned()))
            .map_err(|e| anyhow::anyhow!("--fare {e}"))?;
    }
    Ok(())
}

/// One printed row.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DemoRow {
    /// Chunk index.
    pub chunk: u64,
    /// Client round trip (ms).
    pub rtt_ms: f64,
    /// Server-side total (ms).
    pub server_ms: f64,
    /// p_t as the server saw it.
    pub progress: Option<f32>,
    /// P_t.
    pub accumulated: f32,
    /// Oracle Φ after the chunk ran.
    pub oracle_phi: f32,
    /// Trigger reason ("-" when there is no stagnation; "defer:WHY" when stagnation was
    /// detected but recovery was skipped: grasp = an arm mid-grasp, budget, cool).
    pub trigger: String,
    /// Committed hypothesis.
    pub choice: String,
    /// Whether recovery ran at this step.
    pub triggered: bool,
    /// Hypotheses scored.
    pub hypotheses: usize,
    /// Cache segments after the step.
    pub cache_chunks: u64,
}

impl DemoRow {
    /// The row of one executed chunk.
    pub fn from_chunk(c: &ChunkOutcome) -> Self {
        let d = &c.decision;
        DemoRow {
            chunk: c.chunk,
            rtt_ms: c.rtt.as_secs_f64() * 1e3,
            server_ms: c.timing.total_ms,
            progress: d.progress,
            accumulated: d.accumulated_progress,
            oracle_phi: c.phi,
            trigger: trigger_cell(d),
            triggered: d.triggered,
            choice: hypothesis_name(d.choice).to_owned(),
            hypotheses: d.hypotheses.len(),
            cache_chunks: c.cache_chunks,
        }
    }
}

/// The trigger column: the reason when recovery ran, the deferral when stagnation was
/// detected but recovery skipped, "-" otherwise.
fn trigger_cell(d: &v1::DecisionRecord) -> String {
    match deferral(d) {
        Some(why) => format!("defer:{why}"),
        None => trigger_name(d.trigger_reason).to_owned(),
    }
}

/// The table's header line.
pub const TABLE_HEADER: &str =
    "chunk   rtt_ms  server_ms     p_t     P_t   oracle  trigger      choice    hyp  cache";

fn format_row(r: &DemoRow) -> String {
    let p = r
        .progress
        .map_or("    -".to_owned(), |p| format!("{p:+.3}"));
    format!(
        "{:>5} {:>8.1} {:>10.1} {:>7} {:>7.3} {:>8.3}  {:<11}  {:<8} {:>4} {:>6}",
        r.chunk,
        r.rtt_ms,
        r.server_ms,
        p,
        r.accumulated,
        r.oracle_phi,
        r.trigger,
        r.choice,
        r.hypotheses,
        r.cache_chunks
    )
}

/// Runs one demo episode and writes the table to `out`. Returns the rows.
pub async fn run(opts: &DemoOptions, out: &mut (dyn Write + Send)) -> Result<Vec<DemoRow>> {
    let mut conn = Connection::connect(&opts.server, opts.api_key.clone()).await?;
    let info = &conn.info;
    let chunk = info.chunk.unwrap_or_default();
    writeln!(
        out,
        "fare demo: {} cameras ({}), {} actions x {} channels per chunk, {} keyframes per chunk, model {}",
        conn.cameras.len(),
        info.cameras.iter().map(|c| format!("{} {}x{}", c.name, c.height, c.width)).collect::<Vec<_>>().join(", "),
        chunk.actions_per_chunk,
        conn.channels,
        chunk.keyframes_per_chunk,
        info.model.as_ref().map_or("?".into(), |m| m.source.clone()),
    )?;
    if let Some(dir) = &opts.trace_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let goal = conn
            .scene(opts.seed, &opts.failures)
            .goal()
            .render(&conn.cameras);
        goal[0].save(dir.join("goal_view0.png"))?;
    }
    let spec = EpisodeSpec {
        seed: opts.seed,
        instruction: opts.instruction.clone(),
        failures: opts.failures.clone(),
        max_chunks: opts.chunks,
        max_steps: None,
        end_on_success: true,
        fare: opts.fare.clone(),
        fare_enabled: opts.fare_enabled,
        encoding: opts.encoding,
        robot_state: true,
    };
    writeln!(
        out,
        "{:?}, seed {}, failures: {}",
        opts.instruction,
        opts.seed,
        failures_label(&opts.failures)
    )?;
    writeln!(out, "{TABLE_HEADER}")?;
    let bar = if opts.progress_bar {
        indicatif::ProgressBar::new(u64::from(opts.chunks))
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
        let row = DemoRow::from_chunk(c);
        bar.suspend(|| writeln!(out, "{}", format_row(&row)))?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use fare_proto::v1::Hypothesis;

    #[test]
    fn fare_overrides_parse_and_name_bad_keys() {
        assert_eq!(fare_overrides(&[]).unwrap(), None);
        let f = fare_overrides(&[
            "trigger=false".into(),
            "tau_g = 10".into(),
            "n_s=3".into(),
            "hypotheses=continue,reset".into(),
        ])
        .unwrap()
        .unwrap();
        assert_eq!(f.trigger, Some(false));
        assert_eq!(f.tau_g, Some(10.0));
        assert_eq!(f.n_s, Some(3));
        assert_eq!(
            f.hypotheses,
            vec![Hypothesis::Continue as i32, Hypothesis::Reset as i32]
        );
        for (bad, want) in [
            ("tau_x=1", "unknown key"),
            ("trigger=maybe", "expected true or false"),
            ("n_k=-1", "expected a count"),
            ("hypotheses=continue,undo", "unknown hypothesis"),
            ("trigger", "expected KEY=VALUE"),
        ] {
            let e = fare_overrides(&[bad.into()]).unwrap_err().to_string();
            assert!(e.contains(want), "{bad}: {e}");
        }
    }
}
