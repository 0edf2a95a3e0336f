//! `fare-lab bench-effect`: FaRe against the base model in closed loop, on [`fare_sim`]'s
//! pick-and-place task with injected execution failures and the trained `bench` model.
//!
//! It starts the real server in-process (the same `WamEngine`, FaRe controller, progress
//! sources and session actors as `fare serve`, on 127.0.0.1 with a free port) and drives it
//! over gRPC with [`crate::closed_loop::run_episode`], the loop `fare-lab demo` runs: there is no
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
//! Protocol: episodes end on success or after a budget of executed action steps
//! (`--max-steps`, [`DEFAULT_MAX_STEPS`]), the same for every variant, so a recovery's
//! shorter pinned chunk costs no episode time. Seeds have roles ([`seed_role`]): training
//! data uses seeds below [`EVALUATION_SEEDS`]`.start`, evaluation runs on
//! [`EVALUATION_SEEDS`] (the default `--seed` is its start) and thresholds calibrated for this
//! bench on seeds from [`CALIBRATION_SEEDS_START`]; a run whose seeds overlap the model's
//! training seeds (its `stats.json`'s `training_seeds`) is refused.
//!
//! Outputs: [`report`] (results.json, results.md, success.png, episodes.jsonl).

pub mod label;
pub mod report;
pub use fare_cli::stats;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use fare_controller::{Ablation, FareConfig};
use fare_progress::BackendKind;
use fare_proto::v1::{self, Hypothesis};
use fare_server::config::{Config, ServeArgs, CHECKPOINT_CONFIG};
use fare_sim::{FailureConfig, FailureKind};
use futures_util::StreamExt;
use serde::Serialize;

use crate::closed_loop::{
    deferral, hypothesis_name, run_episode, trigger_name, Connection, EpisodeOutcome, EpisodeSpec,
    WireEncoding,
};
use fare_cli::local::LocalServer;

/// The seeds evaluation runs on (training data stays below their start).
pub const EVALUATION_SEEDS: std::ops::Range<u64> = 1000..2000;
/// Thresholds calibrated for this bench (e.g. `tau_g`) are chosen on seeds from here on,
/// never on the evaluation seeds.
pub const CALIBRATION_SEEDS_START: u64 = 2000;
/// The default step budget of an episode: twice the longest nominal episode of fare-sim's
/// expert (176 steps on seeds 0..900 from home, as recorded for the bench model).
pub const DEFAULT_MAX_STEPS: u64 = 352;

/// What a run's seeds are for: `evaluation` (inside [`EVALUATION_SEEDS`]), `calibration`
/// (from [`CALIBRATION_SEEDS_START`]) or `training range` (below the evaluation seeds: only
/// for a model whose training seeds are known not to overlap). A run that straddles two
/// ranges is refused, so that one results file never mixes them.
pub fn seed_role(first: u64, episodes: u32) -> Result<&'static str> {
    let last = first + u64::from(episodes.max(1)) - 1;
    let role = |s: u64| {
        if s >= CALIBRATION_SEEDS_START {
            "calibration"
        } else if EVALUATION_SEEDS.contains(&s) {
            "evaluation"
        } else {
            "training range"
        }
    };
    let (a, b) = (role(first), role(last));
    if a != b {
        bail!(
            "--seed {first} --episodes {episodes}: seeds {first}..={last} span the {a} and {b}              seeds (evaluation {}..{}, calibration from {CALIBRATION_SEEDS_START}); run them              separately",
            EVALUATION_SEEDS.start,
            EVALUATION_SEEDS.end
        );
    }
    Ok(a)
}

/// The seeds a checkpoint was trained on, as inclusive ranges, from its `stats.json`
/// (`training_seeds`, written by training/train.py); `None` when it records none.
pub fn training_seeds(model_dir: &Path) -> Result<Option<Vec<[u64; 2]>>> {
    let path = model_dir.join("stats.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    let Some(ranges) = v.get("training_seeds") else {
        return Ok(None);
    };
    serde_json::from_value(ranges.clone())
        .map(Some)
        .with_context(|| format!("{}: training_seeds", path.display()))
}

