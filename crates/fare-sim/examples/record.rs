//! Records a dataset of successful expert episodes (format: `docs/dataset.md`).
//!
//! ```sh
//! cargo run --release -p fare-sim --example record -- \
//!     --episodes 200 --out data/bench --seed 0 --top 64x64 --wrist 32x32 \
//!     --action-per-frame 16
//! ```
//!
//! Seeds `seed`, `seed + 1`, ... are tried until `--episodes` succeed; the unsuccessful
//! ones are skipped (and counted in `meta.json`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Parser;
use fare_sim::dataset::DatasetWriter;
use fare_sim::render::parse_size;
use fare_sim::{run_expert, Cameras, EpisodeConfig, FailureConfig, INSTRUCTION};

/// Record successful expert episodes of the pick-and-place task.
#[derive(Debug, Parser)]
struct Args {
    /// Successful episodes to record.
    #[arg(long, default_value_t = 200)]
    episodes: u64,
    /// Output directory (created; must not hold a dataset already).
    #[arg(long)]
    out: PathBuf,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seeds stay below this bound: recording stops with an error rather than use it (keeps
    /// training seeds apart from evaluation seeds, e.g. `--seed-end 1000`).
    #[arg(long)]
    seed_end: Option<u64>,
    /// Top camera size, HEIGHTxWIDTH.
    #[arg(long, default_value = "256x320")]
    top: String,
    /// Wrist camera size, HEIGHTxWIDTH.
    #[arg(long, default_value = "128x160")]
    wrist: String,
    /// Actions per latent frame (a multiple of 4: 4 keyframes per latent frame).
    #[arg(long, default_value_t = 16)]
    action_per_frame: u32,
    /// Injected failures: none, mix, grasp_miss, slip, release_nudge (the expert recovers;
    /// only successful episodes are kept either way).
    #[arg(long, default_value = "none")]
    failures: String,
    /// Give up an episode after this many steps.
    #[arg(long, default_value_t = 1200)]
    max_steps: u32,
    /// Fraction of episodes whose working arm starts from a random pose over the table
    /// (gripper open or closed) instead of at home, drawn per seed.
    #[arg(long, default_value_t = 0.0)]
    displaced_start: f32,
    /// Fraction of episodes in which the working arm is pushed off course (DART-style) a
    /// few times while approaching, descending or carrying; the expert corrects, and the
    /// pushed steps are listed in the episode's metadata (`pushes`).
    #[arg(long, default_value_t = 0.0)]
    perturb: f32,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let top = parse_size(&args.top, "--top").map_err(anyhow::Error::msg)?;
    let wrist = parse_size(&args.wrist, "--wrist").map_err(anyhow::Error::msg)?;
    if args.action_per_frame == 0 || args.action_per_frame % 4 != 0 {
        bail!(
            "--action-per-frame: must be a positive multiple of 4 (4 keyframes per latent frame), got {}",
            args.action_per_frame
        );
    }
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let failures: FailureConfig = args
        .failures
        .parse()
        .map_err(|e| anyhow::anyhow!("--failures: {e}"))?;
    let cfg = EpisodeConfig {
        cameras: Some(Cameras { top, wrist }),
        action_per_frame: args.action_per_frame,
        keyframe_every: args.action_per_frame / 4,
        max_steps: args.max_steps,
        failures,
        displaced_start: args.displaced_start,
        perturb: fare_sim::PerturbConfig {
            fraction: args.perturb,
            ..Default::default()
        },
        ..Default::default()
    };
    cfg.validate().map_err(anyhow::Error::msg)?;
    let mut writer = DatasetWriter::create(&args.out, INSTRUCTION, &cfg, args.seed)
        .with_context(|| format!("--out {}", args.out.display()))?;

    let bar = indicatif::ProgressBar::new(args.episodes);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes [{elapsed} < {eta}] {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let (mut seed, mut skipped, mut steps, mut displaced, mut pushed) =
        (args.seed, 0u64, 0u64, 0u64, 0u64);
    // (a generous cap, so a broken configuration cannot loop for ever)
    let max_attempts = args.episodes * 4 + 20;
    while (writer.meta().episodes.len() as u64) < args.episodes {
        if seed - args.seed >= max_attempts {
            bail!(
                "only {} of {} episodes succeeded in {max_attempts} seeds",
                writer.meta().episodes.len(),
                args.episodes
            );
        }
        if args.seed_end.is_some_and(|end| seed >= end) {
            bail!(
                "only {} of {} episodes succeeded on seeds {}..{} (--seed-end)",
                writer.meta().episodes.len(),
                args.episodes,
                args.seed,
                seed
            );
        }
        let ep = run_expert(seed, &cfg).map_err(anyhow::Error::msg)?;
        if ep.success() {
            steps += ep.steps() as u64;
            displaced += u64::from(ep.displaced_start);
            pushed += u64::from(!ep.pushes.is_empty());
            writer.add(&ep)?;
            bar.inc(1);
        } else {
            skipped += 1;
            writer.skip()?;
        }
        bar.set_message(format!("seed {seed}, {skipped} unsuccessful skipped"));
        seed += 1;
    }
    bar.finish_and_clear();
    let n = writer.meta().episodes.len() as u64;
    let bytes: u64 = std::fs::read_dir(&args.out)?
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    println!(
        "recorded {n} episodes into {} in {:.1} s: seeds {}..{}, {skipped} unsuccessful skipped, \
         {displaced} from a displaced start, {pushed} pushed, mean {:.1} steps ({:.1} keyframes), {:.1} MB on disk",
        args.out.display(),
        start.elapsed().as_secs_f64(),
        args.seed,
        seed,
        steps as f64 / n as f64,
        steps as f64 / n as f64 / f64::from(cfg.keyframe_every) + 1.0,
        bytes as f64 / 1e6
    );
    Ok(())
}
