//! `fare replay`: re-runs a session trace through the FaRe controller under another
//! configuration (an ablation, other thresholds) and prints the decisions side by side.
//!
//! A trace written by `fare serve --trace-dir D` holds, per chunk, what the controller was
//! given (o_t at its working resolution, the executed actions, p_t), the hypotheses the
//! server generated with their imagined first frames and p̂, and what it committed
//! (`replay` field of each `chunk` line). That is a fare-controller `Recording`; replay never
//! invents data: where the new config asks for hypotheses the run did not generate, or after
//! its commits diverged from the recording, it stops and says so.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use fare_controller::{Ablation, RecordedStep, Recording, ReplayEnd, ReplayOutcome};
use fare_proto::domain::StepDecision;
use fare_server::config::{Config, FareSettings, ServeArgs};
use fare_server::controller::ControllerLayout;
use fare_server::trace::read_trace;

/// `fare replay` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// A session's trace file (`<trace-dir>/<session>/trace.jsonl`).
    pub trace: PathBuf,
    /// A fare config: its `[fare]` keys override the recorded session's settings, and its
    /// `[cameras]` / `[actions]` give the layout (they must be the recorded run's).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// One `[fare]` key as TOML, e.g. `--set trigger=false` or `--set 'hypotheses=["continue","reset"]'`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// A row of the paper's ablation tables (full, no_trigger, no_prefix, no_verification,
    /// hypotheses_c, hypotheses_c_p, hypotheses_c_r, terms_p, terms_p_v, terms_p_m, ...).
    #[arg(long)]
    pub ablation: Option<String>,
}

/// What the trace held, ready to replay.
#[derive(Debug, Clone)]
pub struct LoadedTrace {
    /// The session's recorded FaRe settings.
    pub fare: serde_json::Value,
    /// The controller's recording.
    pub recording: Recording,
    /// The original (triggered, choice) per recorded step.
    pub original: Vec<(bool, String)>,
}

/// Reads a trace file into a [`Recording`].
pub fn load_trace(path: &Path) -> Result<LoadedTrace> {
    let lines = read_trace(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut fare = None;
    let mut initial = None;
    let mut steps = Vec::new();
    let mut original = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        match line["kind"].as_str() {
            Some("session") => fare = Some(line["fare"].clone()),
            Some("chunk") => {
                let Some(rec) = line.get("replay") else {
                    bail!(
                        "line {}: chunk {} has no replay record (FaRe was disabled in that \
                         session, or the trace predates replay records)",
                        i + 1,
                        line["chunk_index"]
                    );
                };
                if let Some(o) = rec.get("initial_observation") {
                    initial = Some(
                        serde_json::from_value(o.clone())
                            .with_context(|| format!("line {}: initial_observation", i + 1))?,
                    );
                } else if let Some(s) = rec.get("step") {
                    let step: RecordedStep = serde_json::from_value(s.clone())
                        .with_context(|| format!("line {}: step", i + 1))?;
                    steps.push(step);
                    let d: StepDecision = serde_json::from_value(line["decision"].clone())
                        .with_context(|| format!("line {}: decision", i + 1))?;
                    original.push((d.triggered(), d.choice().to_string()));
                }
            }
            _ => {}
        }
    }
    let Some(initial_observation) = initial else {
        bail!(
            "{}: no chunk 0 with the initial observation",
            path.display()
        );
    };
    Ok(LoadedTrace {
        fare: fare.with_context(|| format!("{}: no session line", path.display()))?,
        recording: Recording {
            initial_observation,
            steps,
        },
        original,
    })
}

fn ablation(name: &str) -> Result<Ablation> {
    serde_json::from_value(serde_json::Value::String(name.to_owned())).map_err(|_| {
        let all: Vec<String> = Ablation::ALL
            .iter()
            .filter_map(|a| serde_json::to_value(a).ok())
            .filter_map(|v| v.as_str().map(str::to_owned))
            .collect();
        anyhow::anyhow!("unknown ablation {name:?}; one of {}", all.join(", "))
    })
}

/// The recorded settings with the config file's `[fare]` and the `--set` keys over them.
fn settings(recorded: &serde_json::Value, args: &ReplayArgs) -> Result<(FareSettings, Config)> {
    let cfg =
        Config::layered(args.config.as_deref(), &ServeArgs::default()).context("configuration")?;
    let mut table: toml::Table =
        toml::Table::try_from(recorded).context("the trace's FaRe settings")?;
    if let Some(path) = &args.config {
        let text = std::fs::read_to_string(path)?;
        let file: toml::Table = text.parse()?;
        if let Some(toml::Value::Table(f)) = file.get("fare") {
            for (k, v) in f {
                table.insert(k.clone(), v.clone());
            }
        }
    }
    for kv in &args.set {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv:?}: expected KEY=VALUE"))?;
        let value: toml::Table = format!("v = {v}")
            .parse()
            .with_context(|| format!("--set {kv:?}: the value is not TOML"))?;
        table.insert(k.trim().to_owned(), value["v"].clone());
    }
    let s: FareSettings = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| anyhow::anyhow!("[fare] settings: {}", e.message()))?;
    Ok((s, cfg))
}

/// Replays the trace and writes the side-by-side table.
pub fn run(args: &ReplayArgs, out: &mut dyn Write) -> Result<ReplayOutcome> {
    let t = load_trace(&args.trace)?;
    let (s, cfg) = settings(&t.fare, args)?;
    let mut fc = ControllerLayout::from_config(&cfg).fare_config(&s);
    if let Some(a) = &args.ablation {
        fc = fc.with_ablation(ablation(a)?);
    }
    let outcome = fare_controller::replay(&fc, &t.recording)?;
    writeln!(
        out,
        "replaying {} steps of {}",
        t.recording.steps.len(),
        args.trace.display()
    )?;
    writeln!(
        out,
        " step      p_t      P_t  s  k  original             replayed"
    )?;
    for (i, d) in outcome.decisions.iter().enumerate() {
        let (otrig, ochoice) = t.original.get(i).cloned().unwrap_or((false, "?".into()));
        let p = d
            .progress
            .map_or("     -".to_owned(), |p| format!("{p:+.3}"));
        let original = format!("{}{ochoice}", if otrig { "triggered " } else { "" });
        let replayed = format!(
            "{}{}",
            if d.triggered { "triggered " } else { "" },
            d.choice
        );
        writeln!(
            out,
            "{:>5} {p:>8} {:>8.3} {:>2} {:>2}  {original:<20} {replayed}",
            d.step, d.accumulated_progress, d.stagnation_steps, d.peak_stall_steps,
        )?;
    }
    match &outcome.end {
        ReplayEnd::Complete => writeln!(out, "complete")?,
        ReplayEnd::MissingHypotheses {
            step,
            missing,
            reason,
            ..
        } => writeln!(
            out,
            "stopped at step {step}: the recording has no {} ({reason:?})",
            missing
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        )?,
    }
    if let Some(s) = outcome.first_divergence {
        writeln!(out, "first divergence from the recorded commits: step {s}")?;
    }
    Ok(outcome)
}
