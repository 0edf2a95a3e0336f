//! Unit tests of the traces: the JSONL lines and deduplicated images, hash-only mode, the
//! size cap and the writer count.

use std::time::Duration;

use fare_proto::domain::{NotRun, StepDecision};
use image::RgbImage;

use super::retention::dir_bytes;
use super::*;
use crate::config::TraceImages;

fn kf(v: u8) -> Keyframe {
    Keyframe {
        views: vec![
            RgbImage::from_pixel(4, 2, image::Rgb([v, v, v])),
            RgbImage::new(2, 2),
        ],
        capture_time_s: f64::from(v),
    }
}

#[test]
fn jsonl_trace_has_header_chunks_and_deduplicated_images() {
    let dir = tempfile::tempdir().unwrap();
    let sink = JsonlTraceSink::new(dir.path(), TraceImages::Png).unwrap();
    let header = SessionHeader {
        session_id: "s1".into(),
        instruction: "lift".into(),
        seed: 3,
        cameras: vec!["a".into(), "b".into()],
        fare: crate::config::Config::embedded().unwrap().fare,
        goal: Some(Arc::new(kf(9))),
    };
    let mut t = sink.open(&header).unwrap();
    let actions = ActionChunk {
        data: vec![0.5; 4],
        steps: 2,
        channels: 2,
    };
    for i in 0..2u64 {
        t.append(&ChunkTrace {
            chunk_index: i,
            keyframes: Arc::new(vec![kf(1), kf(1)]),
            executed_actions: None,
            robot_state: None,
            client_progress: None,
            progress: ProgressEstimate::invalid("client", "first observation"),
            decision: StepDecision::not_run(0, "client", vec![NotRun::FirstObservation]),
            actions: actions.clone(),
            timing: Timing::default(),
            cache_chunks: i + 1,
            cache_bytes: 10,
            replay: (i == 1).then(|| serde_json::json!({"step": i})),
        })
        .unwrap();
    }
    t.close("client").unwrap();
    let lines = read_trace(&dir.path().join("s1/trace.jsonl")).unwrap();
    assert_eq!(lines.len(), 4);
    assert_eq!(lines[0]["kind"], "session");
    assert_eq!(lines[0]["instruction"], "lift");
    assert_eq!(lines[1]["kind"], "chunk");
    assert_eq!(lines[2]["chunk_index"], 1);
    assert_eq!(lines[2]["decision"]["not_run"][0], "first_observation");
    assert!(lines[2]["decision"]["record"].is_null());
    assert_eq!(lines[2]["actions"]["data"][0], 0.5);
    assert_eq!(lines[3]["kind"], "closed");
    assert!(lines[1].get("replay").is_none());
    assert_eq!(lines[2]["replay"]["step"], 1);
    let view = &lines[1]["keyframes"][0]["views"][0];
    assert_eq!(view["camera"], "a");
    assert_eq!(
        view["sha256"].as_str().unwrap(),
        image_sha256(&kf(1).views[0])
    );
    let png = dir.path().join("s1").join(view["file"].as_str().unwrap());
    let back = image::open(&png).unwrap().into_rgb8();
    assert_eq!(back, kf(1).views[0]);
    // Distinct views: kf(1)'s two, kf(9)'s first (its second equals kf(1)'s second).
    let files = fs::read_dir(dir.path().join("s1/images")).unwrap().count();
    assert_eq!(files, 3);
}

fn header(id: &str) -> SessionHeader {
    SessionHeader {
        session_id: id.into(),
        instruction: "x".into(),
        seed: 0,
        cameras: vec!["a".into(), "b".into()],
        fare: crate::config::Config::embedded().unwrap().fare,
        goal: None,
    }
}

fn chunk(i: u64) -> ChunkTrace {
    ChunkTrace {
        chunk_index: i,
        keyframes: Arc::new(vec![kf(i as u8)]),
        executed_actions: None,
        robot_state: None,
        client_progress: None,
        progress: ProgressEstimate::invalid("client", "first observation"),
        decision: StepDecision::not_run(0, "client", vec![]),
        actions: ActionChunk {
            data: vec![0.25; 64],
            steps: 8,
            channels: 8,
        },
        timing: Timing::default(),
        cache_chunks: 1,
        cache_bytes: 1,
        replay: None,
    }
}

