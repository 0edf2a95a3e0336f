//! `fare bench-effect`: FaRe against the base model in closed loop, on [`fare_sim`]'s
//! pick-and-place task with injected execution failures and the trained `bench` model.
//!
//! It starts the real server in-process (the same `WamEngine`, FaRe controller, progress
//! sources and session actors as `fare serve`, on 127.0.0.1 with a free port) and drives it
//! over gRPC with [`crate::closed_loop::run_episode`], the loop `fare demo` runs: there is no
//! second session loop. Each variant is a per-session override at CreateSession (`base` turns
//! FaRe off; every other variant is one row of the paper's Tables III–V, applied by
//! [`fare_controller::Ablation::apply`] to the paper's configuration). Every variant runs the
//! same episode seeds, so it sees the same scenes and, because fare-sim keys each failure by
//! the episode seed and the index of the event it applies to, the same injected failures at
//! the same events.
//!
//! Progress sources: `oracle` gives the server the simulator's true progress hop for every
//! executed chunk (the `client` backend) and scores imagined frames with the goal-image
//! backend; `goal` uses the goal-image backend for both. The GRM cannot run here.
//!
//! Outputs: [`report`] (results.json, results.md, success.png, episodes.jsonl).

pub mod label;
pub mod report;
pub mod stats;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use fare_controller::{Ablation, FareConfig};
use fare_proto::v1::{self, Hypothesis};
use fare_server::config::{Config, ProgressBackend, ServeArgs, CHECKPOINT_CONFIG};
use fare_sim::{FailureConfig, FailureKind};
use serde::Serialize;

use crate::closed_loop::{
    deferral, hypothesis_name, run_episode, trigger_name, Connection, EpisodeOutcome, EpisodeSpec,
    WireEncoding,
};
use crate::local::LocalServer;

/// The committed bench checkpoint, found in the source tree (fixed at build time).
pub fn default_model_dir() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/bench-v2"
    ))
}

/// One arm of the experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, clap::ValueEnum)]
pub enum Variant {
    /// FaRe off: the frozen model alone.
    #[value(name = "base")]
    Base,
    /// FaRe with the paper's defaults.
    #[value(name = "fare")]
    Fare,
    /// Table III (i): no trigger (recover at every step).
    #[value(name = "no_trigger")]
    NoTrigger,
    /// Table III (ii): no Prefix.
    #[value(name = "no_prefix")]
    NoPrefix,
    /// Table III (iii): no verification.
    #[value(name = "no_verification")]
    NoVerification,
    /// Table IV: {Continue}.
    #[value(name = "h_c")]
    HC,
    /// Table IV: {Continue, Prefix}.
    #[value(name = "h_cp")]
    HCp,
    /// Table IV: {Continue, Reset}.
    #[value(name = "h_cr")]
    HCr,
    /// Table IV: {Continue, Prefix, Reset}.
    #[value(name = "h_cpr")]
    HCpr,
    /// Table V: progress term only.
    #[value(name = "t_p")]
    TP,
    /// Table V: progress + visual.
    #[value(name = "t_pv")]
    TPv,
    /// Table V: progress + motion.
    #[value(name = "t_pm")]
    TPm,
    /// Table V: progress + visual + motion.
    #[value(name = "t_pvm")]
    TPvm,
}

impl Variant {
    /// Every variant, in table order.
    pub const ALL: [Variant; 13] = [
        Variant::Base,
        Variant::Fare,
        Variant::NoTrigger,
        Variant::NoPrefix,
        Variant::NoVerification,
        Variant::HC,
        Variant::HCp,
        Variant::HCr,
        Variant::HCpr,
        Variant::TP,
        Variant::TPv,
        Variant::TPm,
        Variant::TPvm,
    ];

