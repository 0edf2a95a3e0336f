//! What a session leaves behind: a trace line per committed step, the `fare_*` metrics, and
//! on shutdown the last chunk and closing line of every open session.

use std::sync::Arc;
use std::time::Duration;

use super::{observation, rig, rig_with, run_episode, settings};
use crate::config::TraceImages;
use crate::testing::ScriptedProgressFactory;
use crate::trace::{read_trace, JsonlTraceSink};

#[tokio::test]
async fn every_committed_step_is_traced() {
    let dir = tempfile::tempdir().unwrap();
    let sink = Arc::new(JsonlTraceSink::new(dir.path(), TraceImages::Png).unwrap());
    let r = rig_with(settings(), ScriptedProgressFactory::default(), Some(sink));
    let id = r.open(8).await;
    let outs = run_episode(&r, &id, 3).await;
    // A rejected request leaves no trace line.
    let _ = r
        .step(&id, observation(&r.engine.info_clone(), 0, 0, None))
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
    let id = r.open(1).await;
    run_episode(&r, &id, 2).await;
    let _ = r
        .step(&id, observation(&r.engine.info_clone(), 0, 0, None))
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

#[tokio::test]
async fn shutdown_writes_the_last_chunk_and_closed_line_of_every_open_session() {
    let dir = tempfile::tempdir().unwrap();
    let sink = Arc::new(JsonlTraceSink::new(dir.path(), TraceImages::Hash).unwrap());
    let r = rig_with(settings(), ScriptedProgressFactory::default(), Some(sink));
    let mut ids = Vec::new();
    for (seed, chunks) in [(1, 2), (2, 3)] {
        let id = r.open(seed).await;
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