#[test]
fn the_size_cap_deletes_the_oldest_closed_sessions_first() {
    let dir = tempfile::tempdir().unwrap();
    // One closed session of the same shape, to size the cap: room for about two.
    {
        let probe = JsonlTraceSink::new(dir.path().join("probe"), TraceImages::Png).unwrap();
        let mut t = probe.open(&header("p")).unwrap();
        for i in 0..3 {
            t.append(&chunk(i)).unwrap();
        }
        t.close("client").unwrap();
    }
    let one = dir_bytes(&dir.path().join("probe/p"));
    assert!(one > 0);
    let root = dir.path().join("traces");
    let sink = JsonlTraceSink::with_max_bytes(&root, TraceImages::Png, one * 5 / 2).unwrap();
    for id in ["s1", "s2", "s3"] {
        let mut t = sink.open(&header(id)).unwrap();
        for i in 0..3 {
            t.append(&chunk(i)).unwrap();
        }
        t.close("client").unwrap();
        // Distinct start times.
        std::thread::sleep(Duration::from_millis(3));
    }
    // s1 (the oldest) went when s3 pushed the folder over the cap.
    assert!(!root.join("s1").exists());
    assert!(root.join("s2/trace.jsonl").is_file() && root.join("s3/trace.jsonl").is_file());
    assert!(
        dir_bytes(&root) <= one * 5 / 2,
        "{} > cap",
        dir_bytes(&root)
    );
    assert!(sink.usage_bytes() <= one * 5 / 2);
    // An open session is never deleted, even when it alone is over the cap.
    let mut open = sink.open(&header("s4")).unwrap();
    for i in 0..12 {
        open.append(&chunk(i)).unwrap();
    }
    assert!(root.join("s4/trace.jsonl").is_file());
    assert!(
        !root.join("s2").exists(),
        "closed sessions go before open ones"
    );
    open.close("client").unwrap();
    // A restarted server counts what is already there and deletes the oldest first.
    let root = dir.path().join("restart");
    let uncapped = JsonlTraceSink::new(&root, TraceImages::Png).unwrap();
    for id in ["old", "new"] {
        let mut t = uncapped.open(&header(id)).unwrap();
        for i in 0..3 {
            t.append(&chunk(i)).unwrap();
        }
        t.close("client").unwrap();
        std::thread::sleep(Duration::from_millis(3));
    }
    let again = JsonlTraceSink::with_max_bytes(&root, TraceImages::Png, one * 3 / 2).unwrap();
    assert!(!root.join("old").exists());
    assert!(root.join("new/trace.jsonl").is_file());
    assert_eq!(again.usage_bytes(), dir_bytes(&root));
}

#[tokio::test]
async fn writers_are_counted_until_they_close() {
    let dir = tempfile::tempdir().unwrap();
    let sink = JsonlTraceSink::new(dir.path(), TraceImages::Hash).unwrap();
    let writers = TraceWriters::default();
    let h = TraceHandle::spawn(sink.open(&header("w")).unwrap(), 4, "w", &writers);
    assert_eq!(writers.running(), 1);
    h.send(TraceMsg::Chunk(Box::new(chunk(0)))).await;
    // Not closed yet: the wait times out.
    assert!(!writers.wait_idle(Duration::from_millis(20)).await);
    h.send(TraceMsg::Close("shutdown".into())).await;
    assert!(writers.wait_idle(Duration::from_secs(10)).await);
    assert_eq!(writers.running(), 0);
    let lines = read_trace(&dir.path().join("w/trace.jsonl")).unwrap();
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[2]["reason"], "shutdown");
}

#[test]
fn hash_mode_writes_no_images() {
    let dir = tempfile::tempdir().unwrap();
    let sink = JsonlTraceSink::new(dir.path(), TraceImages::Hash).unwrap();
    let header = SessionHeader {
        session_id: "s2".into(),
        instruction: "x".into(),
        seed: 0,
        cameras: vec!["a".into(), "b".into()],
        fare: crate::config::Config::embedded().unwrap().fare,
        goal: Some(Arc::new(kf(2))),
    };
    sink.open(&header).unwrap();
    let lines = read_trace(&dir.path().join("s2/trace.jsonl")).unwrap();
    assert!(lines[0]["goal"]["views"][0]["file"].is_null());
    assert_eq!(
        fs::read_dir(dir.path().join("s2/images")).unwrap().count(),
        0
    );
}
