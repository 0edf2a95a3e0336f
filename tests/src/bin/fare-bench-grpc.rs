//! The gRPC overhead of a step, and the step's latency breakdown, on the real engine.
//!
//! 1. **Model** (default: the embedded `small` preset, RoboTwin layout, three RGB8 views of
//!    256x320 and 2x 128x160): two sessions with the same seed and inputs, one driven with
//!    Step over loopback gRPC, the other with the same step called directly on the session
//!    manager (in-process: same validation, decoding, engine, controller, progress). Both
//!    compute the same chunks, so the difference is what gRPC adds (protobuf encoding of
//!    the images, HTTP/2 over loopback, the handler). Progress is client-reported with a
//!    stall that triggers FaRe at step 4 (goal backend for imagined frames), so the table
//!    shows nominal and recovery steps with the server's encode / model / progress split.
//! 2. **No-cost engine** (the test double of `fare_server::testing`): the same comparison
//!    with an engine that does nothing, which isolates gRPC's cost with less noise.
//!
//!   cargo run --release -p fare-tests --bin fare-bench-grpc -- [--config FILE] [--chunks N] [--iterations M]

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use fare_proto::v1;
use fare_server::auth::ApiKeyAuth;
use fare_server::config::{Config, ServeArgs};
use fare_server::engine::{Engine, EngineInfo};
use fare_server::testing::{ScriptedEngine, ScriptedProgressFactory};
use fare_server::wam::WamEngine;

/// Default chunks per session on the model.
const DEFAULT_CHUNKS: u64 = 7;
/// Default iterations on the no-cost engine.
const DEFAULT_ITERATIONS: usize = 60;
/// No-cost iterations run first and not measured.
const WARMUP: usize = 5;
/// Client progress per chunk input: progress, then a stall that triggers at chunk 4.
const PROGRESS: [f32; 8] = [0.0, 0.3, 0.3, 0.0, 0.0, 0.2, 0.2, 0.2];

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct Args {
    config: Option<String>,
    chunks: u64,
    iterations: usize,
}

fn args() -> Result<Args> {
    let mut a = Args {
        config: None,
        chunks: DEFAULT_CHUNKS,
        iterations: DEFAULT_ITERATIONS,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--config" => a.config = Some(value()?),
            "--chunks" => a.chunks = value()?.parse()?,
            "--iterations" => a.iterations = value()?.parse()?,
            other => bail!("unknown flag {other}"),
        }
    }
    Ok(a)
}

fn prost_len(o: &v1::Observation) -> usize {
    use prost::Message;
    o.encoded_len()
}

