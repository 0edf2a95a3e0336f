//! The session lifecycle and its limits: create, step and close, the session count and
//! readiness, the bounded queue, determinism across concurrent sessions, idle expiry and
//! the session-side config keys' ranges.

use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::{clean_episode, gated_session, observation, request, rig, run_episode, settings};
use crate::config::Config;
use crate::manager::Readiness;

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
        .step(&id, observation(&r.engine.info_clone(), 3, 0, None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    assert_eq!(
        r.manager.close(&id, "client").unwrap_err().code(),
        tonic::Code::NotFound
    );
}

#[tokio::test]
async fn max_sessions_and_readiness() {
    let r = rig();
    let mut ids = Vec::new();
    for s in 0..4 {
        ids.push(r.open(s).await);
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
async fn session_queue_is_bounded() {
    let gate = Arc::new(tokio::sync::Semaphore::new(0));
    let mut s = settings();
    s.session_queue_depth = 1;
    let (r, id, info) = gated_session(s, gate.clone()).await;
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
        .step(&id, observation(&info, 2, 2, Some(0.5)))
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_match_a_serial_run() {
    let want = clean_episode(11, 4).await;

    let r = rig();
    let ids = [r.open(11).await, r.open(11).await];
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
    let other = r.open(12).await;
    let o = run_episode(&r, &other, 1).await;
    assert_ne!(o[0].actions, want[0].actions);
}

#[tokio::test(start_paused = true)]
async fn idle_sessions_expire() {
    let r = rig();
    let idle = r.open(1).await;
    let busy = r.open(2).await;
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