/// Refuses seeds `first..first+episodes` when they overlap `trained` (the model's training
/// seeds): an evaluation on training scenes flatters the model.
pub fn check_seed_overlap(first: u64, episodes: u32, trained: &[[u64; 2]]) -> Result<()> {
    let last = first + u64::from(episodes.max(1)) - 1;
    if let Some([a, b]) = trained.iter().find(|[a, b]| *a <= last && first <= *b) {
        bail!(
            "--seed {first} --episodes {episodes}: seeds {}..={} were training seeds of this \
             model (stats.json training_seeds include {a}..={b}); evaluate on seeds from {} \
             (the default) and calibrate on seeds from {CALIBRATION_SEEDS_START}",
            first.max(*a),
            last.min(*b),
            EVALUATION_SEEDS.start
        );
    }
    Ok(())
}

/// The committed bench checkpoint in the source tree (fixed at build time).
pub const DEFAULT_MODEL_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/bench-v3");

/// The committed bench checkpoint, found in the source tree (fixed at build time).
pub fn default_model_dir() -> PathBuf {
    PathBuf::from(DEFAULT_MODEL_DIR)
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

/// Where p_t of executed chunks and p̂ of imagined frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressSource {
    /// p_t: the simulator's true progress hop (the `client` backend); p̂: the learned
    /// progress model (`fare-grm`) over the `openai` backend.
    Oracle,
    /// p_t and p̂ both from the learned progress model over the `openai` backend, the way a
    /// deployment with GRM runs.
    Grm,
    /// p_t: the simulator's true hop; p̂: the goal-image backend (the setting of the runs
    /// published before the learned model existed).
    OracleGoal,
    /// The goal-image backend for executed and imagined frames alike.
    Goal,
}