    /// The name on the command line and in the JSON.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Base => "base",
            Variant::Fare => "fare",
            Variant::NoTrigger => "no_trigger",
            Variant::NoPrefix => "no_prefix",
            Variant::NoVerification => "no_verification",
            Variant::HC => "h_c",
            Variant::HCp => "h_cp",
            Variant::HCr => "h_cr",
            Variant::HCpr => "h_cpr",
            Variant::TP => "t_p",
            Variant::TPv => "t_pv",
            Variant::TPm => "t_pm",
            Variant::TPvm => "t_pvm",
        }
    }

    /// The paper's row (None for `base`).
    pub fn ablation(self) -> Option<Ablation> {
        Some(match self {
            Variant::Base => return None,
            Variant::Fare => Ablation::Full,
            Variant::NoTrigger => Ablation::NoTrigger,
            Variant::NoPrefix => Ablation::NoPrefix,
            Variant::NoVerification => Ablation::NoVerification,
            Variant::HC => Ablation::HypothesesC,
            Variant::HCp => Ablation::HypothesesCP,
            Variant::HCr => Ablation::HypothesesCR,
            Variant::HCpr => Ablation::HypothesesCPR,
            Variant::TP => Ablation::TermsP,
            Variant::TPv => Ablation::TermsPV,
            Variant::TPm => Ablation::TermsPM,
            Variant::TPvm => Ablation::TermsPVM,
        })
    }

    /// The session's FaRe switch and overrides: the row applied to the paper's
    /// configuration, sent as the switches it sets (trigger, verification, hypothesis set,
    /// score terms); every threshold stays the server's.
    pub fn session_settings(self) -> (Option<bool>, Option<v1::FareSettings>) {
        let Some(row) = self.ablation() else {
            return (Some(false), None);
        };
        let mut c = FareConfig::default();
        row.apply(&mut c);
        let v = &c.verification;
        let mut hypotheses = Vec::new();
        for (on, h) in [
            (v.hypotheses.continue_, Hypothesis::Continue),
            (v.hypotheses.prefix, Hypothesis::Prefix),
            (v.hypotheses.reset, Hypothesis::Reset),
        ] {
            if on {
                hypotheses.push(h as i32);
            }
        }
        let settings = v1::FareSettings {
            trigger: Some(c.trigger.enabled),
            verification: Some(v.enabled),
            hypotheses,
            score_progress: Some(v.terms.progress),
            score_visual: Some(v.terms.visual),
            score_motion: Some(v.terms.motion),
            ..Default::default()
        };
        (Some(true), Some(settings))
    }
}

/// Where p_t of executed chunks comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressSource {
    /// The simulator's true progress hop (the `client` backend); goal images for imagined
    /// frames.
    Oracle,
    /// The goal-image backend for executed and imagined frames alike.
    Goal,
}

impl ProgressSource {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            ProgressSource::Oracle => "oracle",
            ProgressSource::Goal => "goal",
        }
    }
}

/// Parses `--failures`: `none`, `mix` (each kind with probability 1/3 at its first chance),
/// one kind (`grasp_miss`, `slip`, `release_nudge`: always), or a comma list of kinds (each
/// of them, always).
pub fn parse_failures(s: &str) -> Result<FailureConfig, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() == 1 {
        return parts[0].parse().map_err(|e| format!("--failures: {e}"));
    }
    let mut cfg = FailureConfig::none();
    for p in parts {
        let kind = FailureKind::ALL
            .into_iter()
            .find(|k| k.name() == p)
            .ok_or_else(|| {
                format!("--failures: unknown failure kind {p:?} in a list (grasp_miss, slip, release_nudge)")
            })?;
        let one = FailureConfig::only(kind);
        match kind {
            FailureKind::GraspMiss => cfg.grasp_miss = one.grasp_miss,
            FailureKind::Slip => cfg.slip = one.slip,
            FailureKind::ReleaseNudge => cfg.release_nudge = one.release_nudge,
        }
    }
    Ok(cfg)
}

/// `fare bench-effect` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchEffectArgs {
    /// Episodes per variant (seeds `--seed` .. `--seed`+N).
    #[arg(long, default_value_t = 200)]
    pub episodes: u32,
    /// Variants, comma-separated (default: every row).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = Variant::ALL.to_vec())]
    pub variants: Vec<Variant>,
    /// Injected failures: none, mix, one kind, or a comma list of kinds.
    #[arg(long, default_value = "mix", value_parser = parse_failures)]
    pub failures: FailureConfig,
    /// Source of p_t for executed chunks.
    #[arg(long, value_enum, default_value_t = ProgressSource::Oracle)]
    pub progress: ProgressSource,
    /// Print the results object on stdout as JSON (the table is not printed).
    #[arg(long)]
    pub json: bool,
    /// Folder for results.json, results.md, success.png and episodes.jsonl.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The checkpoint folder (with its fare.toml); default: the committed bench model.
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Chunks per episode at most (an episode also ends when the task succeeds).
    #[arg(long, default_value_t = 12)]
    pub max_chunks: u32,
    /// Record server traces of every session here (for `fare plot`).
    #[arg(long)]
    pub trace_dir: Option<PathBuf>,
    /// A FaRe override applied to every variant with FaRe on, on top of its row (for sweeps,
    /// e.g. `--fare tau_g=0.05`; repeatable). The default is none: the paper's values.
    #[arg(long = "fare", value_name = "KEY=VALUE")]
    pub fare: Vec<String>,
    /// Do not send the simulator's measured robot state (`Observation.robot_state`): FaRe's
    /// gate and `m_q` then read the executed actions instead (the ablation of
    /// proprioception).
    #[arg(long)]
    pub without_robot_state: bool,
    /// After each variant with FaRe on, run every episode that recovered again once per
    /// hypothesis, forcing it at the first recovery, to label which one would have succeeded
    /// (three more episodes per recovered episode; see `bench_effect::label`).
    #[arg(long)]
    pub label_hypotheses: bool,
    /// Show a progress bar per variant on stderr.
    #[arg(skip = true)]
    pub progress_bars: bool,
}

