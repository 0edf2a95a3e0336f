//! The server's costs, through `fare serve`'s own code path: a server in this process
//! ([`LocalServer`]: the same engine, FaRe controller, progress sources and session actors),
//! its steps called directly on the session manager and over loopback gRPC, and the parts of
//! a recovery step timed alone on the same engine.
//!
//! Four sessions with the same seed and inputs, stepped in turn at every chunk so that a
//! drift of the machine's speed touches all of them alike:
//! - `base`: FaRe off (`fare_enabled = false`);
//! - `fare`: FaRe on, progress rising at every chunk, so the controller runs and never
//!   triggers (the non-recovery step);
//! - `grpc`: the `fare` session's twin, stepped over gRPC (its chunks must equal `fare`'s);
//! - `recovery`: FaRe on with a goal view, client progress that stalls, so FaRe triggers.

use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use fare_proto::domain::{ActionChunk, HypothesisKind, Keyframe, Observation};
use fare_proto::v1;
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_server::config::Config;
use fare_server::engine::{Engine, EngineInfo, NextObservation, NoiseKey, Revision, SessionSpec};
use fare_server::wam::WamEngine;
use image::{Rgb, RgbImage};
use serde::Serialize;

use super::median;
use crate::client::{encode_view, WireEncoding};
use crate::local::LocalServer;
use crate::stats::mean;

/// Instruction of every session.
const INSTRUCTION: &str = "put the red block on the green pad";
/// Seed of every session.
const SEED: u64 = 7;
/// Steps left out of the medians: the initial frame and the first full chunk.
const WARM_STEPS: usize = 2;
/// Client progress of the recovery session per chunk: progress, then stalls (FaRe triggers
/// after `stagnation_steps` of them), progress again, another stall.
const STALLING: [f32; 12] = [0.0, 0.3, 0.3, 0.0, 0.0, 0.2, 0.2, 0.2, 0.2, 0.0, 0.0, 0.2];
/// Client progress of the nominal sessions at every chunk.
const RISING: f32 = 0.1;

/// What [`measure`] found (milliseconds, medians over the steps after [`WARM_STEPS`]).
#[derive(Debug, Clone, Serialize)]
pub struct SessionNumbers {
    /// Steps per session.
    pub steps: usize,
    /// A step with FaRe off, called directly on the session manager.
    pub base_step_ms: f64,
    /// A non-recovery step with FaRe on (the controller ran, did not trigger).
    pub fare_step_ms: f64,
    /// `fare_step_ms / base_step_ms`.
    pub fare_overhead_ratio: f64,
    /// The `fare` session's twin stepped over loopback gRPC: the client's round trip.
    pub grpc_step_ms: f64,
    /// `grpc_step_ms / fare_step_ms`.
    pub grpc_overhead_ratio: f64,
    /// On the same gRPC requests: the round trip minus the server's own time from the
    /// request's arrival (protobuf, HTTP/2, loopback; free of the model's run-to-run noise).
    pub grpc_added_ms: f64,
    /// Recovery steps seen (FaRe triggered).
    pub recovery_steps: usize,
    /// A recovery step, called directly (median over `recovery_steps`).
    pub recovery_step_ms: Option<f64>,
    /// The first recovery step's hypotheses, as FaRe requested them.
    pub recovery_hypotheses: Vec<String>,
    /// The first recovery step's parts timed alone on the engine: ingest (VAE encode and
    /// cache construction), each hypothesis's generation and imagined-frame decode, plus
    /// the step's own progress time (the scoring, as the server reported it).
    pub recovery_parts_ms: Option<f64>,
    /// The first recovery step against `recovery_parts_ms`: waste shows as a ratio above 1
    /// (the step also decodes the wire images and runs the controller, which the parts leave
    /// out, so a step without waste or overlap comes out slightly above 1).
    pub recovery_work_ratio: Option<f64>,
    /// The recovery session's mean step (every step after the warm ones, recoveries
    /// included) against the base session's mean: the paper's per-chunk latency comparison
    /// (its Table: 6200.7 to 6872.4 ms, +10.8%), on an episode that stalls far more often
    /// than the paper's do.
    pub episode_overhead_ratio: f64,
}

/// A textured view (a gradient plus a per-frame offset): not flat, so that the VAE and the
/// goal backend see structure.
fn view(w: u32, h: u32, v: u8) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let t = u32::from(v);
        Rgb([
            ((x * 255 / w.max(1) + t * 7) % 256) as u8,
            ((y * 255 / h.max(1) + t * 3) % 256) as u8,
            (((x + y) * 4 + t * 11) % 256) as u8,
        ])
    })
}

fn views(info: &EngineInfo, v: u8) -> Vec<RgbImage> {
    info.cameras
        .iter()
        .map(|c| view(c.width, c.height, v))
        .collect()
}

