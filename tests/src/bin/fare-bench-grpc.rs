//! The gRPC overhead of a step: Step over loopback against the same step called directly on
//! the session manager (in-process, same validation, decoding and engine), on the TEST
//! DOUBLE engine with the RoboTwin layout (three views: 256x320 and two 128x160, RGB8).
//! With a no-cost engine the difference is what gRPC adds (protobuf encode/decode of the
//! images, HTTP/2 over loopback, the handler). Phase 2 reruns it with the `small` model to
//! express it as a fraction of the step time.
//!
//!   cargo run --release -p fare-tests --bin fare-bench-grpc [-- ITERATIONS]

use std::sync::Arc;
use std::time::{Duration, Instant};

use fare_proto::v1;
use fare_server::auth::ApiKeyAuth;
use fare_server::engine::Engine;
use fare_server::testing::{ScriptedEngine, ScriptedProgressFactory};
use fare_server::unbuilt::info_from_config;

/// Default measured iterations per case.
const DEFAULT_ITERATIONS: usize = 60;
/// Iterations run first and not measured.
const WARMUP: usize = 5;

fn summary(mut v: Vec<Duration>) -> (f64, f64) {
    v.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    (ms(v[v.len() / 2]), ms(v[v.len() * 9 / 10]))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let n: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(DEFAULT_ITERATIONS);
    let cfg = fare_server::Config::embedded()?;
    let engine = Arc::new(ScriptedEngine::new(info_from_config(&cfg)));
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
    println!(
        "observation sizes: initial frame {} B, chunk ({} keyframes) {} B (RGB8)",
        prost_len(&fare_tests::observation(&info, 0, 1, None)),
        info.keyframes_per_chunk,
        prost_len(&fare_tests::observation(&info, 1, 1, Some(0.1)))
    );

    for (label, chunk_obs) in [
        ("initial frame (1 keyframe x 3 views)", false),
        ("chunk observation (8 keyframes x 3 views)", true),
    ] {
        let mut grpc = Vec::new();
        let mut direct = Vec::new();
        for round in 0..(n + WARMUP) {
            // A fresh session per round for the initial frame; one long session otherwise.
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
            if chunk_obs {
                c.fare
                    .step(v1::StepRequest {
                        session_id: g_id.clone(),
                        observation: Some(fare_tests::observation(&info, 0, 1, None)),
                    })
                    .await?;
                server
                    .manager
                    .step(
                        &d_id,
                        fare_tests::observation(&info, 0, 1, None),
                        tokio::time::Instant::now(),
                    )
                    .await?;
            }
            let k = u64::from(chunk_obs);
            let obs = fare_tests::observation(&info, k, 3, Some(0.1));
            let req = v1::StepRequest {
                session_id: g_id.clone(),
                observation: Some(obs.clone()),
            };
            let t = Instant::now();
            c.fare.step(req).await?;
            let g = t.elapsed();
            let t = Instant::now();
            server
                .manager
                .step(&d_id, obs, tokio::time::Instant::now())
                .await?;
            let d = t.elapsed();
            if round >= WARMUP {
                grpc.push(g);
                direct.push(d);
            }
            server.manager.close(&g_id, "client")?;
            server.manager.close(&d_id, "client")?;
        }
        let (gm, g90) = summary(grpc);
        let (dm, d90) = summary(direct);
        println!("{label}: Step over gRPC median {gm:.3} ms (p90 {g90:.3}); direct manager.step median {dm:.3} ms (p90 {d90:.3}); gRPC adds {:.3} ms", gm - dm);
    }
    server.shutdown().await?;
    Ok(())
}

fn prost_len(o: &v1::Observation) -> usize {
    use prost::Message;
    o.encoded_len()
}
