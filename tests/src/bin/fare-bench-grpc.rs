//! The gRPC overhead of a step, and the step's latency breakdown, on the real engine.
//!
//! 1. **Model** (default: the embedded `small` preset, RoboTwin layout, three RGB8 views of
//!    256x320 and 2x 128x160): two sessions with the same seed and inputs, one driven with
//!    Step over loopback gRPC, the other with the same step called directly on the session
//!    manager (in-process: same validation, decoding, engine, controller, progress). Both
//!    compute the same chunks (checked). What gRPC adds is measured two ways: on the same
//!    request, the client's round trip minus the server's own time from the request's
//!    arrival (protobuf, HTTP/2, loopback; free of the model's run-to-run noise), and as the
//!    gRPC step minus the direct step (two runs of the model: noisy on a shared machine).
//!    Progress is client-reported with stalls that trigger FaRe (goal backend for imagined
//!    frames), so the table shows nominal and recovery steps with the server's encode /
//!    model / progress split.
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
const DEFAULT_CHUNKS: u64 = 12;
/// Default iterations on the no-cost engine.
const DEFAULT_ITERATIONS: usize = 60;
/// No-cost iterations run first and not measured.
const WARMUP: usize = 5;
/// Client progress per chunk input: progress, then a stall that triggers at chunk 4, then
/// progress again and another stall (chunk 10).
const PROGRESS: [f32; 12] = [0.0, 0.3, 0.3, 0.0, 0.0, 0.2, 0.2, 0.2, 0.2, 0.0, 0.0, 0.2];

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
        "chunk  keyframes   grpc_ms  direct_ms  rtt-server_ms | server: encode  model  progress  total | triggered choice"
    );
    let mut next = (1u32, 0u32);
    let (mut nominal, mut direct_diffs, mut overheads) = (Vec::new(), Vec::new(), Vec::new());
    let mut breakdown: [Vec<[f64; 4]>; 2] = [Vec::new(), Vec::new()];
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
        // What gRPC adds to this very request: the client's round trip minus the server's
        // own time from the request's arrival (protobuf, HTTP/2, loopback both ways).
        let overhead = grpc - tm.total_ms;
        println!(
            "{k:>5} {:>10} {grpc:>9.1} {direct:>10.1} {overhead:>14.1} |        {:>6.1} {:>6.1} {:>9.1} {:>6.1} | {:<9} {}",
            next.0,
            tm.encode_ms,
            tm.model_ms,
            tm.progress_ms,
            tm.total_ms,
            dec.triggered,
            v1::Hypothesis::try_from(dec.choice).map_or("?", |h| h.as_str_name())
        );
        if k > 0 {
            let row = [tm.encode_ms, tm.model_ms, tm.progress_ms, tm.total_ms];
            breakdown[usize::from(dec.triggered)].push(row);
            if !dec.triggered && next.0 == info.keyframes_per_chunk {
                nominal.push(tm.total_ms);
                direct_diffs.push(grpc - direct);
                overheads.push(overhead);
            }
        }
        next = (g.next_keyframes, g.next_action_steps);
    }
    for (label, rows) in [("nominal", &breakdown[0]), ("recovery", &breakdown[1])] {
        if rows.is_empty() {
            continue;
        }
        let col = |i: usize| median(rows.iter().map(|r| r[i]).collect());
        println!(
            "{label} steps ({}): median encode {:.1} ms, model {:.1} ms, progress {:.1} ms, total {:.1} ms",
            rows.len(),
            col(0),
            col(1),
            col(2),
            col(3)
        );
    }
    let (step, overhead) = (median(nominal), median(overheads));
    println!(
        "nominal steps after a full chunk ({} RGB8 keyframes): median server total {step:.1} ms; \
         gRPC adds a median {overhead:.1} ms per step (round trip minus server time) = {:.2}% \
         of the step; gRPC minus direct call (noisier, separate runs of the step): median \
         {:.1} ms",
        info.keyframes_per_chunk,
        100.0 * overhead / step,
        median(direct_diffs)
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
