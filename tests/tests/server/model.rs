//! End-to-end tests of `fare serve`'s real pipeline over gRPC on 127.0.0.1:0: the LingBot-VA
//! engine (fare-wam + fare-encoders, `tiny` preset with random weights), the FaRe controller
//! (fare-controller) and the progress backends (fare-progress: `client` for executed chunks,
//! `goal` for imagined frames). Nothing here is a test double.

use std::sync::Arc;

use fare_proto::v1;
use fare_server::trace::{read_trace, JsonlTraceSink};
use fare_server::wam::WamEngine;
use fare_tests::{connect, create, observation_for, start_tiny, textured_keyframe, Clients};
use tokio_stream::StreamExt;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::HealthCheckRequest;

/// Tiny: 2 latent frames x 4 actions per chunk; a pinned chunk sends 4 of its 8 steps.
const STEPS: u32 = 8;
const PINNED_STEPS: u32 = 4;
/// Keyframes after an ordinary chunk (2 x 4) and after a pinned one (1 x 4).
const KEYFRAMES: u32 = 8;
const KEYFRAMES_AFTER_PINNED: u32 = 4;

async fn info(c: &mut Clients) -> fare_server::engine::EngineInfo {
    // The layout tests need, from the engine side (same values GetServerInfo reports).
    let _ = c
        .fare
        .get_server_info(v1::GetServerInfoRequest {})
        .await
        .unwrap();
    fare_server::engine::EngineInfo::from_config(&fare_tests::tiny_config().unwrap())
}

/// A `tiny` server that is warm (tracing to `trace`), connected clients, and its layout.
async fn ready(
    trace: Option<Arc<dyn fare_server::trace::TraceSink>>,
) -> (
    fare_server::server::RunningServer<WamEngine>,
    Clients,
    fare_server::engine::EngineInfo,
) {
    let server = start_tiny(trace, |_| {}).await.unwrap();
    server.manager.wait_ready().await;
    let mut c = connect(server.addr).await.unwrap();
    let info = info(&mut c).await;
    (server, c, info)
}

