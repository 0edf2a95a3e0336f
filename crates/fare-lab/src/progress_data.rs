//! `fare-lab progress-data`: frames of fare-sim labelled with their true progress Φ, for
//! training and evaluating the learned hop-progress model (`fare-grm`).
//!
//! Two sources, each on its own seeds:
//! - **expert episodes** (`fare-sim`'s scripted expert, closed-loop on the true state):
//!   from home, from displaced starts, with DART-style pushes, and with injected failures
//!   (a missed grasp, a slip, a nudged release) that the expert then recovers from. Every
//!   keyframe (each 4 action steps) is a real frame.
//! - **policy episodes**: the bench world-action model itself in closed loop (the same
//!   engine the server runs: ingest, generate, decode, commit), with injected failures in a
//!   share of them and, at a share of its chunks, a forced Prefix or Reset committed instead
//!   of Continue (so that revised histories and the failures they lead to are seen). For each
//!   chunk the decoded **imagined** frame at the scoring horizon is kept with the true Φ
//!   of the state the robot reached at that step by executing that very chunk, and every real
//!   keyframe is kept too.
//!
//! Every frame is passed through the same JPEG encoding fare-progress applies before it
//! sends an image to a progress endpoint (downscale to fit 320x240, quality 90, 4:2:0), then
//! decoded, so the model trains on what it is served.
//!
//! Output folder:
//! - `frames.bin`: per frame the raw RGB8 bytes of its views in camera order (front, left
//!   wrist, right wrist), concatenated; every frame has the same size;
//! - `frames.jsonl`: one line per frame: `episode`, `seed`, `source` (`expert`/`policy`),
//!   `kind` (`real`/`imagined`), `step`, `phi`, `reference` (the index of the episode's
//!   first frame, whose front view is GRM's "reference start"), `revision` (imagined only);
//! - `hops.jsonl`: chunk-long hops `before`, `after` (frame indices), `true_hop`
//!   (fare-sim's relative hop between their Φ), `kind`, `revision`;
//! - `meta.json`: view sizes, counts, seeds and the command's arguments.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use base64::Engine as _;
use fare_progress::openai::encode::encode_data_url;
use fare_proto::domain::{ActionChunk, HypothesisKind, Keyframe, Observation};
use fare_server::engine::{Engine, NoiseKey, Revision, SessionSpec};
use fare_server::wam::WamEngine;
use fare_sim::{Cameras, EpisodeConfig, FailureConfig, PerturbConfig, Sim};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::bench_effect::{default_model_dir, resolve_model};

/// fare-progress's image bound and JPEG quality (its `openai` defaults).
const SEND_MAX: (u32, u32) = (320, 240);
const SEND_QUALITY: u8 = 90;

/// `fare-lab progress-data` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ProgressDataArgs {
    /// Output folder (created; must not hold a dataset already).
    #[arg(long)]
    pub out: PathBuf,
    /// The bench checkpoint whose imagined frames are recorded.
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// First seed of both sources (scene, failures, noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Expert episodes (seeds `--seed`..).
    #[arg(long, default_value_t = 400)]
    pub expert_episodes: u32,
    /// Policy episodes of the bench model (seeds `--seed`..).
    #[arg(long, default_value_t = 100)]
    pub policy_episodes: u32,
    /// Share of the episodes (both sources) with the failure mix injected.
    #[arg(long, default_value_t = 0.5)]
    pub failure_share: f32,
    /// Chance per policy chunk (after the first) of committing a forced Prefix or Reset.
    #[arg(long, default_value_t = 0.2)]
    pub revise_chance: f32,
    /// Action steps per policy episode at most.
    #[arg(long, default_value_t = 352)]
    pub max_steps: u64,
}

#[derive(Serialize)]
struct FrameLine<'a> {
    episode: u32,
    seed: u64,
    source: &'a str,
    kind: &'a str,
    step: u64,
    phi: f32,
    reference: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    revision: Option<&'a str>,
}

#[derive(Serialize)]
struct HopLine<'a> {
    before: u64,
    after: u64,
    true_hop: f32,
    kind: &'a str,
    source: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    revision: Option<&'a str>,
}

struct Writer {
    bin: BufWriter<File>,
    frames: BufWriter<File>,
    hops: BufWriter<File>,
    sizes: Vec<(u32, u32)>,
    count: u64,
    hop_count: u64,
    imagined: u64,
}