async fn model(a: &Args) -> Result<()> {
    let mut cfg = match &a.config {
        Some(path) => Config::layered(Some(std::path::Path::new(path)), &ServeArgs::default())?,
        None => Config::embedded()?,
    };
    cfg.server.bind = fare_tests::LOOPBACK_ANY.parse()?;
    cfg.server.shutdown_grace_s = 1;
    let engine = Arc::new(WamEngine::new(&cfg, None)?);
    let info = engine.info().clone();
    let t = Instant::now();
    let server = fare_tests::start_with(engine, cfg.clone(), None, None).await?;
    server.manager.wait_ready().await;
    println!(
        "model {} on {}: loaded and warmed up in {:.1} s",
        info.model.source,
        info.model.device,
        t.elapsed().as_secs_f64()
    );
    let mut c = fare_tests::connect(server.addr).await?;
    let mut req = fare_tests::create("put the red block on the green pad", 1);
    req.goal = Some(fare_tests::textured_keyframe(&info, 200, 0.0));
    let g_id = c
        .fare
        .create_session(req.clone())
        .await?
        .into_inner()
        .session_id;
    let d_id = c.fare.create_session(req).await?.into_inner().session_id;
    println!(
        "observation sizes (RGB8): initial frame {} B, after a pinned chunk ({} keyframes) {} B, \
         after a chunk ({} keyframes) {} B",
        prost_len(&fare_tests::observation_for(&info, 0, (1, 0), 1, None)),
        info.keyframes_after_pinned_chunk(),
        prost_len(&fare_tests::observation_for(
            &info,
            1,
            (info.keyframes_after_pinned_chunk() as u32, 16),
            1,
            None
        )),
        info.keyframes_per_chunk,
        prost_len(&fare_tests::observation_for(
            &info,
            1,
            (info.keyframes_per_chunk, 32),
            1,
            None
        ))
    );
    println!(
        "chunk  keyframes   grpc_ms  direct_ms  diff_ms | server: encode  model  progress  total | triggered choice"
    );
    let mut next = (1u32, 0u32);
    let (mut nominal, mut diffs, mut totals) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..a.chunks {
        let p = (k > 0).then(|| PROGRESS[(k as usize).min(PROGRESS.len() - 1)]);
        let obs = fare_tests::observation_for(&info, k, next, 100, p);
        let t = Instant::now();
        let g = c
            .fare
            .step(v1::StepRequest {
                session_id: g_id.clone(),
                observation: Some(obs.clone()),
            })
            .await?
            .into_inner();
        let grpc = ms(t.elapsed());
        let t = Instant::now();
        let d = server
            .manager
            .step(&d_id, obs, tokio::time::Instant::now())
            .await?;
        let direct = ms(t.elapsed());
        if g.actions.as_ref().map(|x| &x.data) != Some(&d.actions.data) {
            bail!("chunk {k}: the gRPC and the direct session disagree");
        }
        let tm = g.timing.unwrap_or_default();
        let dec = g.decision.clone().unwrap_or_default();
        println!(
            "{k:>5} {:>10} {grpc:>9.1} {direct:>10.1} {:>8.1} |        {:>6.1} {:>6.1} {:>9.1} {:>6.1} | {:<9} {}",
            next.0,
            grpc - direct,
            tm.encode_ms,
            tm.model_ms,
            tm.progress_ms,
            tm.total_ms,
            dec.triggered,
            v1::Hypothesis::try_from(dec.choice).map_or("?", |h| h.as_str_name())
        );
        if k > 0 && !dec.triggered {
            nominal.push(direct);
            diffs.push(grpc - direct);
            totals.push(tm.total_ms);
        }
        next = (g.next_keyframes, g.next_action_steps);
    }
    let (step, diff) = (median(nominal), median(diffs));
    println!(
        "nominal chunk-boundary steps: median direct step {step:.1} ms, median server total \
         {:.1} ms; gRPC adds a median {diff:.1} ms = {:.2}% of the step",
        median(totals),
        100.0 * diff / step
    );
    server.shutdown().await?;
    Ok(())
}

async fn no_cost(a: &Args) -> Result<()> {
    let cfg = Config::embedded()?;
    let engine = Arc::new(ScriptedEngine::new(EngineInfo::from_config(&cfg)));
    let info = engine.info().clone();
    let server = fare_tests::start(
        engine,
        Arc::new(ScriptedProgressFactory::default()),
        ApiKeyAuth::new(None),
        None,
        |_| {},
    )
    .await?;
    server.manager.wait_ready().await;
    let mut c = fare_tests::connect(server.addr).await?;
    let (mut grpc, mut direct) = (Vec::new(), Vec::new());
    let g_id = c
        .fare
        .create_session(fare_tests::create("bench", 1))
        .await?
        .into_inner()
        .session_id;
    let d_id = c
        .fare
        .create_session(fare_tests::create("bench", 1))
        .await?
        .into_inner()
        .session_id;
    let first = fare_tests::observation(&info, 0, 1, None);
    c.fare
        .step(v1::StepRequest {
            session_id: g_id.clone(),
            observation: Some(first.clone()),
        })
        .await?;
    server
        .manager
        .step(&d_id, first, tokio::time::Instant::now())
        .await?;
    for round in 0..(a.iterations + WARMUP) {
        let k = round as u64 + 1;
        let obs = fare_tests::observation(&info, k, 3, Some(0.1));
        let t = Instant::now();
        c.fare
            .step(v1::StepRequest {
                session_id: g_id.clone(),
                observation: Some(obs.clone()),
            })
            .await?;
        let g = ms(t.elapsed());
        let t = Instant::now();
        server
            .manager
            .step(&d_id, obs, tokio::time::Instant::now())
            .await?;
        let d = ms(t.elapsed());
        if round >= WARMUP {
            grpc.push(g);
            direct.push(d);
        }
    }
    let (gm, dm) = (median(grpc), median(direct));
    println!(
        "no-cost engine, chunk observation ({} keyframes x 3 views RGB8): Step over gRPC median \
         {gm:.2} ms, direct median {dm:.2} ms: gRPC adds {:.2} ms",
        info.keyframes_per_chunk,
        gm - dm
    );
    server.shutdown().await?;
    Ok(())
}

#[tokio::main]
async fn main() -> Result<()> {
    let a = args()?;
    no_cost(&a).await?;
    model(&a).await
}