/// One episode's record (a line of episodes.jsonl).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRecord {
    /// Variant name.
    pub variant: String,
    /// Episode seed.
    pub seed: u64,
    /// Whether the block came to rest on the pad.
    pub success: bool,
    /// The action step at which it did.
    pub success_step: Option<u64>,
    /// Action steps executed.
    pub steps: u64,
    /// Chunks run.
    pub chunks: usize,
    /// Committed recoveries.
    pub recoveries: u32,
    /// Injected failures: (kind, action step).
    pub failures: Vec<(String, u64)>,
    /// At each recovery: the action step before which it ran, what fired it and the
    /// committed hypothesis.
    pub recovery_steps: Vec<(u64, String, String)>,
    /// Deferred recoveries by reason.
    pub deferrals: BTreeMap<String, usize>,
    /// Oracle progress Φ at the end.
    pub final_phi: f32,
    /// Whether an arm ever caught the block.
    pub grasped: bool,
    /// The policy's own misses: (action step, horizontal distance to the block, height) of
    /// each gripper closing with the block out of reach.
    pub closed_away: Vec<(u64, f32, f32)>,
    /// Server time per chunk (ms).
    pub chunk_ms: Vec<f64>,
    /// Engine time of the episode (encode + model, ms).
    pub model_ms: f64,
    /// With `--label-hypotheses`, for an episode that recovered: what forcing each
    /// hypothesis at its first recovery led to.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<label::HypothesisLabel>,
}

impl EpisodeRecord {
    fn new(variant: Variant, seed: u64, ep: &EpisodeOutcome) -> Self {
        let mut recovery_steps = Vec::new();
        let mut deferrals = BTreeMap::new();
        let mut step = 0u64;
        for c in &ep.chunks {
            let d = &c.decision;
            if d.triggered {
                recovery_steps.push((
                    step,
                    trigger_name(d.trigger_reason).to_owned(),
                    hypothesis_name(d.choice).to_owned(),
                ));
            } else if let Some(why) = deferral(d) {
                *deferrals.entry(why.to_owned()).or_insert(0) += 1;
            }
            step += c.executed_steps as u64;
        }
        EpisodeRecord {
            variant: variant.name().to_owned(),
            seed,
            success: ep.success(),
            success_step: ep.success_step,
            steps: ep.steps,
            chunks: ep.chunks.len(),
            recoveries: ep.interventions,
            failures: ep
                .events
                .iter()
                .filter_map(|e| e.kind.failure().map(|k| (k.name().to_owned(), e.step)))
                .collect(),
            recovery_steps,
            deferrals,
            final_phi: ep.final_phi,
            grasped: ep
                .events
                .iter()
                .any(|e| matches!(e.kind, fare_sim::EventKind::Grasp { .. })),
            closed_away: ep
                .events
                .iter()
                .filter_map(|e| match e.kind {
                    fare_sim::EventKind::ClosedAway {
                        distance, height, ..
                    } => Some((e.step, distance, height)),
                    _ => None,
                })
                .collect(),
            chunk_ms: ep.chunks.iter().map(|c| c.timing.total_ms).collect(),
            model_ms: ep
                .chunks
                .iter()
                .map(|c| c.timing.encode_ms + c.timing.model_ms)
                .sum(),
            label: None,
        }
    }

    /// The record without its timings (what must repeat exactly on the same machine).
    pub fn outcome(&self) -> EpisodeRecord {
        EpisodeRecord {
            chunk_ms: Vec::new(),
            model_ms: 0.0,
            ..self.clone()
        }
    }
}