impl Writer {
    fn create(dir: &Path, sizes: Vec<(u32, u32)>) -> Result<Self> {
        if dir.join("frames.bin").exists() {
            bail!("--out {}: holds a dataset already", dir.display());
        }
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let open = |name: &str| -> Result<BufWriter<File>> {
            let p = dir.join(name);
            Ok(BufWriter::new(
                File::create(&p).with_context(|| format!("creating {}", p.display()))?,
            ))
        };
        Ok(Self {
            bin: open("frames.bin")?,
            frames: open("frames.jsonl")?,
            hops: open("hops.jsonl")?,
            sizes,
            count: 0,
            hop_count: 0,
            imagined: 0,
        })
    }

    /// Writes one frame (its views as they would be served) and returns its index.
    fn frame(&mut self, views: &[RgbImage], line: &FrameLine<'_>) -> Result<u64> {
        if views.len() != self.sizes.len() {
            bail!(
                "a frame has {} views, expected {}",
                views.len(),
                self.sizes.len()
            );
        }
        for (v, &(h, w)) in views.iter().zip(&self.sizes) {
            let served = as_served(v)?;
            if served.dimensions() != (w, h) {
                bail!(
                    "a view is {}x{} after encoding, expected {w}x{h}",
                    served.width(),
                    served.height()
                );
            }
            self.bin.write_all(served.as_raw())?;
        }
        serde_json::to_writer(&mut self.frames, line)?;
        self.frames.write_all(b"\n")?;
        if line.kind == "imagined" {
            self.imagined += 1;
        }
        self.count += 1;
        Ok(self.count - 1)
    }

    fn hop(&mut self, line: &HopLine<'_>) -> Result<()> {
        serde_json::to_writer(&mut self.hops, line)?;
        self.hops.write_all(b"\n")?;
        self.hop_count += 1;
        Ok(())
    }

    fn finish(mut self) -> Result<(u64, u64, u64)> {
        self.bin.flush()?;
        self.frames.flush()?;
        self.hops.flush()?;
        Ok((self.count, self.hop_count, self.imagined))
    }
}

/// The view as a progress endpoint receives it from fare-progress: JPEG-encoded the same
/// way, then decoded.
fn as_served(img: &RgbImage) -> Result<RgbImage> {
    let url = encode_data_url(img, SEND_MAX.0, SEND_MAX.1, SEND_QUALITY)
        .map_err(|e| anyhow::anyhow!("encoding a view: {e}"))?;
    let b64 = url
        .split_once(',')
        .map(|(_, b)| b)
        .context("a data URL without a comma")?;
    let jpeg = base64::engine::general_purpose::STANDARD.decode(b64)?;
    Ok(image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg)?.to_rgb8())
}

fn failures_for(rng: &mut ChaCha8Rng, share: f32) -> FailureConfig {
    if rng.random::<f32>() < share {
        FailureConfig::mix()
    } else {
        FailureConfig::none()
    }
}

