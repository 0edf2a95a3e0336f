//! Unit tests of the session manager and the session actor against the test doubles
//! (`crate::testing`): lifecycle, limits, atomicity, speculation, the recovery path,
//! determinism, idle expiry and traces. None of them depends on wall-clock speed.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use fare_proto::domain::{FareOverrides, HypothesisKind, SessionRequest, StepOutput};
use fare_proto::v1;
use tokio::time::Instant;

use crate::config::{Config, TraceImages};
use crate::engine::{EngineInfo, ProgressFactory};
use crate::manager::{ManagerSettings, Readiness, SessionManager};
use crate::pool::EnginePool;
use crate::testing::{small_info, ScriptedEngine, ScriptedProgressFactory};
use crate::trace::{read_trace, JsonlTraceSink, TraceSink};

fn settings() -> ManagerSettings {
    let mut s = ManagerSettings::from_config(&Config::embedded().unwrap());
    s.max_sessions = 4;
    s.session_queue_depth = 2;
    s.idle_timeout = Some(Duration::from_secs(60));
    s
}

struct Rig {
    engine: Arc<ScriptedEngine>,
    manager: Arc<SessionManager<ScriptedEngine>>,
}

fn rig_with(
    settings: ManagerSettings,
    progress: ScriptedProgressFactory,
    trace: Option<Arc<dyn TraceSink>>,
) -> Rig {
    rig_with_factory(small_info(), settings, Arc::new(progress), trace)
}

fn rig_with_factory(
    info: EngineInfo,
    settings: ManagerSettings,
    progress: Arc<dyn ProgressFactory>,
    trace: Option<Arc<dyn TraceSink>>,
) -> Rig {
    let engine = Arc::new(ScriptedEngine::new(info));
    let manager = Arc::new(SessionManager::new(
        engine.clone(),
        Arc::new(EnginePool::new(2, 8)),
        progress,
        trace,
        settings,
    ));
    manager.set_readiness(Readiness::Ready);
    Rig { engine, manager }
}

fn rig() -> Rig {
    rig_with(settings(), ScriptedProgressFactory::default(), None)
}

fn request(seed: u64) -> SessionRequest {
    SessionRequest {
        instruction: "stack the blocks".into(),
        seed,
        goal: None,
        fare: FareOverrides::default(),
        fare_enabled: None,
        any_view_size: false,
    }
}

fn image(h: u32, w: u32, v: u8) -> v1::Image {
    v1::Image {
        width: w,
        height: h,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: vec![v; (h * w * 3) as usize],
    }
}

fn keyframe(info: &EngineInfo, v: u8, t: f64) -> v1::Keyframe {
    v1::Keyframe {
        views: info
            .cameras
            .iter()
            .map(|c| image(c.height, c.width, v))
            .collect(),
        capture_time_s: t,
    }
}

/// The observation of step `k` (0: the initial frame), with pixel value `v`.
fn observation(info: &EngineInfo, k: u64, v: u8, progress: Option<f32>) -> v1::Observation {
    if k == 0 {
        return v1::Observation {
            keyframes: vec![keyframe(info, v, 0.0)],
            ..Default::default()
        };
    }
    let n = info.keyframes_per_chunk as usize;
    let steps = info.actions_per_chunk();
    let channels = info.channels.len();
    v1::Observation {
        keyframes: (0..n)
            .map(|i| keyframe(info, v, k as f64 + i as f64 * 0.1))
            .collect(),
        executed_actions: Some(v1::ActionChunk {
            data: vec![0.01; steps * channels],
            steps: steps as u32,
            channels: channels as u32,
        }),
        robot_state: None,
        client_progress: progress,
        expected_chunk_index: None,
    }
}

async fn run_episode(r: &Rig, id: &str, chunks: u64) -> Vec<StepOutput> {
    let info = r.engine.info_clone();
    let mut out = Vec::new();
    for k in 0..chunks {
        let obs = observation(&info, k, (k * 7) as u8, Some(0.2));
        out.push(r.manager.step(id, obs, Instant::now()).await.unwrap());
    }
    out
}

impl ScriptedEngine {
    fn info_clone(&self) -> EngineInfo {
        crate::engine::Engine::info(self).clone()
    }
}

