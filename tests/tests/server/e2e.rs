//! End-to-end tests over real gRPC on 127.0.0.1:0: health, reflection, server info, the
//! session lifecycle, validation, streaming and resuming, auth, shutdown and the demo robot.
//!
//! Sessions here run on the TEST DOUBLES of `fare_server::testing` (ScriptedEngine /
//! ScriptedController / ScriptedProgress): these tests check the server's plumbing (limits,
//! streams, resumption, auth, shutdown) cheaply, not a model. The real engine, controller and
//! progress backends are tested end to end in `model.rs`.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use fare_proto::domain::HypothesisKind;
use fare_proto::v1;
use fare_server::auth::ApiKeyAuth;
use fare_server::engine::Engine;
use fare_server::engine::EngineInfo;
use fare_server::testing::{small_info, ScriptedEngine, ScriptedProgressFactory};
use fare_tests::{
    connect, create, image, keyframe, observation, ready_scripted, scripted_progress as scripted,
    start, start_scripted,
};
use tokio_stream::StreamExt;
use tonic::{Code, Request};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::HealthCheckRequest;

async fn health_of(c: &mut fare_tests::Clients, service: &str) -> i32 {
    c.health
        .check(HealthCheckRequest {
            service: service.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status
}

#[tokio::test]
async fn health_is_not_serving_until_warm_then_serving() {
    let (engine, release) = ScriptedEngine::with_warm_gate(small_info());
    let server = start(
        Arc::new(engine),
        scripted(),
        ApiKeyAuth::new(None),
        None,
        |_| {},
    )
    .await
    .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    for name in ["", "fare.v1.WorldActionService"] {
        assert_eq!(
            health_of(&mut c, name).await,
            ServingStatus::NotServing as i32
        );
    }
    let e = c.fare.create_session(create("lift", 1)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);
    let info = c.server_info().await;
    assert!(!info.model.unwrap().ready);

    let mut watch = c
        .health
        .watch(HealthCheckRequest {
            service: "fare.v1.WorldActionService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        watch.next().await.unwrap().unwrap().status,
        ServingStatus::NotServing as i32
    );
    release.send(()).unwrap();
    assert_eq!(
        watch.next().await.unwrap().unwrap().status,
        ServingStatus::Serving as i32
    );
    assert_eq!(health_of(&mut c, "").await, ServingStatus::Serving as i32);
    assert!(c.fare.create_session(create("lift", 1)).await.is_ok());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn reflection_lists_the_services_and_serves_descriptors() {
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let server = start_scripted(ApiKeyAuth::new(None)).await.unwrap();
    let mut c = connect(server.addr).await.unwrap();
    let names = c.listed_services().await;
    for want in ["fare.v1.WorldActionService", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == want), "{names:?}");
    }
    let symbol = MessageRequest::FileContainingSymbol("fare.v1.WorldActionService".into());
    let Some(MessageResponse::FileDescriptorResponse(fd)) = c.reflect(vec![symbol]).await.pop()
    else {
        panic!("expected a file descriptor");
    };
    assert!(!fd.file_descriptor_proto.is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_default_engine_describes_itself_before_it_is_warm() {
    // `fare serve`'s engine on the embedded default (the small preset), held before its
    // warm-up: GetServerInfo already describes the model, sessions are UNAVAILABLE.
    let mut cfg = fare_server::Config::embedded().unwrap();
    cfg.server.bind = fare_tests::LOOPBACK_ANY.parse().unwrap();
    let (engine, release) =
        fare_tests::GatedEngine::new(fare_server::wam::WamEngine::new(&cfg, None).unwrap());
    let server = fare_tests::start_with(Arc::new(engine), cfg, None, None)
        .await
        .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    assert_eq!(
        health_of(&mut c, "").await,
        ServingStatus::NotServing as i32
    );
    let info = c.server_info().await;
    let cams: Vec<(String, u32, u32)> = info
        .cameras
        .iter()
        .map(|c| (c.name.clone(), c.height, c.width))
        .collect();
    assert_eq!(
        cams,
        [
            ("cam_high".to_owned(), 256, 320),
            ("cam_left_wrist".to_owned(), 128, 160),
            ("cam_right_wrist".to_owned(), 128, 160)
        ]
    );
    let chunk = info.chunk.unwrap();
    assert_eq!(
        (
            chunk.actions_per_chunk,
            chunk.keyframes_per_chunk,
            chunk.keyframes_after_pinned_chunk,
            chunk.pinned_action_steps
        ),
        (32, 8, 4, 16)
    );
    let layout = info.action_layout.unwrap();
    assert_eq!(layout.channels.len(), 16);
    assert_eq!(layout.channels[7].name, "left_gripper");
    let m = info.model.as_ref().unwrap();
    assert_eq!(m.source, "preset:small");
    assert_eq!((m.layers, m.width, m.heads), (4, 256, 2));
    assert_eq!(
        (m.latent_height, m.latent_width, m.attn_window),
        (24, 20, 72)
    );
    assert!(!m.ready);
    assert_eq!(info.progress.as_ref().unwrap().executed, "client");
    assert_eq!(info.progress.as_ref().unwrap().imagined, "goal");
    let fare = info.fare.unwrap().settings.unwrap();
    assert_eq!(
        (fare.epsilon_p, fare.n_s, fare.n_k),
        (Some(0.03), Some(2), Some(3))
    );
    assert_eq!(fare.hypotheses, vec![1, 2, 3]);
    assert_eq!(fare.view_downscale, Some(4));
    assert_eq!(fare.counter_policy, v1::CounterPolicy::Keep as i32);
    assert_eq!(fare.peak_policy, v1::PeakPolicy::Keep as i32);
    let e = c.fare.create_session(create("lift", 1)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);
    assert!(e.message().contains("warming up"), "{}", e.message());
    drop(release);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn session_lifecycle_step_and_errors() {
    let (server, mut c, info) = ready_scripted().await.unwrap();

    let e = c.fare.create_session(create("  ", 1)).await.unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (Code::InvalidArgument, "instruction: must not be empty")
    );
    let mut bad_goal = create("lift", 1);
    bad_goal.goal = Some(keyframe(&info, 0, 0.0));
    bad_goal.goal.as_mut().unwrap().views.pop();
    let e = c.fare.create_session(bad_goal).await.unwrap_err();
    assert!(
        e.message().starts_with("goal.views: expected 2 views"),
        "{}",
        e.message()
    );

    let s = c.open("lift", 7).await;
    assert_eq!((s.seed, s.next_chunk_index), (7, 0));
    let id = s.session_id;
    let step = |k: u64, obs: v1::Observation| v1::StepRequest {
        session_id: id.clone(),
        observation: Some(obs).filter(|_| k < 100),
    };
    let r = c
        .fare
        .step(step(0, observation(&info, 0, 3, None)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.chunk_index, 0);
    let a = r.actions.unwrap();
    assert_eq!((a.steps, a.channels, a.data.len()), (8, 8, 64));
    assert!(r.timing.unwrap().total_ms > 0.0);

    // Validation errors name the field and change nothing.
    let mut bad = observation(&info, 1, 3, Some(0.1));
    bad.keyframes[2].views[1] = image(7, 10, 0);
    let e = c.fare.step(step(1, bad)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(
        e.message(),
        "observation.keyframes[2].views[1].height: expected 8, got 7"
    );
    let e = c
        .fare
        .step(step(100, observation(&info, 1, 3, None)))
        .await
        .unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (Code::InvalidArgument, "observation: required")
    );
    let e = c
        .fare
        .step(v1::StepRequest {
            session_id: "nope".into(),
            observation: Some(observation(&info, 1, 3, None)),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let got = c.session(&id).await;
    assert_eq!((got.next_chunk_index, got.cache_chunks), (1, 1));

    let r = c
        .fare
        .step(step(1, observation(&info, 1, 3, Some(0.1))))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.chunk_index, 1);
    let closed = c
        .fare
        .close_session(v1::CloseSessionRequest {
            session_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(closed.session.unwrap().next_chunk_index, 2);
    let e = c
        .fare
        .close_session(v1::CloseSessionRequest {
            session_id: id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .fare
        .get_session(v1::GetSessionRequest {
            session_id: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (Code::InvalidArgument, "session_id: must not be empty")
    );
    server.shutdown().await.unwrap();
}

async fn stream_chunks(
    c: &mut fare_tests::Clients,
    id: &str,
    info: &fare_server::engine::EngineInfo,
    range: std::ops::Range<u64>,
    progress: &[Option<f32>],
) -> Vec<v1::StepResponse> {
    let start = range.start;
    // The id on the first request (required) and on every other one after (optional).
    let reqs: Vec<v1::StreamSessionRequest> = range
        .map(|k| v1::StreamSessionRequest {
            session_id: if k == start || k % 2 == 0 {
                id.to_owned()
            } else {
                String::new()
            },
            observation: Some(observation(
                info,
                k,
                (10 + k) as u8,
                progress.get(k as usize).copied().flatten(),
            )),
        })
        .collect();
    let mut out = Vec::new();
    let mut resp = c.stream(reqs).await;
    while let Some(r) = resp.next().await {
        out.push(r.unwrap());
    }
    out
}

#[tokio::test]
async fn streams_resume_and_a_bad_turn_ends_the_stream_only() {
    let (server, mut c, info) = ready_scripted().await.unwrap();
    let id = c.open("lift", 3).await.session_id;

    let first = stream_chunks(&mut c, &id, &info, 0..3, &[]).await;
    assert_eq!(
        first.iter().map(|r| r.chunk_index).collect::<Vec<_>>(),
        [0, 1, 2]
    );
    // The stream ended; the session did not: a new stream resumes at chunk 3.
    let second = stream_chunks(&mut c, &id, &info, 3..5, &[]).await;
    assert_eq!(
        second.iter().map(|r| r.chunk_index).collect::<Vec<_>>(),
        [3, 4]
    );

    // A bad turn ends the stream with INVALID_ARGUMENT after the good ones.
    let mut bad = observation(&info, 6, 0, None);
    bad.executed_actions.as_mut().unwrap().channels = 3;
    bad.expected_chunk_index = None;
    let reqs = vec![
        v1::StreamSessionRequest {
            session_id: id.clone(),
            observation: Some(observation(&info, 5, 1, None)),
        },
        v1::StreamSessionRequest {
            session_id: String::new(),
            observation: Some(bad),
        },
        v1::StreamSessionRequest {
            session_id: String::new(),
            observation: Some(observation(&info, 6, 1, None)),
        },
    ];
    let mut resp = c.stream(reqs).await;
    assert_eq!(resp.next().await.unwrap().unwrap().chunk_index, 5);
    let e = resp.next().await.unwrap().unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(
        e.message(),
        "observation.executed_actions.channels: expected 8, got 3"
    );
    assert!(resp.next().await.is_none());
    let s = c.session(&id).await;
    assert_eq!(s.next_chunk_index, 6);

    // A stream must name its session first, and cannot switch sessions.
    let reqs = vec![v1::StreamSessionRequest {
        session_id: String::new(),
        observation: Some(observation(&info, 6, 1, None)),
    }];
    let mut resp = c.stream(reqs).await;
    let e = resp.next().await.unwrap().unwrap_err();
    assert!(
        e.message()
            .starts_with("session_id: required on the first request"),
        "{}",
        e.message()
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_streams_with_one_seed_match_a_serial_run() {
    let (server, c, info) = ready_scripted().await.unwrap();
    let mut serial = c.clone();
    let id = serial.open("lift", 21).await.session_id;
    let want = stream_chunks(&mut serial, &id, &info, 0..4, &[]).await;
    let mut tasks = Vec::new();
    for _ in 0..2 {
        let (mut c, info) = (c.clone(), info.clone());
        tasks.push(tokio::spawn(async move {
            let id = c.open("lift", 21).await.session_id;
            stream_chunks(&mut c, &id, &info, 0..4, &[]).await
        }));
    }
    for t in tasks {
        let got = t.await.unwrap();
        assert_eq!(got.len(), 4);
        for (w, g) in want.iter().zip(&got) {
            assert_eq!(w.actions, g.actions);
            assert_eq!(w.cache_chunks, g.cache_chunks);
        }
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_recovery_path_reaches_the_client() {
    // Plumbing only: the ScriptedController triggers after N_s stagnating steps and the
    // scripted imagined progress makes Prefix win. The real FaRe test is phase 2's.
    let progress = Arc::new(ScriptedProgressFactory {
        imagined: HashMap::from([
            (HypothesisKind::Continue, 0.0),
            (HypothesisKind::Prefix, 0.6),
            (HypothesisKind::Reset, 0.3),
        ]),
        gate: None,
        panic_on: None,
    });
    let engine = Arc::new(ScriptedEngine::new(small_info()));
    let info = engine.info().clone();
    let server = start(engine, progress, ApiKeyAuth::new(None), None, |_| {})
        .await
        .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    server.manager.wait_ready().await;
    let id = c.open("lift", 2).await.session_id;
    let p = [None, Some(0.3), Some(0.2), Some(0.0), Some(0.01)];
    let out = stream_chunks(&mut c, &id, &info, 0..5, &p).await;
    let d = out[4].decision.clone().unwrap();
    assert!(d.triggered);
    assert_eq!(d.hypotheses.len(), 3);
    assert_eq!(d.choice, v1::Hypothesis::Prefix as i32);
    assert_eq!(out[4].cache_chunks, d.hypotheses[1].kept_chunks + 1);
    let s = c.session(&id).await;
    assert_eq!((s.cache_chunks, s.interventions), (out[4].cache_chunks, 1));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn api_key_auth_guards_the_fare_service_only() {
    let server = start_scripted(ApiKeyAuth::new(Some("let-me-in".into())))
        .await
        .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    server.manager.wait_ready().await;
    let e = c
        .fare
        .get_server_info(v1::GetServerInfoRequest {})
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let mut req = Request::new(v1::GetServerInfoRequest {});
    req.metadata_mut()
        .insert("x-api-key", "wrong".parse().unwrap());
    assert_eq!(
        c.fare.get_server_info(req).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut req = Request::new(v1::GetServerInfoRequest {});
    req.metadata_mut()
        .insert("authorization", "Bearer let-me-in".parse().unwrap());
    assert!(
        c.fare
            .get_server_info(req)
            .await
            .unwrap()
            .into_inner()
            .auth_required
    );
    assert_eq!(health_of(&mut c, "").await, ServingStatus::Serving as i32);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn limits_are_resource_exhausted() {
    let server = start(
        Arc::new(ScriptedEngine::new(small_info())),
        scripted(),
        ApiKeyAuth::new(None),
        None,
        |c| {
            c.server.max_sessions = 1;
        },
    )
    .await
    .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    server.manager.wait_ready().await;
    c.fare.create_session(create("a", 1)).await.unwrap();
    let e = c.fare.create_session(create("b", 2)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn shutdown_stops_serving() {
    let server = start_scripted(ApiKeyAuth::new(None)).await.unwrap();
    let addr = server.addr;
    let mut c = connect(addr).await.unwrap();
    assert!(c
        .fare
        .get_server_info(v1::GetServerInfoRequest {})
        .await
        .is_ok());
    tokio::time::timeout(Duration::from_secs(30), server.shutdown())
        .await
        .expect("graceful shutdown finishes")
        .unwrap();
    assert!(
        fare_tests::connect(addr).await.is_err()
            || c.fare
                .get_server_info(v1::GetServerInfoRequest {})
                .await
                .is_err()
    );
}

#[tokio::test]
async fn the_demo_robot_runs_an_episode() {
    // The demo against a server on the RoboTwin layout (three cameras, 16 channels), on the
    // scripted engine. PNG on the wire exercises the decode path.
    let cfg = fare_server::Config::embedded().unwrap();
    let engine = Arc::new(ScriptedEngine::new(EngineInfo::from_config(&cfg)));
    let server = start(engine, scripted(), ApiKeyAuth::new(None), None, |_| {})
        .await
        .unwrap();
    server.manager.wait_ready().await;
    let dir = tempfile::tempdir().unwrap();
    let opts = fare_lab::demo::DemoOptions {
        session: fare_lab::demo::SessionOptions {
            seed: 5,
            encoding: fare_lab::demo::WireEncoding::Png,
            ..fare_lab::demo::SessionOptions::new(
                server.addr.to_string(),
                3,
                "put the red block on the green pad",
            )
        },
        failures: fare_sim::FailureConfig::none(),
        trace_dir: Some(dir.path().to_owned()),
        progress_bar: false,
    };
    let mut out = Vec::new();
    let rows = fare_lab::demo::run(&opts, &mut out).await.unwrap();
    assert_eq!(rows.iter().map(|r| r.chunk).collect::<Vec<_>>(), [0, 1, 2]);
    // The demo reports the oracle hop as client progress: p_t of chunks 1 and 2 are present.
    assert!(rows[0].progress.is_none());
    assert!(rows[1].progress.is_some() && rows[2].progress.is_some());
    let text = String::from_utf8(out).unwrap();
    assert!(text.contains(fare_lab::demo::TABLE_HEADER), "{text}");
    assert!(text.contains("done: 3 chunks"), "{text}");
    let lines = std::fs::read_to_string(dir.path().join("demo.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 3);
    assert!(dir.path().join("goal_view0.png").exists());
    assert!(dir.path().join("chunk002_view0.png").exists());
    // The session was closed at the end.
    assert!(server.manager.is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_plain_demo_client_streams_synthetic_frames() {
    // `fare demo`, the daemon's own client: no simulator, synthetic frames at the server's
    // camera sizes, the received actions reported as executed. With a client progress of 0
    // the embedded default (p_t from the client) stalls, and the trigger must fire by the
    // N_s-th chunk on the scripted engine.
    let cfg = fare_server::Config::embedded().unwrap();
    let n_s = cfg.fare.n_s as usize;
    let engine = Arc::new(ScriptedEngine::new(EngineInfo::from_config(&cfg)));
    let server = start(engine, scripted(), ApiKeyAuth::new(None), None, |_| {})
        .await
        .unwrap();
    server.manager.wait_ready().await;
    let chunks = (n_s + 3) as u32;
    let opts = fare_cli::demo::DemoOptions {
        session: fare_cli::demo::SessionOptions {
            seed: 3,
            encoding: fare_cli::client::WireEncoding::Jpeg,
            ..fare_cli::demo::SessionOptions::new(server.addr.to_string(), chunks, "stack the cups")
        },
        client_progress: Some(0.0),
    };
    let mut out = Vec::new();
    let rows = fare_cli::demo::run(&opts, &mut out).await.unwrap();
    let text = String::from_utf8(out).unwrap();
    assert_eq!(rows.len(), chunks as usize, "{text}");
    assert!(rows[0].progress.is_none(), "{text}");
    assert!(rows[1..].iter().all(|r| r.progress == Some(0.0)), "{text}");
    assert!(rows.iter().all(|r| r.action_steps > 0), "{text}");
    assert!(rows.iter().any(|r| r.triggered), "no trigger in {text}");
    assert!(text.contains(fare_cli::demo::TABLE_HEADER), "{text}");
    assert!(text.contains(&format!("done: {chunks} chunks")), "{text}");
    assert!(server.manager.is_empty(), "the demo left its session open");
    // A bad override is named before anything is sent.
    let e = fare_cli::demo::fare_overrides(&["tau_q=1".into()]).unwrap_err();
    assert!(e.to_string().contains("tau_q"), "{e}");
    server.shutdown().await.unwrap();
}