fn resolve_model(dir: &Path) -> Result<Config> {
    if !dir.join(CHECKPOINT_CONFIG).is_file() {
        bail!(
            "--model-dir {}: no {CHECKPOINT_CONFIG} there (a bench checkpoint written by training/train.py has one)",
            dir.display()
        );
    }
    let args = ServeArgs {
        model_dir: Some(dir.to_owned()),
        ..ServeArgs::default()
    };
    Config::layered(None, &args)
        .with_context(|| format!("{}", dir.join(CHECKPOINT_CONFIG).display()))
}

/// The server configuration of a run: the checkpoint's, on a free local port, with the
/// progress source's backends and no metrics exporter.
pub fn server_config(args: &BenchEffectArgs) -> Result<Config> {
    let dir = args.model_dir.clone().unwrap_or_else(default_model_dir);
    let mut cfg = resolve_model(&dir)?;
    cfg.progress.executed = match args.progress {
        ProgressSource::Oracle => ProgressBackend::Client,
        ProgressSource::Goal => ProgressBackend::Goal,
    };
    cfg.progress.imagined = ProgressBackend::Goal;
    if let Some(t) = &args.trace_dir {
        cfg.trace.dir = t.clone();
    }
    cfg.validate().context("bench-effect server config")?;
    Ok(cfg)
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct Run {
    /// Every episode, variant by variant, seeds in order.
    pub episodes: Vec<EpisodeRecord>,
    /// Wall time of the whole run.
    pub wall: Duration,
    /// The model's label.
    pub model: String,
}

/// Runs the experiment: starts the server, runs every variant's episodes, stops it.
pub async fn run_episodes(args: &BenchEffectArgs) -> Result<Run> {
    if args.episodes == 0 {
        bail!("--episodes: at least 1");
    }
    if args.max_chunks == 0 {
        bail!("--max-chunks: at least 1");
    }
    if args.variants.is_empty() {
        bail!("--variants: at least one");
    }
    let t0 = Instant::now();
    let cfg = server_config(args)?;
    let model = cfg.model.source_label();
    let server = LocalServer::start(cfg).await?;
    let result = drive(args, &server.addr().to_string()).await;
    server.shutdown().await?;
    Ok(Run {
        episodes: result?,
        wall: t0.elapsed(),
        model,
    })
}

async fn drive(args: &BenchEffectArgs, addr: &str) -> Result<Vec<EpisodeRecord>> {
    let mut conn = Connection::connect(addr, None).await?;
    let mut records = Vec::new();
    let style = indicatif::ProgressStyle::with_template(
        "{prefix:>16} [{bar:30}] {pos}/{len} {msg} ETA {eta} [{elapsed}]",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
    .progress_chars("=> ");
    let bar = |len: usize, prefix: String| {
        let bar = if args.progress_bars {
            indicatif::ProgressBar::new(len as u64)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_style(style.clone());
        bar.set_prefix(prefix);
        bar
    };
    for &variant in &args.variants {
        let (fare_enabled, mut fare) = variant.session_settings();
        if let Some(f) = fare.as_mut() {
            crate::demo::apply_fare_overrides(f, &args.fare)?;
        }
        let progress = bar(args.episodes as usize, variant.name().to_owned());
        let mut successes = 0;
        let mut recovered = Vec::new();
        for i in 0..u64::from(args.episodes) {
            let seed = args.seed + i;
            let ep = episode(&mut conn, args, seed, fare.clone(), fare_enabled)
                .await
                .with_context(|| format!("variant {}, seed {seed}", variant.name()))?;
            let rec = EpisodeRecord::new(variant, seed, &ep);
            successes += usize::from(rec.success);
            if let Some(first) = label::first_recovery(&ep) {
                recovered.push((records.len(), first));
            }
            records.push(rec);
            progress.inc(1);
            progress.set_message(format!("success {successes}/{}", i + 1));
        }
        progress.finish();
        let Some(settings) = fare.as_ref().filter(|_| args.label_hypotheses) else {
            continue;
        };
        let progress = bar(recovered.len(), format!("label {}", variant.name()));
        for (at, (chunk, chosen)) in recovered {
            let seed = records[at].seed;
            let mut forced = BTreeMap::new();
            for h in label::FORCED {
                let s = label::forced_settings(settings, h);
                let ep = episode(&mut conn, args, seed, Some(s), fare_enabled)
                    .await
                    .with_context(|| {
                        format!(
                            "variant {}, seed {seed}, {} forced",
                            variant.name(),
                            hypothesis_name(h as i32)
                        )
                    })?;
                forced.insert(hypothesis_name(h as i32).to_owned(), label::Forced::of(&ep));
            }
            records[at].label = Some(label::HypothesisLabel {
                chunk,
                chosen: chosen.to_owned(),
                forced,
            });
            progress.inc(1);
        }
        progress.finish();
    }
    Ok(records)
}

/// Runs the episode `seed` of the experiment with these session settings.
async fn episode(
    conn: &mut Connection,
    args: &BenchEffectArgs,
    seed: u64,
    fare: Option<v1::FareSettings>,
    fare_enabled: Option<bool>,
) -> Result<EpisodeOutcome> {
    let spec = EpisodeSpec {
        seed,
        instruction: fare_sim::INSTRUCTION.to_owned(),
        failures: args.failures.clone(),
        max_chunks: args.max_chunks,
        end_on_success: true,
        fare,
        fare_enabled,
        encoding: WireEncoding::Rgb8,
        robot_state: !args.without_robot_state,
    };
    run_episode(conn, &spec, |_, _| Ok(())).await
}

/// `fare bench-effect`: runs, writes `--out`, prints the table (or the JSON).
pub async fn run(
    args: &BenchEffectArgs,
    out: &mut (dyn std::io::Write + Send),
) -> Result<report::Report> {
    let run = run_episodes(args).await?;
    let rep = report::Report::new(args, &run);
    if let Some(dir) = &args.out {
        report::write_all(dir, &rep, &run.episodes)?;
    }
    if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&rep)?)?;
    } else {
        write!(out, "{}", report::markdown(&rep))?;
        if let Some(dir) = &args.out {
            writeln!(
                out,
                "\nwrote {}/results.json, results.md, success.png, episodes.jsonl",
                dir.display()
            )?;
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_are_the_paper_rows() {
        assert_eq!(Variant::Base.session_settings(), (Some(false), None));
        let (on, s) = Variant::Fare.session_settings();
        let s = s.unwrap();
        assert_eq!(on, Some(true));
        assert_eq!(
            (s.trigger, s.verification, s.hypotheses.len()),
            (Some(true), Some(true), 3)
        );
        assert_eq!(
            (s.score_progress, s.score_visual, s.score_motion),
            (Some(true), Some(true), Some(true))
        );
        let s = Variant::NoTrigger.session_settings().1.unwrap();
        assert_eq!(s.trigger, Some(false));
        let s = Variant::NoPrefix.session_settings().1.unwrap();
        assert_eq!(
            s.hypotheses,
            vec![Hypothesis::Continue as i32, Hypothesis::Reset as i32]
        );
        let s = Variant::NoVerification.session_settings().1.unwrap();
        assert_eq!(s.verification, Some(false));
        let s = Variant::HC.session_settings().1.unwrap();
        assert_eq!(s.hypotheses, vec![Hypothesis::Continue as i32]);
        let s = Variant::HCp.session_settings().1.unwrap();
        assert_eq!(
            s.hypotheses,
            vec![Hypothesis::Continue as i32, Hypothesis::Prefix as i32]
        );
        let s = Variant::TPm.session_settings().1.unwrap();
        assert_eq!(
            (s.score_progress, s.score_visual, s.score_motion),
            (Some(true), Some(false), Some(true))
        );
        let s = Variant::TP.session_settings().1.unwrap();
        assert_eq!((s.score_visual, s.score_motion), (Some(false), Some(false)));
        // Names are unique and match clap's.
        use clap::ValueEnum;
        for v in Variant::ALL {
            assert_eq!(v.to_possible_value().unwrap().get_name(), v.name());
        }
    }

    #[test]
    fn failures_parse_presets_and_lists() {
        assert!(parse_failures("none").unwrap().is_none());
        assert_eq!(parse_failures("mix").unwrap(), FailureConfig::mix());
        assert_eq!(
            parse_failures("slip").unwrap(),
            FailureConfig::only(FailureKind::Slip)
        );
        let both = parse_failures("grasp_miss, slip").unwrap();
        assert_eq!(both.grasp_miss.probability, 1.0);
        assert_eq!(both.slip.probability, 1.0);
        assert_eq!(both.release_nudge.probability, 0.0);
        let e = parse_failures("slip,wobble").unwrap_err();
        assert!(e.contains("wobble"), "{e}");
        assert!(parse_failures("often").unwrap_err().contains("--failures"));
    }
}