/// Runs both sources and writes the dataset.
pub fn run(args: &ProgressDataArgs) -> Result<()> {
    for (name, v) in [
        ("--failure-share", args.failure_share),
        ("--revise-chance", args.revise_chance),
    ] {
        if !(0.0..=1.0).contains(&v) {
            bail!("{name}: a fraction in [0, 1], got {v}");
        }
    }
    let dir = args.model_dir.clone().unwrap_or_else(default_model_dir);
    let cfg = resolve_model(&dir)?;
    let engine = WamEngine::new(&cfg, None).context("the bench model's config")?;
    let sizes: Vec<(u32, u32)> = engine
        .info()
        .cameras
        .iter()
        .map(|c| (c.height, c.width))
        .collect();
    let cameras = Cameras {
        top: sizes[0],
        wrist: sizes[1],
    };
    if sizes.len() != 3 || sizes[1] != sizes[2] {
        bail!("the bench model must have a front view and two wrist views of one size");
    }
    let mut w = Writer::create(&args.out, sizes.clone())?;
    let t0 = std::time::Instant::now();
    let mut episode = 0u32;
    for i in 0..args.expert_episodes {
        let seed = args.seed + u64::from(i);
        expert_episode(&mut w, episode, seed, cameras, args.failure_share)?;
        episode += 1;
        if (i + 1) % 50 == 0 {
            eprintln!(
                "expert {}/{} ({} frames, {:.0} s)",
                i + 1,
                args.expert_episodes,
                w.count,
                t0.elapsed().as_secs_f64()
            );
        }
    }
    if args.policy_episodes > 0 {
        engine.warm_up().context("loading the bench model")?;
    }
    for i in 0..args.policy_episodes {
        let seed = args.seed + u64::from(i);
        policy_episode(&engine, &cfg, &mut w, episode, seed, args)?;
        episode += 1;
        eprintln!(
            "policy {}/{} ({} frames, {} imagined, {:.0} s)",
            i + 1,
            args.policy_episodes,
            w.count,
            w.imagined,
            t0.elapsed().as_secs_f64()
        );
    }
    let (frames, hops, imagined) = w.finish()?;
    let meta = serde_json::json!({
        "format": "fare-progress-data",
        "version": 1,
        "views": sizes.iter().map(|(h, w)| [h, w]).collect::<Vec<_>>(),
        "frame_bytes": sizes.iter().map(|(h, w)| h * w * 3).sum::<u32>(),
        "frames": frames,
        "imagined_frames": imagined,
        "hops": hops,
        "seeds": [args.seed, args.seed + u64::from(args.expert_episodes.max(args.policy_episodes))],
        "model_dir": dir.display().to_string(),
        "args": {
            "seed": args.seed,
            "expert_episodes": args.expert_episodes,
            "policy_episodes": args.policy_episodes,
            "failure_share": args.failure_share,
            "revise_chance": args.revise_chance,
            "max_steps": args.max_steps,
        },
        "wall_s": t0.elapsed().as_secs_f64(),
    });
    std::fs::write(
        args.out.join("meta.json"),
        serde_json::to_string_pretty(&meta)? + "\n",
    )?;
    eprintln!(
        "wrote {frames} frames ({imagined} imagined) and {hops} hops to {} in {:.0} s",
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One expert episode: every keyframe, and hops one chunk (8 keyframes) long.
fn expert_episode(
    w: &mut Writer,
    episode: u32,
    seed: u64,
    cameras: Cameras,
    failure_share: f32,
) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6772_6d2d_6578_7074);
    let form = rng.random_range(0..3u8);
    let cfg = EpisodeConfig {
        cameras: Some(cameras),
        failures: failures_for(&mut rng, failure_share),
        displaced_start: if form == 1 { 1.0 } else { 0.0 },
        perturb: PerturbConfig {
            fraction: if form == 2 { 1.0 } else { 0.0 },
            ..PerturbConfig::default()
        },
        ..EpisodeConfig::default()
    };
    let ep = fare_sim::run_expert(seed, &cfg).map_err(anyhow::Error::msg)?;
    let every = u64::from(cfg.keyframe_every);
    let per_chunk = (32 / every.max(1)) as usize;
    let mut idx = Vec::with_capacity(ep.keyframes());
    // The episode's first frame is written next: it is every frame's reference start.
    let reference = w.count;
    for k in 0..ep.keyframes() {
        let views: Vec<RgbImage> = ep.views.iter().map(|v| v[k].clone()).collect();
        let i = w.frame(
            &views,
            &FrameLine {
                episode,
                seed,
                source: "expert",
                kind: "real",
                step: k as u64 * every,
                phi: ep.progress[k],
                reference,
                revision: None,
            },
        )?;
        idx.push(i);
    }
    for k in (0..ep.keyframes()).step_by(per_chunk / 2) {
        let j = k + per_chunk;
        if j < ep.keyframes() {
            w.hop(&HopLine {
                before: idx[k],
                after: idx[j],
                true_hop: fare_sim::hop(ep.progress[k], ep.progress[j]),
                kind: "real",
                source: "expert",
                revision: None,
            })?;
        }
    }
    Ok(())
}

fn revision_name(r: &Revision) -> &'static str {
    match r {
        Revision::Continue => "continue",
        Revision::Prefix { .. } => "prefix",
        Revision::Reset => "reset",
    }
}