fn keyframes(info: &EngineInfo, k: u64, n: usize) -> Vec<Keyframe> {
    (0..n)
        .map(|i| Keyframe {
            views: views(info, (k as usize * 5 + i) as u8),
            capture_time_s: k as f64 + i as f64 * 0.01,
        })
        .collect()
}

/// Executed actions of `steps` steps (a constant, small motion).
fn executed(info: &EngineInfo, steps: usize) -> Option<ActionChunk> {
    let channels = info.channels.len();
    (steps > 0).then(|| ActionChunk {
        data: vec![0.02; steps * channels],
        steps,
        channels,
    })
}

/// The wire form of chunk `k`'s observation (RGB8 views).
fn wire_observation(
    info: &EngineInfo,
    k: u64,
    next: NextObservation,
    progress: Option<f32>,
) -> Result<v1::Observation> {
    let keyframes = keyframes(info, k, next.keyframes)
        .iter()
        .map(|kf| {
            Ok(v1::Keyframe {
                views: kf
                    .views
                    .iter()
                    .map(|v| encode_view(v, WireEncoding::Rgb8))
                    .collect::<Result<_>>()?,
                capture_time_s: kf.capture_time_s,
            })
        })
        .collect::<Result<_>>()?;
    Ok(v1::Observation {
        keyframes,
        executed_actions: executed(info, next.action_steps).map(|a| v1::ActionChunk {
            data: a.data,
            steps: a.steps as u32,
            channels: a.channels as u32,
        }),
        robot_state: None,
        client_progress: progress,
        expected_chunk_index: Some(k),
    })
}