async fn health(c: &mut Clients) -> i32 {
    c.health
        .check(HealthCheckRequest {
            service: "fare.v1.WorldActionService".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status
}

/// Steps a session with unary Step calls over `chunks`, using each response's
/// next_keyframes / next_action_steps; `progress[k]` is the client's p for chunk k's input.
async fn run_steps(
    c: &mut Clients,
    info: &fare_server::engine::EngineInfo,
    id: &str,
    chunks: std::ops::Range<u64>,
    next: &mut (u32, u32),
    progress: &[Option<f32>],
    shade: u8,
) -> Vec<v1::StepResponse> {
    let mut out = Vec::new();
    for k in chunks {
        let p = progress.get(k as usize).copied().flatten();
        let r = c
            .fare
            .step(v1::StepRequest {
                session_id: id.to_owned(),
                observation: Some(observation_for(info, k, *next, shade, p)),
            })
            .await
            .unwrap_or_else(|e| panic!("chunk {k}: {e}"))
            .into_inner();
        *next = (r.next_keyframes, r.next_action_steps);
        out.push(r);
    }
    out
}

#[tokio::test]
async fn health_waits_for_the_model_and_reflection_lists_the_service() {
    let cfg = fare_tests::tiny_config().unwrap();
    let (engine, release) = fare_tests::GatedEngine::new(WamEngine::new(&cfg, None).unwrap());
    let server = fare_tests::start_with(Arc::new(engine), cfg, None, None)
        .await
        .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    assert_eq!(health(&mut c).await, ServingStatus::NotServing as i32);
    let e = c.fare.create_session(create("lift", 1)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);
    let names = c.listed_services().await;
    assert!(
        names.iter().any(|n| n == "fare.v1.WorldActionService"),
        "{names:?}"
    );
    release.send(()).unwrap();
    assert_eq!(
        server.manager.wait_ready().await,
        fare_server::manager::Readiness::Ready
    );
    assert_eq!(health(&mut c).await, ServingStatus::Serving as i32);
    let info = c.server_info().await;
    let m = info.model.unwrap();
    assert!(m.ready);
    assert_eq!(
        (m.source.as_str(), m.layers, m.width),
        ("preset:tiny", 2, 48)
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_streamed_episode_then_a_unary_step() {
    let (server, mut c, info) = ready(None).await;
    let s = c.open("put the red block on the green pad", 11).await;
    assert_eq!((s.next_keyframes, s.next_action_steps), (1, 0));
    let id = s.session_id;
    // A stream driven by the responses: each turn sends what the previous one asked for.
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tx.send(v1::StreamSessionRequest {
        session_id: id.clone(),
        observation: Some(observation_for(&info, 0, (1, 0), 60, None)),
    })
    .await
    .unwrap();
    let mut resp = c
        .fare
        .stream_session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    for k in 0..4u64 {
        let r = resp.next().await.unwrap().unwrap();
        assert_eq!(r.chunk_index, k);
        let a = r.actions.clone().unwrap();
        assert_eq!(a.channels, 16);
        assert_eq!(a.data.len(), (a.steps * a.channels) as usize);
        assert!(a.data.iter().all(|v| v.is_finite()));
        let t = r.timing.unwrap();
        assert!(t.total_ms > 0.0 && t.encode_ms > 0.0 && t.model_ms >= 0.0);
        let d = r.decision.clone().unwrap();
        assert_eq!(d.step, k);
        if k == 0 {
            // Chunk 0 is pinned on o_0: half its steps are the pinned frame, left out.
            assert_eq!(
                (a.steps, r.pinned_steps),
                (STEPS - PINNED_STEPS, PINNED_STEPS)
            );
            assert_eq!(r.next_keyframes, KEYFRAMES_AFTER_PINNED);
            assert_eq!(
                d.skip_reasons,
                vec![v1::SkipReason::FirstObservation as i32]
            );
        } else {
            assert_eq!((a.steps, r.pinned_steps), (STEPS, 0));
            assert_eq!(r.next_keyframes, KEYFRAMES);
            // The client backend reported p_{k-1}.
            assert_eq!(d.progress, Some(0.2));
            assert_eq!(d.progress_backend, "client");
        }
        assert_eq!(r.next_action_steps, a.steps);
        assert_eq!(r.cache_chunks, k + 1);
        tx.send(v1::StreamSessionRequest {
            session_id: String::new(),
            observation: Some(observation_for(
                &info,
                k + 1,
                (r.next_keyframes, r.next_action_steps),
                60 + k as u8,
                Some(0.2),
            )),
        })
        .await
        .unwrap();
        got.push(r);
    }
    // The fifth turn was sent; read its answer, then end the stream.
    let r4 = resp.next().await.unwrap().unwrap();
    assert_eq!(r4.chunk_index, 4);
    drop(tx);
    assert!(resp.next().await.is_none());
    // The session outlives the stream: a unary Step continues it.
    let mut next = (r4.next_keyframes, r4.next_action_steps);
    let out = run_steps(&mut c, &info, &id, 5..6, &mut next, &[], 70).await;
    assert_eq!(out[0].chunk_index, 5);
    let s = c.session(&id).await;
    assert_eq!((s.next_chunk_index, s.cache_chunks), (6, 6));
    assert_eq!((s.next_keyframes, s.next_action_steps), (KEYFRAMES, STEPS));
    assert!(s.cache_bytes > 0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_with_one_seed_match_a_serial_run() {
    let server = start_tiny(None, |c| c.server.engine_workers = 2)
        .await
        .unwrap();
    server.manager.wait_ready().await;
    let mut c = connect(server.addr).await.unwrap();
    let info = info(&mut c).await;
    let run = |mut c: Clients, info: fare_server::engine::EngineInfo| async move {
        let id = c.open("stack the bowls", 42).await.session_id;
        let mut next = (1, 0);
        let p = [None, Some(0.1), Some(0.0), Some(0.0), Some(0.0)];
        run_steps(&mut c, &info, &id, 0..5, &mut next, &p, 90).await
    };
    let serial = run(c.clone(), info.clone()).await;
    let a = tokio::spawn(run(c.clone(), info.clone()));
    let b = tokio::spawn(run(c.clone(), info.clone()));
    let (a, b) = (a.await.unwrap(), b.await.unwrap());
    for got in [a, b] {
        assert_eq!(got.len(), serial.len());
        for (w, g) in serial.iter().zip(&got) {
            assert_eq!(w.actions, g.actions, "chunk {}", w.chunk_index);
            assert_eq!(w.decision, g.decision);
            assert_eq!(w.cache_chunks, g.cache_chunks);
        }
    }
    // Another seed gives other actions.
    let id = c.open("stack the bowls", 43).await.session_id;
    let other = run_steps(&mut c, &info, &id, 0..1, &mut (1, 0), &[], 90).await;
    assert_ne!(other[0].actions, serial[0].actions);
    server.shutdown().await.unwrap();
}

/// The chunk cache after committing `choice` at a step whose branch holds `history` chunks.
fn expected_cache(choice: i32, history: u64, anchor: Option<u64>) -> u64 {
    match v1::Hypothesis::try_from(choice).unwrap() {
        v1::Hypothesis::Continue => history + 1,
        v1::Hypothesis::Prefix => anchor.unwrap() + 2,
        v1::Hypothesis::Reset => 1,
        v1::Hypothesis::Unspecified => panic!("no choice"),
    }
}

#[tokio::test]
async fn fare_recovers_end_to_end_and_the_trace_replays() {
    let dir = tempfile::tempdir().unwrap();
    let sink =
        Arc::new(JsonlTraceSink::new(dir.path(), fare_server::config::TraceImages::Hash).unwrap());
    let (server, mut c, info) = ready(Some(sink)).await;
    let mut req = create("put the red block on the green pad", 5);
    // The goal backend judges imagined frames against this goal view.
    req.goal = Some(textured_keyframe(&info, 200, 0.0));
    let id = c.open_with(req).await.session_id;
    // Progress for chunks 0 and 1, then stagnation for 2 and 3: N_s = 2 at step 4.
    let p = [None, Some(0.3), Some(0.3), Some(0.0), Some(0.0)];
    let mut next = (1, 0);
    let out = run_steps(&mut c, &info, &id, 0..5, &mut next, &p, 100).await;
    for r in &out[..4] {
        assert!(!r.decision.as_ref().unwrap().triggered);
    }
    let r = &out[4];
    let d = r.decision.clone().unwrap();
    assert!(d.triggered, "{d:?}");
    assert_eq!(d.trigger_reason, v1::TriggerReason::Stagnation as i32);
    assert_eq!((d.stagnation_steps, d.beta), (2, Some(1)));
    assert_eq!(d.choice_basis, v1::ChoiceBasis::Verified as i32);
    // Three hypotheses, each scored with all three terms (the goal backend gave p^).
    assert_eq!(d.hypotheses.len(), 3);
    let kinds: Vec<i32> = d.hypotheses.iter().map(|h| h.hypothesis).collect();
    assert_eq!(
        kinds,
        [
            v1::Hypothesis::Continue as i32,
            v1::Hypothesis::Prefix as i32,
            v1::Hypothesis::Reset as i32
        ]
    );
    let terms = d.score_terms.unwrap();
    assert_eq!(
        (terms.progress, terms.visual, terms.motion),
        (
            v1::TermStatus::Active as i32,
            v1::TermStatus::Active as i32,
            v1::TermStatus::Active as i32
        )
    );
    for h in &d.hypotheses {
        assert!(h.predicted_progress.is_some() && h.visual_discrepancy.is_some());
        let sum = h.progress_term.unwrap() + h.visual_term.unwrap() + h.motion_term.unwrap();
        assert!((sum - h.score).abs() < 1e-5, "{h:?}");
    }
    assert_eq!(
        d.hypotheses
            .iter()
            .map(|h| h.kept_chunks)
            .collect::<Vec<_>>(),
        [4, d.anchor.unwrap() + 1, 0]
    );
    // The committed choice is the argmax (ties to the less revising one).
    let best = d
        .hypotheses
        .iter()
        .fold((0usize, f32::NEG_INFINITY), |(bi, bs), h| {
            let i = d.hypotheses.iter().position(|x| x == h).unwrap();
            if h.score > bs {
                (i, h.score)
            } else {
                (bi, bs)
            }
        })
        .0;
    assert_eq!(d.choice, d.hypotheses[best].hypothesis);
    assert_eq!(d.interventions, 1);
    // The session's cache matches the choice, and the controller's own count agrees.
    assert_eq!(r.cache_chunks, expected_cache(d.choice, 4, d.anchor));
    assert_eq!(d.after.unwrap().cache_chunks, r.cache_chunks);
    let pinned = d.choice != v1::Hypothesis::Continue as i32;
    assert_eq!(r.pinned_steps, if pinned { PINNED_STEPS } else { 0 });
    let s = c.session(&id).await;
    assert_eq!((s.cache_chunks, s.interventions), (r.cache_chunks, 1));
    // The episode goes on from the revised history.
    let more = run_steps(&mut c, &info, &id, 5..7, &mut next, &[], 110).await;
    assert_eq!(more[0].cache_chunks, r.cache_chunks + 1);
    assert_eq!(more[1].cache_chunks, r.cache_chunks + 2);
    c.fare
        .close_session(v1::CloseSessionRequest {
            session_id: id.clone(),
        })
        .await
        .unwrap();
    server.shutdown().await.unwrap();

    // The trace holds the replay records; replaying under the same settings reproduces the
    // run, and the "w/o verification" ablation commits Prefix without scoring.
    let path = dir.path().join(&id).join("trace.jsonl");
    let lines = read_trace(&path).unwrap();
    assert!(lines[1]["replay"]["initial_observation"].is_object());
    assert!(lines[5]["replay"]["step"]["hypotheses"].is_array());
    let mut text = Vec::new();
    let args = fare_cli::replay::ReplayArgs {
        trace: path.clone(),
        config: Some(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/tiny.toml")),
        set: Vec::new(),
        ablation: None,
    };
    let same = fare_cli::replay::run(&args, &mut text).unwrap();
    assert!(
        matches!(same.end, fare_controller::ReplayEnd::Complete),
        "{:?}",
        same.end
    );
    assert_eq!(same.first_divergence, None);
    assert_eq!(same.decisions.len(), 6);
    let ablated = fare_cli::replay::run(
        &fare_cli::replay::ReplayArgs {
            set: vec!["verification=false".into()],
            ..args
        },
        &mut text,
    )
    .unwrap();
    let d4 = &ablated.decisions[3];
    assert!(d4.triggered);
    assert_eq!(
        d4.choice.to_string(),
        format!("prefix(anchor={})", d.anchor.unwrap())
    );
    let table = String::from_utf8(text).unwrap();
    assert!(table.contains("complete"), "{table}");
    // Step 4 of the first table: the traced original and the replay both recovered.
    let row = table
        .lines()
        .find(|l| l.trim_start().starts_with("4 "))
        .unwrap_or_else(|| panic!("no step 4 in {table}"));
    assert_eq!(row.matches("triggered ").count(), 2, "{row}");
}

/// A session of seed 9 opened with `fare` overrides and the master switch `enabled`, through
/// five chunks that progress twice and then stall: FaRe's trigger condition at step 4.
/// Returns step 4's response and its decision.
async fn stalled_step(
    c: &mut Clients,
    info: &fare_server::engine::EngineInfo,
    fare: Option<v1::FareSettings>,
    enabled: Option<bool>,
) -> (v1::StepResponse, v1::DecisionRecord) {
    let p = [None, Some(0.3), Some(0.3), Some(0.0), Some(0.0)];
    let mut req = create("lift", 9);
    req.fare = fare;
    req.fare_enabled = enabled;
    let id = c.open_with(req).await.session_id;
    let out = run_steps(c, info, &id, 0..5, &mut (1, 0), &p, 100).await;
    let last = out.into_iter().nth(4).unwrap();
    let d = last.decision.clone().unwrap();
    (last, d)
}

#[tokio::test]
async fn ablations_are_per_session_overrides() {
    let (server, mut c, info) = ready(None).await;
    // "w/o verification": the anchor's Prefix, committed without generating the others.
    let unverified = v1::FareSettings {
        verification: Some(false),
        ..Default::default()
    };
    let (out, d) = stalled_step(&mut c, &info, Some(unverified), None).await;
    assert_eq!(
        (d.choice, d.choice_basis),
        (
            v1::Hypothesis::Prefix as i32,
            v1::ChoiceBasis::Unverified as i32
        )
    );
    assert!(d.hypotheses.is_empty());
    assert_eq!(out.cache_chunks, d.anchor.unwrap() + 2);
    assert_eq!(d.after.unwrap().cache_chunks, out.cache_chunks);
    // {Continue, Reset} without verification: Reset, the cache restarts with one chunk.
    let continue_or_reset = v1::FareSettings {
        verification: Some(false),
        hypotheses: vec![
            v1::Hypothesis::Continue as i32,
            v1::Hypothesis::Reset as i32,
        ],
        ..Default::default()
    };
    let (out, d) = stalled_step(&mut c, &info, Some(continue_or_reset), None).await;
    assert_eq!(d.choice, v1::Hypothesis::Reset as i32);
    assert_eq!((out.cache_chunks, out.pinned_steps), (1, PINNED_STEPS));
    // FaRe off: the same stall is never acted on.
    let (out, d) = stalled_step(&mut c, &info, None, Some(false)).await;
    assert!(!d.triggered);
    assert!(d.skip_reasons.contains(&(v1::SkipReason::Disabled as i32)));
    assert_eq!(out.cache_chunks, 5);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn bad_input_names_the_field_and_the_session_stays_usable() {
    let (server, mut c, info) = ready(None).await;
    let id = c.open("lift", 4).await.session_id;
    let mut next = (1, 0);
    run_steps(&mut c, &info, &id, 0..1, &mut next, &[], 80).await;
    assert_eq!(next, (KEYFRAMES_AFTER_PINNED, STEPS - PINNED_STEPS));
    let step = |obs: v1::Observation| v1::StepRequest {
        session_id: id.clone(),
        observation: Some(obs),
    };
    // A full chunk of keyframes after the pinned chunk 0.
    let e = c
        .fare
        .step(step(observation_for(
            &info,
            1,
            (KEYFRAMES, next.1),
            80,
            None,
        )))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message()
            .starts_with("observation.keyframes: expected 4 keyframes"),
        "{}",
        e.message()
    );
    // Executed actions of the wrong length.
    let e = c
        .fare
        .step(step(observation_for(&info, 1, (next.0, STEPS), 80, None)))
        .await
        .unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (
            Code::InvalidArgument,
            "observation.executed_actions.steps: expected 4, got 8"
        )
    );
    // A wrong image size, a non-finite action, an out-of-range progress.
    let mut bad = observation_for(&info, 1, next, 80, None);
    bad.keyframes[1].views[2] = fare_tests::image(31, 32, 0);
    let e = c.fare.step(step(bad)).await.unwrap_err();
    assert_eq!(
        e.message(),
        "observation.keyframes[1].views[2].height: expected 32, got 31"
    );
    let mut bad = observation_for(&info, 1, next, 80, None);
    bad.executed_actions.as_mut().unwrap().data[3] = f32::NAN;
    let e = c.fare.step(step(bad)).await.unwrap_err();
    assert_eq!(
        e.message(),
        "observation.executed_actions.data[3]: must be finite, got NaN"
    );
    let e = c
        .fare
        .step(step(observation_for(&info, 1, next, 80, Some(2.0))))
        .await
        .unwrap_err();
    assert_eq!(
        e.message(),
        "observation.client_progress: must be in [-1, 1], got 2"
    );
    // Bad FaRe overrides at CreateSession.
    let mut req = create("lift", 1);
    req.fare = Some(v1::FareSettings {
        tau_v: Some(1.5),
        ..Default::default()
    });
    let e = c.fare.create_session(req).await.unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (
            Code::InvalidArgument,
            "fare.tau_v: must be in [0, 1], got 1.5"
        )
    );
    // Nothing changed: the session takes the right observation as chunk 1.
    let s = c.session(&id).await;
    assert_eq!((s.next_chunk_index, s.cache_chunks), (1, 1));
    let out = run_steps(&mut c, &info, &id, 1..3, &mut next, &[], 80).await;
    assert_eq!(out[1].chunk_index, 2);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_demo_robot_runs_an_episode_on_the_model() {
    let server = start_tiny(None, |_| {}).await.unwrap();
    server.manager.wait_ready().await;
    let dir = tempfile::tempdir().unwrap();
    let opts = fare_lab::demo::DemoOptions {
        session: fare_lab::demo::SessionOptions {
            seed: 5,
            encoding: fare_lab::demo::WireEncoding::Jpeg,
            // Random weights jitter the grippers, which defers every recovery (g_t = 0); a
            // large tau_g lifts that gate, so the stalled episode recovers.
            fare: fare_lab::demo::fare_overrides(&["tau_g=10".into()]).unwrap(),
            ..fare_lab::demo::SessionOptions::new(
                server.addr.to_string(),
                6,
                "put the red block on the green pad",
            )
        },
        failures: fare_sim::FailureConfig::none(),
        trace_dir: Some(dir.path().to_owned()),
        progress_bar: false,
    };
    let mut out = Vec::new();
    let rows = fare_lab::demo::run(&opts, &mut out).await.unwrap();
    assert_eq!(rows.len(), 6);
    assert!(rows[0].progress.is_none());
    assert!(rows[1..].iter().all(|r| r.progress.is_some()));
    let recovered: Vec<_> = rows.iter().filter(|r| r.triggered).collect();
    assert!(!recovered.is_empty(), "{rows:?}");
    assert!(recovered.iter().all(|r| r.hypotheses >= 2));
    let text = String::from_utf8(out).unwrap();
    assert!(text.contains("model preset:tiny"), "{text}");
    assert!(text.contains("done: 6 chunks"), "{text}");
    assert!(server.manager.is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_checkpoint_written_by_init_tiny_serves_the_preset_model() {
    // `fare init-tiny` writes the preset's weights in the reference layout with a config;
    // loading that folder (transformer/, vae/, text_encoder/, tokenizer/) must give exactly
    // the model the preset generates in memory.
    let dir = tempfile::tempdir().unwrap();
    fare_cli::tools::init_checkpoint("tiny", 0, dir.path()).unwrap();
    let text = std::fs::read_to_string(dir.path().join("fare.toml")).unwrap();
    let mut cfg = fare_server::config::Config::from_layers(
        Some(("fare.toml", &text)),
        &fare_server::config::ServeArgs::default(),
    )
    .unwrap();
    cfg.server.bind = fare_tests::LOOPBACK_ANY.parse().unwrap();
    cfg.server.shutdown_grace_s = 1;
    let from_dir = fare_tests::start_with(
        Arc::new(WamEngine::new(&cfg, None).unwrap()),
        cfg,
        None,
        None,
    )
    .await
    .unwrap();
    let preset = start_tiny(None, |_| {}).await.unwrap();
    let mut runs = Vec::new();
    for server in [&from_dir, &preset] {
        assert_eq!(
            server.manager.wait_ready().await,
            fare_server::manager::Readiness::Ready
        );
        let mut c = connect(server.addr).await.unwrap();
        let info = info(&mut c).await;
        let id = c.open("lift the cup", 3).await.session_id;
        runs.push(run_steps(&mut c, &info, &id, 0..3, &mut (1, 0), &[], 40).await);
    }
    for (a, b) in runs[0].iter().zip(&runs[1]) {
        assert_eq!(a.actions, b.actions, "chunk {}", a.chunk_index);
    }
    from_dir.shutdown().await.unwrap();
    preset.shutdown().await.unwrap();
}