/// One closed-loop episode of the bench model.
fn policy_episode(
    engine: &WamEngine,
    cfg: &fare_server::Config,
    w: &mut Writer,
    episode: u32,
    seed: u64,
    args: &ProgressDataArgs,
) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6772_6d2d_706f_6c69);
    let failures = failures_for(&mut rng, args.failure_share);
    let mut sim = Sim::robotwin(seed).with_failures(failures);
    let info = engine.info();
    let cams: Vec<(u32, u32)> = info.cameras.iter().map(|c| (c.height, c.width)).collect();
    let spec = SessionSpec {
        id: format!("progress-data-{seed}"),
        instruction: fare_sim::INSTRUCTION.to_owned(),
        seed,
        goal: None,
        fare: cfg.fare.clone(),
    };
    let mut session = engine.open_session(&spec)?;
    let current = sim.render(&cams);
    let mut phi_now = sim.phi();
    let reference = w.count;
    let mut now_idx = w.frame(
        &current,
        &FrameLine {
            episode,
            seed,
            source: "policy",
            kind: "real",
            step: 0,
            phi: phi_now,
            reference,
            revision: None,
        },
    )?;
    let mut obs = Observation {
        keyframes: Arc::new(vec![Keyframe {
            views: current.clone(),
            capture_time_s: 0.0,
        }]),
        executed_actions: None,
        robot_state: None,
        client_progress: None,
        expected_chunk_index: None,
    };
    let mut chunk = 0u64;
    while sim.steps_done() < args.max_steps && !sim.succeeded() {
        let branch = Arc::new(engine.ingest(&session, &obs)?);
        let held = session.cache().held_chunks();
        let revision = if chunk > 0 && rng.random::<f32>() < args.revise_chance {
            if held >= 2 && rng.random::<bool>() {
                Revision::Prefix {
                    anchor: rng.random_range(0..held - 1),
                }
            } else {
                Revision::Reset
            }
        } else {
            Revision::Continue
        };
        let kind = match revision {
            Revision::Continue => HypothesisKind::Continue,
            Revision::Prefix { .. } => HypothesisKind::Prefix,
            Revision::Reset => HypothesisKind::Reset,
        };
        let cand = engine.generate(
            &branch,
            revision,
            NoiseKey {
                chunk_index: chunk,
                hypothesis: kind,
            },
        )?;
        let imagined = engine.imagined_views(&cand)?;
        let summary = engine.summary(&cand);
        let actions: ActionChunk = summary.actions.clone();
        let scored = summary.scored_steps as usize;
        let want_keyframes = info.next_after(summary.pinned_steps > 0).keyframes.max(1);
        engine.commit(&mut session, branch, cand)?;
        let (steps, channels) = (actions.steps, actions.channels);
        if channels != sim.channels() {
            bail!(
                "the model acts on {channels} channels, the robot has {}",
                sim.channels()
            );
        }
        let per_keyframe = (steps / want_keyframes).max(1);
        let mut executed = Vec::with_capacity(actions.data.len());
        let mut keyframes = Vec::new();
        let mut phi_at_horizon = None;
        let phi_before = phi_now;
        let before_idx = now_idx;
        for t in 0..steps {
            if sim.steps_done() >= args.max_steps || sim.succeeded() {
                break;
            }
            executed.extend(sim.step(&actions.data[t * channels..(t + 1) * channels]));
            if t + 1 == scored {
                phi_at_horizon = Some(sim.phi());
            }
            if (t + 1) % per_keyframe == 0 && keyframes.len() < want_keyframes {
                let views = sim.render(&cams);
                let i = w.frame(
                    &views,
                    &FrameLine {
                        episode,
                        seed,
                        source: "policy",
                        kind: "real",
                        step: sim.steps_done(),
                        phi: sim.phi(),
                        reference,
                        revision: None,
                    },
                )?;
                now_idx = i;
                phi_now = sim.phi();
                keyframes.push(Keyframe {
                    views,
                    capture_time_s: sim.steps_done() as f64 * 0.04,
                });
            }
        }
        let done = executed.len() / channels.max(1);
        if sim.succeeded() && phi_at_horizon.is_none() {
            // The task ended on the pad before the horizon: the state it depicts is done.
            phi_at_horizon = Some(sim.phi());
        }
        let name = revision_name(&revision);
        if let Some(phi_h) = phi_at_horizon {
            let i = w.frame(
                &imagined.horizon,
                &FrameLine {
                    episode,
                    seed,
                    source: "policy",
                    kind: "imagined",
                    step: sim.steps_done() - done as u64 + scored as u64,
                    phi: phi_h,
                    reference,
                    revision: Some(name),
                },
            )?;
            w.hop(&HopLine {
                before: before_idx,
                after: i,
                true_hop: fare_sim::hop(phi_before, phi_h),
                kind: "imagined",
                source: "policy",
                revision: Some(name),
            })?;
        }
        if now_idx != before_idx {
            w.hop(&HopLine {
                before: before_idx,
                after: now_idx,
                true_hop: fare_sim::hop(phi_before, phi_now),
                kind: "real",
                source: "policy",
                revision: None,
            })?;
        }
        if done < steps || keyframes.is_empty() {
            break;
        }
        obs = Observation {
            keyframes: Arc::new(keyframes),
            executed_actions: Some(ActionChunk {
                data: executed,
                steps,
                channels,
            }),
            robot_state: None,
            client_progress: None,
            expected_chunk_index: None,
        };
        chunk += 1;
    }
    Ok(())
}