/// The domain form of the same observation, for the engine called alone.
fn observation(info: &EngineInfo, k: u64, next: NextObservation) -> Observation {
    Observation {
        keyframes: Arc::new(keyframes(info, k, next.keyframes)),
        executed_actions: executed(info, next.action_steps),
        robot_state: None,
        client_progress: None,
        expected_chunk_index: Some(k),
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// One session's stepping state.
struct Stepper {
    id: String,
    next: NextObservation,
}

impl Stepper {
    fn after(&mut self, keyframes: u32, action_steps: u32) {
        self.next = NextObservation {
            keyframes: keyframes as usize,
            action_steps: action_steps as usize,
        };
    }
}

/// Runs `steps` steps of each session on a server for `cfg` in this process.
pub async fn measure(cfg: Config, steps: usize) -> Result<SessionNumbers> {
    let steps = steps.max(WARM_STEPS + 2);
    let fare_cfg = cfg.fare.clone();
    let server = LocalServer::start(cfg).await?;
    let result = run(&server, fare_cfg, steps).await;
    server.shutdown().await?;
    result
}

async fn run(
    server: &LocalServer,
    fare: fare_server::config::FareSettings,
    steps: usize,
) -> Result<SessionNumbers> {
    let manager = server.manager().clone();
    let engine = manager.engine().clone();
    let info = engine.info().clone();
    let mut client = WorldActionServiceClient::connect(format!("http://{}", server.addr()))
        .await
        .context("connecting to the in-process server")?
        .max_decoding_message_size(usize::MAX)
        .max_encoding_message_size(usize::MAX);
    let goal = v1::Keyframe {
        views: views(&info, 200)
            .iter()
            .map(|v| encode_view(v, WireEncoding::Rgb8))
            .collect::<Result<_>>()?,
        capture_time_s: 0.0,
    };
    let mut open =
        async |fare_enabled: Option<bool>, goal: Option<v1::Keyframe>| -> Result<Stepper> {
            let id = client
                .create_session(v1::CreateSessionRequest {
                    instruction: INSTRUCTION.into(),
                    seed: SEED,
                    goal,
                    fare: None,
                    fare_enabled,
                })
                .await
                .context("CreateSession")?
                .into_inner()
                .session_id;
            Ok(Stepper {
                id,
                next: NextObservation::INITIAL,
            })
        };
    let mut base = open(Some(false), None).await?;
    let mut on = open(None, None).await?;
    let mut twin = open(None, None).await?;
    let mut rec = open(None, Some(goal)).await?;

    let (mut base_ms, mut fare_ms, mut grpc_ms, mut added) = (vec![], vec![], vec![], vec![]);
    let mut recoveries: Vec<(u64, f64, f64, Vec<Revision>)> = vec![];
    let (mut base_all, mut rec_all) = (vec![], vec![]);
    for k in 0..steps as u64 {
        let rising = (k > 0).then_some(RISING);
        let direct = async |s: &mut Stepper, p: Option<f32>| {
            let obs = wire_observation(&info, k, s.next, p)?;
            let t = Instant::now();
            let out = manager
                .step(&s.id, obs, tokio::time::Instant::now())
                .await
                .with_context(|| format!("step {k}"))?;
            let wall = ms(t);
            s.after(out.next_keyframes, out.next_action_steps);
            anyhow::Ok((wall, out))
        };
        let (b, _) = direct(&mut base, rising).await?;
        let (f, f_out) = direct(&mut on, rising).await?;
        let obs = wire_observation(&info, k, twin.next, rising)?;
        let t = Instant::now();
        let g_out = client
            .step(v1::StepRequest {
                session_id: twin.id.clone(),
                observation: Some(obs),
            })
            .await
            .with_context(|| format!("gRPC step {k}"))?
            .into_inner();
        let g = ms(t);
        twin.after(g_out.next_keyframes, g_out.next_action_steps);
        if g_out.actions.as_ref().map(|a| &a.data) != Some(&f_out.actions.data) {
            bail!("step {k}: the gRPC session and its direct twin computed different chunks");
        }
        let p = (k > 0).then(|| STALLING[k as usize % STALLING.len()]);
        let (r, r_out) = direct(&mut rec, p).await?;
        if r_out.decision.triggered() {
            let requested = r_out
                .decision
                .record
                .as_ref()
                .map(|d| d.hypotheses_requested.clone())
                .unwrap_or_default();
            recoveries.push((k, r, r_out.timing.progress_ms, requested));
        }
        if k as usize >= WARM_STEPS {
            base_all.push(b);
            rec_all.push(r);
        }
        if k as usize >= WARM_STEPS && !f_out.decision.triggered() {
            base_ms.push(b);
            fare_ms.push(f);
            grpc_ms.push(g);
            added.push(g - g_out.timing.map_or(0.0, |t| t.total_ms));
        }
    }
    if fare_ms.is_empty() {
        bail!("every measured step of the FaRe session triggered a recovery");
    }
    let (base_step, fare_step, grpc_step) = (median(base_ms), median(fare_ms), median(grpc_ms));
    let mut n = SessionNumbers {
        steps,
        base_step_ms: base_step,
        fare_step_ms: fare_step,
        fare_overhead_ratio: fare_step / base_step,
        grpc_step_ms: grpc_step,
        grpc_overhead_ratio: grpc_step / fare_step,
        grpc_added_ms: median(added),
        recovery_steps: recoveries.len(),
        recovery_step_ms: None,
        recovery_hypotheses: vec![],
        recovery_parts_ms: None,
        recovery_work_ratio: None,
        episode_overhead_ratio: mean(&rec_all) / mean(&base_all),
    };
    if let Some((k, wall, progress_ms, requested)) = recoveries.first().cloned() {
        n.recovery_step_ms = Some(median(recoveries.iter().map(|r| r.1).collect()));
        n.recovery_hypotheses = requested.iter().map(|r| format!("{r:?}")).collect();
        let engine = engine.clone();
        let parts = tokio::task::spawn_blocking(move || parts_alone(&engine, fare, k, &requested))
            .await
            .context("the parts job panicked")??;
        let parts = parts + progress_ms;
        n.recovery_parts_ms = Some(parts);
        n.recovery_work_ratio = Some(wall / parts);
    }
    Ok(n)
}

/// The parts of the recovery step at chunk `k` timed alone (ms): a session is brought to
/// chunk `k` through the engine (Continue at every chunk, as the recovery session did until
/// its first trigger), then the observation is ingested once and every requested hypothesis
/// generated and decoded, each on its own clock.
fn parts_alone(
    engine: &WamEngine,
    fare: fare_server::config::FareSettings,
    k: u64,
    requested: &[Revision],
) -> Result<f64> {
    let spec = SessionSpec {
        id: "bench-parts".into(),
        instruction: INSTRUCTION.into(),
        seed: SEED,
        goal: None,
        fare,
    };
    let info = engine.info().clone();
    let mut s = engine.open_session(&spec)?;
    let key = |chunk_index| NoiseKey {
        chunk_index,
        hypothesis: HypothesisKind::Continue,
    };
    for j in 0..k {
        let obs = observation(&info, j, engine.next_observation(&s));
        let b = Arc::new(engine.ingest(&s, &obs)?);
        let c = engine.generate(&b, Revision::Continue, key(j))?;
        engine.commit(&mut s, b, c)?;
    }
    let obs = observation(&info, k, engine.next_observation(&s));
    let t = Instant::now();
    let b = engine.ingest(&s, &obs)?;
    let mut total = ms(t);
    for &rev in requested {
        let t = Instant::now();
        let c = engine.generate(&b, rev, key(k))?;
        total += ms(t);
        let t = Instant::now();
        std::hint::black_box(engine.imagined_views(&c)?);
        total += ms(t);
    }
    Ok(total)
}