impl ProgressSource {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            ProgressSource::Oracle => "oracle",
            ProgressSource::Grm => "grm",
            ProgressSource::OracleGoal => "oracle-goal",
            ProgressSource::Goal => "goal",
        }
    }

    /// The backends of (executed, imagined).
    pub fn backends(self) -> (BackendKind, BackendKind) {
        match self {
            ProgressSource::Oracle => (BackendKind::Client, BackendKind::Openai),
            ProgressSource::Grm => (BackendKind::Openai, BackendKind::Openai),
            ProgressSource::OracleGoal => (BackendKind::Client, BackendKind::Goal),
            ProgressSource::Goal => (BackendKind::Goal, BackendKind::Goal),
        }
    }

    /// Whether a role uses the learned model.
    pub fn uses_model(self) -> bool {
        let (e, i) = self.backends();
        e == BackendKind::Openai || i == BackendKind::Openai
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

/// `fare-lab bench-effect` arguments.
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
    /// Source of p_t for executed chunks and of p̂ for imagined frames.
    #[arg(long, value_enum, default_value_t = ProgressSource::Oracle)]
    pub progress: ProgressSource,
    /// The learned progress model's folder, served in this process on a loopback port
    /// (default: the committed `models/grm-sim`).
    #[arg(long)]
    pub grm_model: Option<PathBuf>,
    /// Use a progress endpoint already running here (its `/v1` base URL, e.g. one started
    /// with `fare-lab progress-serve`) instead of serving `--grm-model` in this process.
    #[arg(long)]
    pub progress_url: Option<String>,
    /// Print the results object on stdout as JSON (the table is not printed).
    #[arg(long)]
    pub json: bool,
    /// Folder for results.json, results.md, success.png and episodes.jsonl.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The checkpoint folder (with its fare.toml); default: the committed bench model.
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// First episode seed: evaluation seeds by default (1000..2000); calibration runs use
    /// 2000 and up. Seeds the model was trained on are refused.
    #[arg(long, default_value_t = EVALUATION_SEEDS.start)]
    pub seed: u64,
    /// Executed action steps per episode at most, the same budget for every variant (an
    /// episode also ends when the task succeeds).
    #[arg(long, default_value_t = DEFAULT_MAX_STEPS)]
    pub max_steps: u64,
    /// Chunks per episode at most, on top of the step budget (default: none).
    #[arg(long)]
    pub max_chunks: Option<u32>,
    /// Record server traces of every session here (for `fare-lab plot`).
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
    /// Episodes run at once, each its own session on the one server (results do not
    /// depend on it: every episode is seeded by its own seed).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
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
    /// Every time the policy closed a gripper on its own (grasps and misses; not the
    /// injected misses): (action step, horizontal distance from the gripper to the block).
    pub closes: Vec<(u64, f32)>,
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
            closes: ep
                .events
                .iter()
                .filter_map(|e| match e.kind {
                    fare_sim::EventKind::ClosedAway { distance, .. }
                    | fare_sim::EventKind::Grasp { distance, .. } => Some((e.step, distance)),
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

/// The learned progress model served in this process on a loopback port.
struct LocalGrm {
    addr: std::net::SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl LocalGrm {
    async fn start(dir: Option<&Path>) -> Result<Self> {
        let dir = dir.map_or_else(crate::grm::default_grm_dir, Path::to_owned);
        let model = fare_grm::GrmModel::load(&dir)
            .with_context(|| format!("--grm-model {}", dir.display()))?;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(fare_grm::serve(
            std::sync::Arc::new(model),
            fare_grm::ServeOptions::default(),
            listener,
            async {
                let _ = stopped.await;
            },
        ));
        Ok(Self { addr, stop, task })
    }

    fn url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    async fn shutdown(self) {
        let _ = self.stop.send(());
        let _ = self.task.await;
    }
}

pub(crate) fn resolve_model(dir: &Path) -> Result<Config> {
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
/// `progress_url` is the learned model's endpoint for the sources that use it.
pub fn server_config(args: &BenchEffectArgs, progress_url: Option<&str>) -> Result<Config> {
    let dir = args.model_dir.clone().unwrap_or_else(default_model_dir);
    let mut cfg = resolve_model(&dir)?;
    (cfg.progress.executed, cfg.progress.imagined) = args.progress.backends();
    if args.progress.uses_model() {
        let url = progress_url.context("the learned progress model's URL")?;
        cfg.progress.openai.base_url = url.to_owned();
        cfg.progress.openai.model = fare_grm::server::DEFAULT_MODEL_ID.to_owned();
    }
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
    if args.max_chunks == Some(0) {
        bail!("--max-chunks: at least 1");
    }
    if args.max_steps == 0 {
        bail!("--max-steps: at least 1");
    }
    seed_role(args.seed, args.episodes)?;
    let dir = args.model_dir.clone().unwrap_or_else(default_model_dir);
    match training_seeds(&dir)? {
        Some(trained) => check_seed_overlap(args.seed, args.episodes, &trained)?,
        None => eprintln!(
            "warning: {} records no training seeds (stats.json training_seeds): seeds {}..{} \
             cannot be checked against them",
            dir.display(),
            args.seed,
            args.seed + u64::from(args.episodes)
        ),
    }
    if args.variants.is_empty() {
        bail!("--variants: at least one");
    }
    let t0 = Instant::now();
    let grm = match (&args.progress_url, args.progress.uses_model()) {
        (None, true) => Some(LocalGrm::start(args.grm_model.as_deref()).await?),
        _ => None,
    };
    let url = args
        .progress_url
        .clone()
        .or_else(|| grm.as_ref().map(LocalGrm::url));
    let cfg = server_config(args, url.as_deref())?;
    let model = cfg.model.source_detail();
    let server = LocalServer::start(cfg).await?;
    let result = drive(args, &server.addr().to_string()).await;
    server.shutdown().await?;
    if let Some(g) = grm {
        g.shutdown().await;
    }
    Ok(Run {
        episodes: result?,
        wall: t0.elapsed(),
        model,
    })
}

async fn drive(args: &BenchEffectArgs, addr: &str) -> Result<Vec<EpisodeRecord>> {
    let conn = Connection::connect(addr, None).await?;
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
        let mut plain = PlainProgress::new(args, variant.name(), args.episodes as usize);
        let mut successes = 0;
        let mut recovered = Vec::new();
        let mut outcomes = futures_util::stream::iter(0..u64::from(args.episodes))
            .map(|i| {
                let mut conn = conn.clone();
                let fare = fare.clone();
                async move {
                    let seed = args.seed + i;
                    episode(&mut conn, args, seed, fare, fare_enabled)
                        .await
                        .with_context(|| format!("variant {}, seed {seed}", variant.name()))
                        .map(|ep| (seed, ep))
                }
            })
            .buffered(args.jobs.max(1));
        let mut done = 0;
        while let Some(outcome) = outcomes.next().await {
            let (seed, ep) = outcome?;
            let rec = EpisodeRecord::new(variant, seed, &ep);
            successes += usize::from(rec.success);
            if let Some(first) = label::first_recovery(&ep) {
                recovered.push((records.len(), first));
            }
            records.push(rec);
            done += 1;
            progress.inc(1);
            progress.set_message(format!("success {successes}/{done}"));
            plain.tick(done, &format!("success {successes}/{done}"));
        }
        drop(outcomes);
        progress.finish();
        let Some(settings) = fare.as_ref().filter(|_| args.label_hypotheses) else {
            continue;
        };
        let progress = bar(recovered.len(), format!("label {}", variant.name()));
        let mut plain =
            PlainProgress::new(args, &format!("label {}", variant.name()), recovered.len());
        // Every forced run of every recovered episode, `--jobs` at a time, in order.
        let runs: Vec<(usize, Hypothesis)> = recovered
            .iter()
            .flat_map(|&(at, _)| label::FORCED.map(|h| (at, h)))
            .collect();
        let mut forced_runs = futures_util::stream::iter(runs)
            .map(|(at, h)| {
                let mut conn = conn.clone();
                let seed = records[at].seed;
                let s = label::forced_settings(settings, h);
                async move {
                    episode(&mut conn, args, seed, Some(s), fare_enabled)
                        .await
                        .with_context(|| {
                            format!(
                                "variant {}, seed {seed}, {} forced",
                                variant.name(),
                                hypothesis_name(h as i32)
                            )
                        })
                        .map(|ep| (at, h, label::Forced::of(&ep)))
                }
            })
            .buffered(args.jobs.max(1));
        let mut forced: BTreeMap<usize, BTreeMap<String, label::Forced>> = BTreeMap::new();
        let mut labelled = 0;
        while let Some(run) = forced_runs.next().await {
            let (at, h, f) = run?;
            let entry = forced.entry(at).or_default();
            entry.insert(hypothesis_name(h as i32).to_owned(), f);
            if entry.len() == label::FORCED.len() {
                labelled += 1;
                progress.inc(1);
                plain.tick(labelled, &format!("{labelled} labelled"));
            }
        }
        drop(forced_runs);
        for (at, (chunk, chosen)) in recovered {
            records[at].label = Some(label::HypothesisLabel {
                chunk,
                chosen: chosen.to_owned(),
                forced: forced.remove(&at).unwrap_or_default(),
            });
        }
        progress.finish();
    }
    Ok(records)
}

/// Progress as plain lines on stderr, for logs (stderr not a terminal, where the bars do not
/// draw): episodes done, rate and ETA, at most every 30 s and at the end.
struct PlainProgress {
    on: bool,
    name: String,
    len: usize,
    started: Instant,
    last: Instant,
}

impl PlainProgress {
    fn new(args: &BenchEffectArgs, name: &str, len: usize) -> Self {
        use std::io::IsTerminal;
        let now = Instant::now();
        Self {
            on: args.progress_bars && !std::io::stderr().is_terminal(),
            name: name.to_owned(),
            len,
            started: now,
            last: now,
        }
    }

    fn tick(&mut self, done: usize, msg: &str) {
        if !self.on || (done < self.len && self.last.elapsed() < Duration::from_secs(30)) {
            return;
        }
        self.last = Instant::now();
        let secs = self.started.elapsed().as_secs_f64();
        let rate = done as f64 / secs.max(1e-9);
        let eta = (self.len - done) as f64 / rate.max(1e-9);
        eprintln!(
            "{}: {done}/{} episodes, {msg}, {:.1} episodes/min, ETA {:.0} s ({:.0} s so far)",
            self.name,
            self.len,
            rate * 60.0,
            eta,
            secs
        );
    }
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
        max_chunks: args
            .max_chunks
            .unwrap_or_else(|| max_chunks_for(args.max_steps)),
        max_steps: Some(args.max_steps),
        end_on_success: true,
        fare,
        fare_enabled,
        encoding: WireEncoding::Rgb8,
        robot_state: !args.without_robot_state,
    };
    run_episode(conn, &spec, |_, _| Ok(())).await
}

/// A chunk cap that the step budget always reaches first: every chunk executes at least
/// one latent frame's steps (16 for the bench model; a pinned chunk) and chunk 0 may
/// execute none.
fn max_chunks_for(max_steps: u64) -> u32 {
    u32::try_from(max_steps / 16 + 2).unwrap_or(u32::MAX)
}

/// `fare-lab bench-effect`: runs, writes `--out`, prints the table (or the JSON).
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
    fn seeds_have_roles_and_training_seeds_are_refused() {
        assert_eq!(seed_role(1000, 100).unwrap(), "evaluation");
        assert_eq!(seed_role(1900, 100).unwrap(), "evaluation");
        assert_eq!(seed_role(2000, 50).unwrap(), "calibration");
        assert_eq!(seed_role(3, 2).unwrap(), "training range");
        let e = seed_role(1950, 100).unwrap_err().to_string();
        assert!(e.contains("evaluation and calibration"), "{e}");
        assert!(seed_role(990, 20).is_err());
        let trained = [[0, 899], [950, 960]];
        check_seed_overlap(1000, 100, &trained).unwrap();
        check_seed_overlap(900, 50, &trained).unwrap();
        let e = check_seed_overlap(890, 20, &trained)
            .unwrap_err()
            .to_string();
        assert!(e.contains("seeds 890..=899 were training seeds"), "{e}");
        assert!(e.contains("--seed 890"), "{e}");
        let e = check_seed_overlap(955, 1, &trained)
            .unwrap_err()
            .to_string();
        assert!(e.contains("955..=955"), "{e}");
        // The step budget is reached before the chunk cap, whatever the chunks' lengths.
        assert!(u64::from(max_chunks_for(DEFAULT_MAX_STEPS)) * 16 > DEFAULT_MAX_STEPS + 16);
    }

    #[test]
    fn training_seeds_are_read_from_the_model_statistics() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(training_seeds(dir.path()).unwrap(), None);
        std::fs::write(dir.path().join("stats.json"), r#"{"seed": 0}"#).unwrap();
        assert_eq!(training_seeds(dir.path()).unwrap(), None);
        std::fs::write(
            dir.path().join("stats.json"),
            r#"{"training_seeds": [[0, 899], [901, 999]]}"#,
        )
        .unwrap();
        assert_eq!(
            training_seeds(dir.path()).unwrap(),
            Some(vec![[0, 899], [901, 999]])
        );
        std::fs::write(
            dir.path().join("stats.json"),
            r#"{"training_seeds": "all"}"#,
        )
        .unwrap();
        let e = format!("{:#}", training_seeds(dir.path()).unwrap_err());
        assert!(e.contains("training_seeds"), "{e}");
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