#[tokio::test]
async fn lifecycle_create_step_close() {
    let r = rig();
    let s = r.manager.create(request(1)).await.unwrap();
    let id = s.id().to_owned();
    assert_eq!(id.len(), 32);
    let outs = run_episode(&r, &id, 3).await;
    for (k, o) in outs.iter().enumerate() {
        assert_eq!(o.chunk_index, k as u64);
        assert_eq!(o.actions.steps, 8);
        assert_eq!(o.actions.channels, 8);
        assert_eq!(o.actions.data.len(), 64);
        assert_eq!(o.cache_chunks, k as u64 + 1);
        assert!(o.timing.total_ms >= o.timing.encode_ms);
    }
    let st = r.manager.get(&id).unwrap().status();
    assert_eq!(st.next_chunk_index, 3);
    assert_eq!(st.cache.chunks, 3);
    r.manager.close(&id, "client").unwrap();
    assert_eq!(
        r.manager.get(&id).unwrap_err().code(),
        tonic::Code::NotFound
    );
    let e = r
        .manager
        .step(
            &id,
            observation(&r.engine.info_clone(), 3, 0, None),
            Instant::now(),
        )
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    assert_eq!(
        r.manager.close(&id, "client").unwrap_err().code(),
        tonic::Code::NotFound
    );
}

#[tokio::test]
async fn a_bad_request_changes_nothing() {
    let clean = rig();
    let id = clean
        .manager
        .create(request(5))
        .await
        .unwrap()
        .id()
        .to_owned();
    let want = run_episode(&clean, &id, 3).await;

    let r = rig();
    let id = r.manager.create(request(5)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 1).await;
    // A wrong view size on chunk 1.
    let mut bad = observation(&info, 1, 7, Some(0.2));
    bad.keyframes[2].views[1] = image(7, 10, 7);
    let e = r.manager.step(&id, bad, Instant::now()).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert_eq!(
        e.to_string(),
        "observation.keyframes[2].views[1].height: expected 8, got 7"
    );
    // An initial-frame observation where a chunk is expected.
    let e = r
        .manager
        .step(&id, observation(&info, 0, 7, None), Instant::now())
        .await
        .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("observation.keyframes: expected 4 keyframes"),
        "{e}"
    );
    // A stale resume guard.
    let mut guarded = observation(&info, 1, 7, Some(0.2));
    guarded.expected_chunk_index = Some(5);
    let e = r
        .manager
        .step(&id, guarded, Instant::now())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert_eq!(r.manager.get(&id).unwrap().status().next_chunk_index, 1);
    for k in 1..3u64 {
        let mut obs = observation(&info, k, (k * 7) as u8, Some(0.2));
        obs.expected_chunk_index = Some(k);
        got.push(r.manager.step(&id, obs, Instant::now()).await.unwrap());
    }
    for (a, b) in want.iter().zip(&got) {
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.cache_chunks, b.cache_chunks);
    }
}

#[tokio::test]
async fn an_engine_failure_mid_step_leaves_the_session_as_it_was() {
    let clean = rig();
    let id = clean
        .manager
        .create(request(9))
        .await
        .unwrap()
        .id()
        .to_owned();
    let want = run_episode(&clean, &id, 3).await;

    let r = rig();
    let id = r.manager.create(request(9)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 2).await;
    let before = r.manager.get(&id).unwrap().status();
    r.engine.fail_generate_once(2, HypothesisKind::Continue);
    let e = r
        .manager
        .step(&id, observation(&info, 2, 14, Some(0.2)), Instant::now())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.to_string().contains("injected failure"), "{e}");
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    got.push(
        r.manager
            .step(&id, observation(&info, 2, 14, Some(0.2)), Instant::now())
            .await
            .unwrap(),
    );
    assert_eq!(want[2].actions, got[2].actions);
    assert_eq!(want[2].cache_chunks, got[2].cache_chunks);
}

#[tokio::test]
async fn a_failed_first_step_leaves_nothing_behind() {
    let clean = rig();
    let id = clean
        .manager
        .create(request(9))
        .await
        .unwrap()
        .id()
        .to_owned();
    let want = run_episode(&clean, &id, 3).await;

    let r = rig();
    let id = r.manager.create(request(9)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    let before = r.manager.get(&id).unwrap().status();
    r.engine.fail_generate_once(0, HypothesisKind::Continue);
    let e = r
        .manager
        .step(&id, observation(&info, 0, 10, None), Instant::now())
        .await
        .unwrap_err();
    assert!(e.to_string().contains("injected failure"), "{e}");
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    // The retry is chunk 0 again, and the episode is the clean one step for step.
    let got = run_episode(&r, &id, 3).await;
    for (w, g) in want.iter().zip(&got) {
        assert_eq!((w.chunk_index, &w.actions), (g.chunk_index, &g.actions));
        assert_eq!(w.decision, g.decision);
    }
}

#[tokio::test]
async fn max_sessions_and_readiness() {
    let r = rig();
    let mut ids = Vec::new();
    for s in 0..4 {
        ids.push(r.manager.create(request(s)).await.unwrap().id().to_owned());
    }
    let e = r.manager.create(request(9)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    assert!(e.to_string().contains("server.max_sessions"));
    r.manager.close(&ids[0], "client").unwrap();
    assert!(r.manager.create(request(9)).await.is_ok());

    r.manager.set_readiness(Readiness::WarmingUp);
    assert_eq!(
        r.manager.create(request(1)).await.unwrap_err().code(),
        tonic::Code::Unavailable
    );
    r.manager
        .set_readiness(Readiness::Failed("no weights".into()));
    let e = r.manager.create(request(1)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unavailable);
    assert!(e.to_string().contains("no weights"));
}

#[tokio::test]
async fn continue_is_generated_before_progress_returns() {
    let gate = Arc::new(tokio::sync::Semaphore::new(0));
    let r = rig_with(
        settings(),
        ScriptedProgressFactory {
            imagined: HashMap::new(),
            gate: Some(gate.clone()),
        },
        None,
    );
    let id = r.manager.create(request(3)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    r.manager
        .step(&id, observation(&info, 0, 1, None), Instant::now())
        .await
        .unwrap();
    let m = r.manager.clone();
    let (id2, info2) = (id.clone(), info.clone());
    let step = tokio::spawn(async move {
        m.step(&id2, observation(&info2, 1, 2, Some(0.5)), Instant::now())
            .await
    });
    // Generation 1 was chunk 0; generation 2 (chunk 1's Continue) starts while the
    // progress estimate is still held by the gate.
    r.engine.wait_generations(2).await;
    assert!(!step.is_finished());
    assert_eq!(r.manager.get(&id).unwrap().status().next_chunk_index, 1);
    gate.add_permits(1);
    let out = step.await.unwrap().unwrap();
    assert_eq!(out.chunk_index, 1);
    assert_eq!(out.decision.progress, Some(0.5));
    let log = r.engine.log();
    let g = log.iter().position(|l| l == "generate 1 continue").unwrap();
    let c = log.iter().position(|l| l == "commit 1 continue").unwrap();
    assert!(g < c);
    // Exactly one generation for chunk 1: the speculative one was used.
    assert_eq!(
        log.iter().filter(|l| l.starts_with("generate 1 ")).count(),
        1
    );
}

#[tokio::test]
async fn session_queue_is_bounded() {
    let gate = Arc::new(tokio::sync::Semaphore::new(0));
    let mut s = settings();
    s.session_queue_depth = 1;
    let r = rig_with(
        s,
        ScriptedProgressFactory {
            imagined: HashMap::new(),
            gate: Some(gate.clone()),
        },
        None,
    );
    let id = r.manager.create(request(3)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    r.manager
        .step(&id, observation(&info, 0, 1, None), Instant::now())
        .await
        .unwrap();
    // One step runs (held at its progress estimate), one waits in the queue.
    let spawn_step = |k: u64| {
        let (m, id, info) = (r.manager.clone(), id.clone(), info.clone());
        tokio::spawn(async move {
            m.step(&id, observation(&info, k, 2, Some(0.5)), Instant::now())
                .await
        })
    };
    let first = spawn_step(1);
    r.engine.wait_generations(2).await;
    let second = spawn_step(2);
    // Let the second request reach the queue.
    while r.manager.get(&id).unwrap().in_flight() < 2 {
        tokio::task::yield_now().await;
    }
    let e = r
        .manager
        .step(&id, observation(&info, 2, 2, Some(0.5)), Instant::now())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    assert!(e.to_string().contains("server.session_queue_depth"));
    gate.add_permits(2);
    assert_eq!(first.await.unwrap().unwrap().chunk_index, 1);
    // The queued request was validated against chunk 2 when it ran: it is a chunk
    // observation, so it succeeds as chunk 2.
    assert_eq!(second.await.unwrap().unwrap().chunk_index, 2);
}

#[tokio::test]
async fn the_recovery_path_commits_the_chosen_hypothesis() {
    let imagined = HashMap::from([
        (HypothesisKind::Continue, 0.0),
        (HypothesisKind::Prefix, 0.6),
        (HypothesisKind::Reset, 0.3),
    ]);
    let r = rig_with(
        settings(),
        ScriptedProgressFactory {
            imagined,
            gate: None,
        },
        None,
    );
    let id = r.manager.create(request(4)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    // Progress: good, good, then stagnating (<= epsilon_p = 0.03) twice (N_s = 2).
    let progress = [None, Some(0.3), Some(0.2), Some(0.0), Some(0.01)];
    let mut outs = Vec::new();
    for (k, p) in progress.iter().enumerate() {
        let obs = observation(&info, k as u64, 10 + k as u8, *p);
        outs.push(r.manager.step(&id, obs, Instant::now()).await.unwrap());
    }
    for o in &outs[..4] {
        assert!(!o.decision.triggered);
        assert_eq!(o.decision.choice, HypothesisKind::Continue);
    }
    let last = &outs[4];
    assert!(last.decision.triggered);
    assert_eq!(last.decision.hypotheses.len(), 3);
    let kinds: Vec<_> = last
        .decision
        .hypotheses
        .iter()
        .map(|h| h.hypothesis)
        .collect();
    assert_eq!(
        kinds,
        [
            HypothesisKind::Continue,
            HypothesisKind::Prefix,
            HypothesisKind::Reset
        ]
    );
    assert_eq!(last.decision.choice, HypothesisKind::Prefix);
    // Anchor = 4 - 1 - r_min(2) = 1: chunks 0..=1 kept, plus this chunk.
    assert_eq!(last.decision.anchor, Some(1));
    assert_eq!(last.decision.hypotheses[1].kept_chunks, 2);
    assert_eq!(last.cache_chunks, 3);
    assert_eq!(r.manager.get(&id).unwrap().status().cache.chunks, 3);
    assert_eq!(r.manager.get(&id).unwrap().status().interventions, 1);
    let log = r.engine.log();
    for h in ["continue", "prefix", "reset"] {
        assert!(log.contains(&format!("generate 4 {h}")), "{log:?}");
        assert!(log.contains(&format!("decode {h}")), "{log:?}");
    }
    assert!(log.contains(&"commit 4 prefix".to_owned()));
    assert!(!log.contains(&"commit 4 continue".to_owned()));
    // The committed Prefix is what the next step builds on.
    let next = r
        .manager
        .step(&id, observation(&info, 5, 20, Some(0.5)), Instant::now())
        .await
        .unwrap();
    assert_eq!(next.cache_chunks, 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_match_a_serial_run() {
    let serial = rig();
    let a = serial
        .manager
        .create(request(11))
        .await
        .unwrap()
        .id()
        .to_owned();
    let want = run_episode(&serial, &a, 4).await;

    let r = rig();
    let ids = [
        r.manager.create(request(11)).await.unwrap().id().to_owned(),
        r.manager.create(request(11)).await.unwrap().id().to_owned(),
    ];
    let r = Arc::new(r);
    let tasks: Vec<_> = ids
        .iter()
        .map(|id| {
            let (r, id) = (r.clone(), id.clone());
            tokio::spawn(async move { run_episode(&r, &id, 4).await })
        })
        .collect();
    for t in tasks {
        let got = t.await.unwrap();
        for (w, g) in want.iter().zip(&got) {
            assert_eq!(w.actions, g.actions);
            assert_eq!(w.chunk_index, g.chunk_index);
        }
    }
    // A different seed gives different actions.
    let other = r.manager.create(request(12)).await.unwrap().id().to_owned();
    let o = run_episode(&r, &other, 1).await;
    assert_ne!(o[0].actions, want[0].actions);
}

#[tokio::test(start_paused = true)]
async fn idle_sessions_expire() {
    let r = rig();
    let idle = r.manager.create(request(1)).await.unwrap().id().to_owned();
    let busy = r.manager.create(request(2)).await.unwrap().id().to_owned();
    let _reaper = r.manager.spawn_reaper().unwrap();
    tokio::time::sleep(Duration::from_secs(40)).await;
    run_episode(&r, &busy, 1).await;
    tokio::time::sleep(Duration::from_secs(40)).await;
    // idle: 80 s without a request (> 60 s); busy: 40 s.
    assert_eq!(
        r.manager.get(&idle).unwrap_err().code(),
        tonic::Code::NotFound
    );
    assert!(r.manager.get(&busy).is_ok());
    tokio::time::sleep(Duration::from_secs(40)).await;
    assert!(r.manager.get(&busy).is_err());
    assert!(r.manager.is_empty());
}

#[tokio::test]
async fn every_committed_step_is_traced() {
    let dir = tempfile::tempdir().unwrap();
    let sink = Arc::new(JsonlTraceSink::new(dir.path(), TraceImages::Png).unwrap());
    let r = rig_with(settings(), ScriptedProgressFactory::default(), Some(sink));
    let id = r.manager.create(request(8)).await.unwrap().id().to_owned();
    let outs = run_episode(&r, &id, 3).await;
    // A rejected request leaves no trace line.
    let _ = r
        .manager
        .step(
            &id,
            observation(&r.engine.info_clone(), 0, 0, None),
            Instant::now(),
        )
        .await
        .unwrap_err();
    r.manager.close(&id, "client").unwrap();
    let path = dir.path().join(&id).join("trace.jsonl");
    // The writer thread finishes asynchronously: wait for the closing line.
    let lines = loop {
        let lines = read_trace(&path).unwrap_or_default();
        if lines.last().is_some_and(|l| l["kind"] == "closed") {
            break lines;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    assert_eq!(lines.len(), 5);
    assert_eq!(lines[0]["kind"], "session");
    for (k, line) in lines[1..4].iter().enumerate() {
        assert_eq!(line["chunk_index"], k as u64);
        assert_eq!(line["actions"]["data"].as_array().unwrap().len(), 64);
        assert_eq!(
            line["actions"]["data"][0].as_f64().unwrap() as f32,
            outs[k].actions.data[0]
        );
    }
    assert_eq!(lines[2]["keyframes"].as_array().unwrap().len(), 4);
    assert_eq!(lines[2]["progress"]["status"], "valid");
    assert_eq!(lines[4]["reason"], "client");
}

#[tokio::test]
async fn steps_emit_fare_metrics() {
    // A thread-local recorder: this current-thread runtime runs the actor on this thread.
    let recorder = metrics_exporter_prometheus::PrometheusBuilder::new().build_recorder();
    let handle = recorder.handle();
    let _guard = metrics::set_default_local_recorder(&recorder);
    let r = rig();
    let id = r.manager.create(request(1)).await.unwrap().id().to_owned();
    run_episode(&r, &id, 2).await;
    let _ = r
        .manager
        .step(
            &id,
            observation(&r.engine.info_clone(), 0, 0, None),
            Instant::now(),
        )
        .await;
    r.manager.close(&id, "client").unwrap();
    let text = handle.render();
    for want in [
        "fare_sessions_created_total 1",
        "fare_steps_total{outcome=\"ok\"} 2",
        "fare_steps_total{outcome=\"invalid_argument\"} 1",
        "fare_sessions_closed_total{reason=\"client\"} 1",
        "fare_step_duration_seconds",
    ] {
        assert!(text.contains(want), "missing {want:?} in\n{text}");
    }
    assert!(text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .all(|l| l.starts_with("fare_")));
}

#[tokio::test(start_paused = true)]
async fn a_progress_timeout_is_invalid_progress_not_a_failed_step() {
    // The gate is never opened: the executed estimate never answers.
    let mut s = settings();
    s.progress_timeout = Duration::from_secs(5);
    let r = rig_with(
        s,
        ScriptedProgressFactory {
            imagined: HashMap::new(),
            gate: Some(Arc::new(tokio::sync::Semaphore::new(0))),
        },
        None,
    );
    let id = r.manager.create(request(3)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    r.manager
        .step(&id, observation(&info, 0, 1, None), Instant::now())
        .await
        .unwrap();
    let t0 = Instant::now();
    let out = r
        .manager
        .step(&id, observation(&info, 1, 2, Some(0.5)), Instant::now())
        .await
        .unwrap();
    assert!(t0.elapsed() >= Duration::from_secs(5));
    assert_eq!(out.chunk_index, 1);
    assert_eq!(out.decision.progress, None);
    assert_eq!(
        out.decision.skip_reasons,
        vec![fare_proto::domain::SkipReason::NoValidProgress]
    );
    assert!(out.timing.progress_ms >= 5000.0);
}

/// A log buffer for a thread-local subscriber (the current-thread runtime runs the actor on
/// the test's thread).
#[derive(Clone, Default)]
struct LogBuf(Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for LogBuf {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl LogBuf {
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.0.lock().unwrap()).into_owned()
    }
}

fn capture_logs() -> (LogBuf, tracing::subscriber::DefaultGuard) {
    let buf = LogBuf::default();
    let writer = buf.clone();
    let sub = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .with_max_level(tracing::Level::INFO)
        .finish();
    (buf, tracing::subscriber::set_default(sub))
}

#[tokio::test]
async fn a_non_finite_chunk_is_never_sent_or_committed() {
    let clean = rig();
    let id = clean
        .manager
        .create(request(21))
        .await
        .unwrap()
        .id()
        .to_owned();
    let want = run_episode(&clean, &id, 4).await;

    let (logs, _guard) = capture_logs();
    let r = rig();
    let id = r.manager.create(request(21)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 2).await;
    let before = r.manager.get(&id).unwrap().status();
    r.engine.poison_generate_once(2, HypothesisKind::Continue);
    let obs = |k: u64| observation(&info, k, (k * 7) as u8, Some(0.2));
    let e = r
        .manager
        .step(&id, obs(2), Instant::now())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.to_string().contains("non-finite action"), "{e}");
    // Nothing committed: same status, no commit for chunk 2 in the engine's log.
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    assert!(!r.engine.log().iter().any(|l| l.starts_with("commit 2 ")));
    // The failure is logged at ERROR (not debug), with the session and the reason.
    let text = logs.text();
    let line = text
        .lines()
        .find(|l| l.contains("step failed"))
        .unwrap_or_else(|| panic!("no 'step failed' line in {text:?}"));
    assert!(
        line.contains("ERROR") && line.contains("non-finite"),
        "{line}"
    );
    // The next step with good input works and is what a clean run gives.
    for k in 2..4 {
        got.push(r.manager.step(&id, obs(k), Instant::now()).await.unwrap());
    }
    for (w, g) in want.iter().zip(&got) {
        assert_eq!(w.actions, g.actions);
        assert!(g.actions.data.iter().all(|v| v.is_finite()));
    }
    // A rejected request is logged at WARN.
    let e = r
        .manager
        .step(&id, observation(&info, 0, 0, None), Instant::now())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    let text = logs.text();
    assert!(
        text.lines()
            .any(|l| l.contains("WARN") && l.contains("step failed") && l.contains("keyframes")),
        "{text}"
    );
}

#[tokio::test]
async fn a_lost_response_is_sent_again_without_recomputing() {
    let r = rig();
    let id = r.manager.create(request(31)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    let obs = |k: u64, v: u8| {
        let mut o = observation(&info, k, v, Some(0.2));
        o.expected_chunk_index = Some(k);
        o
    };
    let mut outs = Vec::new();
    for k in 0..2 {
        outs.push(
            r.manager
                .step(&id, obs(k, k as u8 * 7), Instant::now())
                .await
                .unwrap(),
        );
    }
    assert!(outs.iter().all(|o| !o.replayed));
    let log_before = r.engine.log();
    let status_before = r.manager.get(&id).unwrap().status();
    // The client lost chunk 1's response and sends the same observation again.
    let again = r
        .manager
        .step(&id, obs(1, 7), Instant::now())
        .await
        .unwrap();
    assert!(again.replayed);
    assert_eq!(again.chunk_index, 1);
    assert_eq!(again.actions, outs[1].actions);
    assert_eq!(again.decision, outs[1].decision);
    // Nothing recomputed or committed.
    assert_eq!(r.engine.log(), log_before);
    assert_eq!(r.manager.get(&id).unwrap().status(), status_before);
    // Twice is fine too.
    assert!(
        r.manager
            .step(&id, obs(1, 7), Instant::now())
            .await
            .unwrap()
            .replayed
    );
    // The same index with a different observation: FAILED_PRECONDITION, nothing changes.
    let e = r
        .manager
        .step(&id, obs(1, 8), Instant::now())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.to_string().contains("differs"), "{e}");
    let mut other_progress = obs(1, 7);
    other_progress.client_progress = Some(0.3);
    assert_eq!(
        r.manager
            .step(&id, other_progress, Instant::now())
            .await
            .unwrap_err()
            .code(),
        tonic::Code::FailedPrecondition
    );
    // An older chunk is not kept: FAILED_PRECONDITION.
    assert_eq!(
        r.manager
            .step(&id, obs(0, 0), Instant::now())
            .await
            .unwrap_err()
            .code(),
        tonic::Code::FailedPrecondition
    );
    assert_eq!(r.manager.get(&id).unwrap().status(), status_before);
    // The episode goes on as if nothing happened.
    let next = r
        .manager
        .step(&id, obs(2, 14), Instant::now())
        .await
        .unwrap();
    assert_eq!((next.chunk_index, next.replayed), (2, false));
    let clean = rig();
    let cid = clean
        .manager
        .create(request(31))
        .await
        .unwrap()
        .id()
        .to_owned();
    let want = run_episode(&clean, &cid, 3).await;
    assert_eq!(want[2].actions, next.actions);
}

#[test]
fn the_observation_digest_covers_every_field_but_the_guard() {
    use crate::session::observation_digest;
    let info = small_info();
    let base = observation(&info, 1, 5, Some(0.1));
    let d = observation_digest(&base);
    let mut guarded = base.clone();
    guarded.expected_chunk_index = Some(3);
    assert_eq!(observation_digest(&guarded), d);
    let mut variants = Vec::new();
    let mut o = base.clone();
    o.keyframes[1].views[0].data[3] ^= 1;
    variants.push(o);
    let mut o = base.clone();
    o.keyframes[0].capture_time_s += 1.0;
    variants.push(o);
    let mut o = base.clone();
    o.executed_actions.as_mut().unwrap().data[0] = 0.5;
    variants.push(o);
    let mut o = base.clone();
    o.client_progress = None;
    variants.push(o);
    let mut o = base.clone();
    o.keyframes.pop();
    variants.push(o);
    let mut o = base.clone();
    o.robot_state = o.executed_actions.clone();
    variants.push(o.clone());
    o.robot_state.as_mut().unwrap().data[1] = 0.25;
    variants.push(o);
    for (i, v) in variants.iter().enumerate() {
        assert_ne!(observation_digest(v), d);
        for w in &variants[i + 1..] {
            assert_ne!(observation_digest(v), observation_digest(w));
        }
    }
}

#[tokio::test]
async fn shutdown_writes_the_last_chunk_and_closed_line_of_every_open_session() {
    let dir = tempfile::tempdir().unwrap();
    let sink = Arc::new(JsonlTraceSink::new(dir.path(), TraceImages::Hash).unwrap());
    let r = rig_with(settings(), ScriptedProgressFactory::default(), Some(sink));
    let mut ids = Vec::new();
    for (seed, chunks) in [(1, 2), (2, 3)] {
        let id = r
            .manager
            .create(request(seed))
            .await
            .unwrap()
            .id()
            .to_owned();
        run_episode(&r, &id, chunks).await;
        ids.push((id, chunks));
    }
    // No waiting loop: when shutdown returns, everything is on disk.
    assert!(r.manager.shutdown(Duration::from_secs(10)).await);
    assert!(r.manager.is_empty());
    for (id, chunks) in ids {
        let lines = read_trace(&dir.path().join(&id).join("trace.jsonl")).unwrap();
        assert_eq!(lines.len() as u64, chunks + 2, "{lines:?}");
        assert_eq!(lines[chunks as usize]["chunk_index"], chunks - 1);
        assert_eq!(lines.last().unwrap()["kind"], "closed");
        assert_eq!(lines.last().unwrap()["reason"], "shutdown");
    }
}

/// An endpoint that accepts TCP connections and never answers (holds them open).
async fn hanging_endpoint() -> (std::net::SocketAddr, tokio::task::JoinHandle<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let task = tokio::spawn(async move {
        let mut held = Vec::new();
        while let Ok((sock, _)) = listener.accept().await {
            held.push(sock);
        }
    });
    (addr, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hung_progress_endpoint_costs_a_few_slow_steps_then_the_breaker_opens() {
    let (addr, _endpoint) = hanging_endpoint().await;
    let text = format!(
        "[server]\nprogress_timeout_ms = 2000\n\
         [progress]\nexecuted = \"openai\"\nimagined = \"none\"\n\
         [progress.openai]\nbase_url = \"http://{addr}/v1\"\ntimeout_ms = 300\n\
         max_retries = 1\nbackoff_initial_ms = 10\nbackoff_max_ms = 10\n\
         max_retry_after_ms = 10\nbreaker_failure_threshold = 2\n\
         breaker_cooldown_ms = 600000\n"
    );
    let cfg = Config::from_layers(
        Some(("hang.toml", &text)),
        &crate::config::ServeArgs::default(),
    )
    .unwrap();
    let factory = Arc::new(crate::progress::ModelProgressFactory::from_config(&cfg).unwrap());
    let mut s = ManagerSettings::from_config(&cfg);
    s.max_sessions = 2;
    let dir = tempfile::tempdir().unwrap();
    let sink = Arc::new(JsonlTraceSink::new(dir.path(), TraceImages::Hash).unwrap());
    // GRM's prompt has three views per set (RoboTwin's cameras).
    let mut info = small_info();
    info.cameras.push(fare_proto::domain::CameraSpec {
        name: "cam_right_wrist".into(),
        height: 8,
        width: 10,
    });
    let r = rig_with_factory(info, s, factory.clone(), Some(sink));
    let id = r.manager.create(request(3)).await.unwrap().id().to_owned();
    let info = r.engine.info_clone();
    let steps = 8u64;
    let mut outs = Vec::new();
    for k in 0..steps {
        let obs = observation(&info, k, k as u8, None);
        outs.push(r.manager.step(&id, obs, Instant::now()).await.unwrap());
    }
    assert!(r.manager.shutdown(Duration::from_secs(10)).await);
    let lines = read_trace(&dir.path().join(&id).join("trace.jsonl")).unwrap();
    let reasons: Vec<String> = lines[2..2 + steps as usize - 1]
        .iter()
        .map(|l| l["progress"]["reason"].as_str().unwrap_or("").to_owned())
        .collect();
    // The breaker is open: no request reaches the endpoint any more.
    let breaker = factory
        .models()
        .backend(fare_progress::Role::Executed)
        .breaker()
        .unwrap();
    assert_eq!(breaker.state, "open", "{breaker:?} {reasons:?}");
    // Steps 1 and 2 wait for the client's own timeout (the failures the breaker counts);
    // every later step is answered at once by the open breaker.
    let slow = outs[1..]
        .iter()
        .filter(|o| o.timing.progress_ms >= 300.0)
        .count();
    assert!(slow <= 2, "{slow} slow steps: {reasons:?}");
    for (o, why) in outs[3..].iter().zip(&reasons[2..]) {
        assert!(why.contains("circuit open"), "{why}");
        assert!(o.timing.progress_ms < 300.0, "{}", o.timing.progress_ms);
    }
    // The server's deadline never cut a request short: each failure was the client's own.
    assert!(
        reasons
            .iter()
            .all(|r| !r.contains("timed out after 2000 ms")),
        "{reasons:?}"
    );
}

#[test]
fn progress_settings_that_cannot_fit_the_server_deadline_are_rejected() {
    let args = crate::config::ServeArgs::default();
    // The old defaults: 3 attempts x 8000 ms > 10000 ms.
    let text = "[progress]\nexecuted = \"openai\"\n[progress.openai]\ntimeout_ms = 8000\nmax_retries = 2\n";
    let e = Config::from_layers(Some(("f", text)), &args)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("config key progress.openai.timeout_ms:"),
        "{e}"
    );
    for k in [
        "max_retries",
        "backoff_max_ms",
        "max_retry_after_ms",
        "server.progress_timeout_ms",
    ] {
        assert!(e.contains(k), "{k} not named in {e}");
    }
    // A long Retry-After allowance counts too.
    let text = "[progress]\nimagined = \"openai\"\n[progress.openai]\nmax_retry_after_ms = 9000\n";
    assert!(Config::from_layers(Some(("f", text)), &args).is_err());
    // The defaults fit, for both roles, and so does the RoboTwin config.
    let text = "[progress]\nexecuted = \"openai\"\nimagined = \"openai\"\n";
    let c = Config::from_layers(Some(("f", text)), &args).unwrap();
    let pc = crate::config::progress_config(&c.progress).unwrap();
    match pc.executed {
        fare_progress::BackendConfig::Openai(o) => {
            assert!(
                o.worst_case_latency()
                    <= std::time::Duration::from_millis(c.server.progress_timeout_ms)
            );
        }
        other => panic!("{other:?}"),
    }
    // A progress backend that is not openai is not constrained.
    let text = "[server]\nprogress_timeout_ms = 1\n";
    assert!(Config::from_layers(Some(("f", text)), &args).is_ok());
}

#[test]
fn the_session_side_config_keys_are_range_checked() {
    let args = crate::config::ServeArgs::default();
    let c = Config::embedded().unwrap();
    assert_eq!(c.actions.max_normalized_abs, 10.0);
    assert_eq!(c.trace.max_bytes, 4 << 30);
    for (text, want) in [
        (
            "[actions]\nmax_normalized_abs = 0.5\n",
            "config key actions.max_normalized_abs: must be finite and >= 1",
        ),
        (
            "[actions]\nmax_normalized_abs = inf\n",
            "config key actions.max_normalized_abs:",
        ),
        (
            "[trace]\nmax_bytes = 1000\n",
            "config key trace.max_bytes: must be 0 (no cap) or >= 1048576",
        ),
    ] {
        let e = Config::from_layers(Some(("f", text)), &args)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with(want), "{text:?}: {e}");
    }
    assert!(Config::from_layers(Some(("f", "[trace]\nmax_bytes = 0\n")), &args).is_ok());
}
