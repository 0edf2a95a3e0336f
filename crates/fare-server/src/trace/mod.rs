//! Append-only traces: every chunk's inputs, outputs and decision record.
//!
//! [`TraceSink`] opens one [`SessionTrace`] per session; the session actor hands each
//! committed step to it through a bounded queue served by a dedicated writer thread, so
//! file I/O and PNG encoding never run on the async runtime or in the step's latency.
//!
//! [`JsonlTraceSink`] writes `<dir>/<session_id>/trace.jsonl`: a `session` line, then one
//! `chunk` line per committed step (and a final `closed` line). Camera views are not put in
//! the JSON: each view is referenced by the SHA-256 of its raw RGB8 bytes, and with
//! `trace.images = "png"` stored once as `<dir>/<session_id>/images/<sha256>.png`
//! (lossless, content-addressed, so a static scene costs one file). That keeps the JSONL
//! small enough to grep and replay, and the images exact for offline analysis.
//!
//! # Shutdown and retention
//! Each writer thread is counted in a [`TraceWriters`]; on shutdown the server closes every
//! session and waits for the count to reach zero, so the last chunk and the `closed` line of
//! every open session are on disk before the process exits. With `trace.max_bytes` set the
//! sink keeps the folder under that size by deleting the folders of the oldest closed
//! sessions (by start time) as sessions open, write and close; a session still open is never
//! deleted, so open sessions alone may exceed the cap.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use fare_proto::domain::{ActionChunk, DecisionRecord, Keyframe, Timing};
use image::RgbImage;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::config::{FareSettings, TraceImages};
use crate::engine::ProgressEstimate;

/// The session header written when a trace opens.
#[derive(Debug, Clone)]
pub struct SessionHeader {
    /// Session id.
    pub session_id: String,
    /// Instruction.
    pub instruction: String,
    /// Seed.
    pub seed: u64,
    /// Camera names in order.
    pub cameras: Vec<String>,
    /// FaRe settings in effect.
    pub fare: FareSettings,
    /// Goal observation, if any.
    pub goal: Option<Arc<Keyframe>>,
}

/// One committed step.
#[derive(Debug, Clone)]
pub struct ChunkTrace {
    /// Chunk index.
    pub chunk_index: u64,
    /// The observation's keyframes.
    pub keyframes: Arc<Vec<Keyframe>>,
    /// Executed actions it carried.
    pub executed_actions: Option<ActionChunk>,
    /// Measured robot state it carried.
    pub robot_state: Option<ActionChunk>,
    /// Client-reported progress it carried.
    pub client_progress: Option<f32>,
    /// p_t as estimated.
    pub progress: ProgressEstimate,
    /// The controller's record.
    pub decision: DecisionRecord,
    /// The actions sent back.
    pub actions: ActionChunk,
    /// Timing.
    pub timing: Timing,
    /// Cache segments after the step.
    pub cache_chunks: u64,
    /// Cache bytes after the step.
    pub cache_bytes: u64,
    /// What the controller consumed and committed, for `fare replay` (see
    /// [`crate::engine::Controller::replay_record`]).
    pub replay: Option<serde_json::Value>,
}

/// Opens per-session traces.
pub trait TraceSink: Send + Sync + 'static {
    /// Opens the trace of a new session and writes its header.
    fn open(&self, header: &SessionHeader) -> io::Result<Box<dyn SessionTrace>>;
}

/// One session's append-only trace.
pub trait SessionTrace: Send + 'static {
    /// Appends a committed step.
    fn append(&mut self, chunk: &ChunkTrace) -> io::Result<()>;
    /// Appends the closing line and flushes.
    fn close(&mut self, reason: &str) -> io::Result<()>;
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Bytes under a folder (files only, recursively; unreadable entries count 0).
fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_bytes(&e.path()),
            Ok(_) => e.metadata().map_or(0, |m| m.len()),
            Err(_) => 0,
        })
        .sum()
}

/// When a session's trace started: its header's `unix_ms`, else the file's mtime.
fn started_ms(dir: &Path) -> u128 {
    let path = dir.join("trace.jsonl");
    let from_header = File::open(&path).ok().and_then(|f| {
        let mut line = String::new();
        io::BufReader::new(f).read_line(&mut line).ok()?;
        let v: serde_json::Value = serde_json::from_str(&line).ok()?;
        v.get("unix_ms")?.as_u64().map(u128::from)
    });
    from_header.unwrap_or_else(|| {
        fs::metadata(&path)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_millis())
    })
}

/// Bytes the trace folder holds, per session, for the size cap.
#[derive(Debug, Default)]
struct Usage {
    /// Closed sessions by (start time, id): their bytes.
    closed: BTreeMap<(u128, String), u64>,
    /// Open sessions: (start time, bytes written so far).
    open: HashMap<String, (u128, u64)>,
}

impl Usage {
    fn total(&self) -> u64 {
        self.closed.values().sum::<u64>() + self.open.values().map(|(_, b)| b).sum::<u64>()
    }
}

/// The size cap shared by a sink and its session traces.
#[derive(Debug)]
struct Retention {
    dir: PathBuf,
    /// 0: no cap.
    max_bytes: u64,
    usage: Mutex<Usage>,
}

impl Retention {
    /// Deletes the oldest closed sessions until the folder fits the cap (or none is left).
    fn enforce(&self) {
        if self.max_bytes == 0 {
            return;
        }
        let mut u = lock(&self.usage);
        let mut total = u.total();
        while total > self.max_bytes {
            let Some(((started, id), bytes)) = u.closed.pop_first() else {
                break;
            };
            let _ = started;
            match fs::remove_dir_all(self.dir.join(&id)) {
                Ok(()) => {
                    tracing::info!(session = %id, bytes, "trace deleted (trace.max_bytes)");
                    metrics::counter!("fare_traces_deleted_total").increment(1);
                }
                Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                Err(e) => {
                    tracing::warn!(session = %id, error = %e, "cannot delete an old trace");
                }
            }
            total = total.saturating_sub(bytes);
        }
    }

    fn add(&self, session: &str, bytes: u64) {
        if let Some(e) = lock(&self.usage).open.get_mut(session) {
            e.1 += bytes;
        }
        self.enforce();
    }

    fn close(&self, session: &str) {
        let mut u = lock(&self.usage);
        if let Some((started, _)) = u.open.remove(session) {
            // The folder's real size (PNGs shared between chunks are counted once).
            let bytes = dir_bytes(&self.dir.join(session));
            u.closed.insert((started, session.to_owned()), bytes);
        }
        drop(u);
        self.enforce();
    }
}

/// JSONL + content-addressed PNG traces under a folder.
#[derive(Debug, Clone)]
pub struct JsonlTraceSink {
    dir: PathBuf,
    images: TraceImages,
    retention: Arc<Retention>,
}

impl JsonlTraceSink {
    /// Traces under `dir` (created when missing), without a size cap.
    pub fn new(dir: impl Into<PathBuf>, images: TraceImages) -> io::Result<Self> {
        let dir = dir.into();
        fs::create_dir_all(&dir)?;
        let retention = Arc::new(Retention {
            dir: dir.clone(),
            max_bytes: 0,
            usage: Mutex::new(Usage::default()),
        });
        Ok(Self {
            dir,
            images,
            retention,
        })
    }

    /// Traces under `dir` kept under `max_bytes` (0: no cap; `trace.max_bytes`). The
    /// sessions already in the folder count as closed; the oldest go first.
    pub fn with_max_bytes(
        dir: impl Into<PathBuf>,
        images: TraceImages,
        max_bytes: u64,
    ) -> io::Result<Self> {
        let mut sink = Self::new(dir, images)?;
        let mut usage = Usage::default();
        if max_bytes > 0 {
            for e in fs::read_dir(&sink.dir)?.flatten() {
                let path = e.path();
                if path.join("trace.jsonl").is_file() {
                    let id = e.file_name().to_string_lossy().into_owned();
                    usage
                        .closed
                        .insert((started_ms(&path), id), dir_bytes(&path));
                }
            }
        }
        sink.retention = Arc::new(Retention {
            dir: sink.dir.clone(),
            max_bytes,
            usage: Mutex::new(usage),
        });
        sink.retention.enforce();
        Ok(sink)
    }

    /// Bytes the folder holds as the cap counts them (closed sessions plus what the open
    /// ones wrote).
    pub fn usage_bytes(&self) -> u64 {
        lock(&self.retention.usage).total()
    }
}

/// A session's JSONL trace file.
#[derive(Debug)]
pub struct JsonlSessionTrace {
    out: BufWriter<File>,
    images_dir: PathBuf,
    images: TraceImages,
    session_id: String,
    cameras: Vec<String>,
    retention: Arc<Retention>,
    /// Image bytes written since they were last reported to the retention.
    written: std::cell::Cell<u64>,
    closed: bool,
}

impl Drop for JsonlSessionTrace {
    fn drop(&mut self) {
        if !self.closed {
            self.retention.close(&self.session_id);
        }
    }
}

#[derive(Serialize)]
struct ViewRef<'a> {
    camera: &'a str,
    height: u32,
    width: u32,
    sha256: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    file: Option<String>,
}

#[derive(Serialize)]
struct KeyframeRef<'a> {
    capture_time_s: f64,
    views: Vec<ViewRef<'a>>,
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum Line<'a> {
    Session {
        session_id: &'a str,
        unix_ms: u128,
        instruction: &'a str,
        seed: u64,
        cameras: &'a [String],
        fare: &'a FareSettings,
        goal: Option<KeyframeRef<'a>>,
    },
    Chunk {
        session_id: &'a str,
        unix_ms: u128,
        chunk_index: u64,
        keyframes: Vec<KeyframeRef<'a>>,
        executed_actions: &'a Option<ActionChunk>,
        #[serde(skip_serializing_if = "Option::is_none")]
        robot_state: &'a Option<ActionChunk>,
        client_progress: Option<f32>,
        progress: &'a ProgressEstimate,
        decision: &'a DecisionRecord,
        actions: &'a ActionChunk,
        timing: &'a Timing,
        cache_chunks: u64,
        cache_bytes: u64,
        #[serde(skip_serializing_if = "Option::is_none")]
        replay: Option<&'a serde_json::Value>,
    },
    Closed {
        session_id: &'a str,
        unix_ms: u128,
        reason: &'a str,
    },
}

fn unix_ms() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis())
}

/// Hex SHA-256 of an image's raw RGB8 bytes (its identity in traces).
pub fn image_sha256(img: &RgbImage) -> String {
    let digest = Sha256::digest(img.as_raw());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

impl JsonlSessionTrace {
    fn view_ref<'a>(&self, camera: &'a str, img: &RgbImage) -> io::Result<ViewRef<'a>> {
        let sha256 = image_sha256(img);
        let file = match self.images {
            TraceImages::Hash => None,
            TraceImages::Png => {
                let name = format!("{sha256}.png");
                let path = self.images_dir.join(&name);
                if !path.exists() {
                    // Write to a temporary name and rename, so a crash never leaves a
                    // truncated file under the content address.
                    let tmp = self.images_dir.join(format!("{sha256}.tmp"));
                    img.save_with_format(&tmp, image::ImageFormat::Png)
                        .map_err(io::Error::other)?;
                    fs::rename(&tmp, &path)?;
                    self.written
                        .set(self.written.get() + fs::metadata(&path).map_or(0, |m| m.len()));
                }
                Some(format!("images/{name}"))
            }
        };
        Ok(ViewRef {
            camera,
            height: img.height(),
            width: img.width(),
            sha256,
            file,
        })
    }

    fn keyframe_ref<'a>(&self, cams: &'a [String], k: &Keyframe) -> io::Result<KeyframeRef<'a>> {
        let views = k
            .views
            .iter()
            .zip(cams)
            .map(|(img, cam)| self.view_ref(cam, img))
            .collect::<io::Result<Vec<_>>>()?;
        Ok(KeyframeRef {
            capture_time_s: k.capture_time_s,
            views,
        })
    }

    fn write_line(&mut self, line: &Line<'_>) -> io::Result<()> {
        let text = serde_json::to_vec(line)?;
        self.out.write_all(&text)?;
        self.out.write_all(b"\n")?;
        self.out.flush()?;
        let bytes = self.written.take() + text.len() as u64 + 1;
        self.retention.add(&self.session_id, bytes);
        Ok(())
    }
}

impl TraceSink for JsonlTraceSink {
    fn open(&self, h: &SessionHeader) -> io::Result<Box<dyn SessionTrace>> {
        let dir = self.dir.join(&h.session_id);
        let images_dir = dir.join("images");
        fs::create_dir_all(&images_dir)?;
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("trace.jsonl"))?;
        lock(&self.retention.usage)
            .open
            .insert(h.session_id.clone(), (unix_ms(), 0));
        let mut t = JsonlSessionTrace {
            out: BufWriter::new(file),
            images_dir,
            images: self.images,
            session_id: h.session_id.clone(),
            cameras: h.cameras.clone(),
            retention: self.retention.clone(),
            written: std::cell::Cell::new(0),
            closed: false,
        };
        let cams = h.cameras.clone();
        let goal = h
            .goal
            .as_ref()
            .map(|g| t.keyframe_ref(&cams, g))
            .transpose()?;
        let line = Line::Session {
            session_id: &h.session_id,
            unix_ms: unix_ms(),
            instruction: &h.instruction,
            seed: h.seed,
            cameras: &cams,
            fare: &h.fare,
            goal,
        };
        t.write_line(&line)?;
        Ok(Box::new(t))
    }
}

impl SessionTrace for JsonlSessionTrace {
    fn append(&mut self, c: &ChunkTrace) -> io::Result<()> {
        let cams = self.cameras.clone();
        let keyframes = c
            .keyframes
            .iter()
            .map(|k| self.keyframe_ref(&cams, k))
            .collect::<io::Result<Vec<_>>>()?;
        let session_id = self.session_id.clone();
        let line = Line::Chunk {
            session_id: &session_id,
            unix_ms: unix_ms(),
            chunk_index: c.chunk_index,
            keyframes,
            executed_actions: &c.executed_actions,
            robot_state: &c.robot_state,
            client_progress: c.client_progress,
            progress: &c.progress,
            decision: &c.decision,
            actions: &c.actions,
            timing: &c.timing,
            cache_chunks: c.cache_chunks,
            cache_bytes: c.cache_bytes,
            replay: c.replay.as_ref(),
        };
        self.write_line(&line)
    }

    fn close(&mut self, reason: &str) -> io::Result<()> {
        let session_id = self.session_id.clone();
        let r = self.write_line(&Line::Closed {
            session_id: &session_id,
            unix_ms: unix_ms(),
            reason,
        });
        self.closed = true;
        self.retention.close(&self.session_id);
        r
    }
}

#[derive(Debug, Default)]
struct WritersInner {
    running: Mutex<usize>,
    done: Condvar,
}

/// Counts a server's trace writer threads, so shutdown can wait until each has written its
/// last record and closed its file.
#[derive(Debug, Clone, Default)]
pub struct TraceWriters {
    inner: Arc<WritersInner>,
}

/// Held by a writer thread while it runs.
struct WriterGuard(Arc<WritersInner>);

impl Drop for WriterGuard {
    fn drop(&mut self) {
        let mut n = lock(&self.0.running);
        *n = n.saturating_sub(1);
        self.0.done.notify_all();
    }
}

impl TraceWriters {
    fn enter(&self) -> WriterGuard {
        *lock(&self.inner.running) += 1;
        WriterGuard(self.inner.clone())
    }

    /// Writer threads still running.
    pub fn running(&self) -> usize {
        *lock(&self.inner.running)
    }

    /// Waits (on a blocking thread) until no writer runs, at most `timeout`. True when none
    /// is left.
    pub async fn wait_idle(&self, timeout: Duration) -> bool {
        let inner = self.inner.clone();
        let waited = tokio::task::spawn_blocking(move || {
            let n = lock(&inner.running);
            let (n, _) = inner
                .done
                .wait_timeout_while(n, timeout, |n| *n > 0)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            *n == 0
        })
        .await;
        waited.unwrap_or(false)
    }
}

/// Messages to a trace writer thread.
#[derive(Debug)]
pub(crate) enum TraceMsg {
    Chunk(Box<ChunkTrace>),
    Close(String),
}

/// The sending side of a session's trace writer thread.
#[derive(Debug, Clone)]
pub(crate) struct TraceHandle {
    tx: tokio::sync::mpsc::Sender<TraceMsg>,
}

impl TraceHandle {
    /// Starts a writer thread for `trace` with a queue of `depth` records, counted in
    /// `writers` until it has written the closing line (or its session is gone).
    pub(crate) fn spawn(
        mut trace: Box<dyn SessionTrace>,
        depth: usize,
        session: &str,
        writers: &TraceWriters,
    ) -> Self {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<TraceMsg>(depth.max(1));
        let session = session.to_owned();
        let guard = writers.enter();
        let spawned = std::thread::Builder::new()
            .name(format!(
                "fare-trace-{}",
                session.chars().take(8).collect::<String>()
            ))
            .spawn(move || {
                let _guard = guard;
                while let Some(msg) = rx.blocking_recv() {
                    let r = match &msg {
                        TraceMsg::Chunk(c) => trace.append(c),
                        TraceMsg::Close(reason) => trace.close(reason),
                    };
                    if let Err(e) = r {
                        tracing::error!(session = %session, error = %e, "trace write failed");
                        metrics::counter!("fare_trace_errors_total").increment(1);
                    }
                    if matches!(msg, TraceMsg::Close(_)) {
                        break;
                    }
                }
            });
        if let Err(e) = spawned {
            tracing::error!(error = %e, "cannot start a trace writer thread; tracing off for this session");
        }
        Self { tx }
    }

    /// Queues a record; waits when the writer is behind (back-pressure, nothing dropped).
    pub(crate) async fn send(&self, msg: TraceMsg) {
        if self.tx.send(msg).await.is_err() {
            tracing::warn!("trace writer gone; record dropped");
        }
    }
}

/// Reads a JSONL trace back as JSON values (for tests and tools).
pub fn read_trace(path: &Path) -> io::Result<Vec<serde_json::Value>> {
    fs::read_to_string(path)?
        .lines()
        .map(|l| serde_json::from_str(l).map_err(io::Error::other))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use fare_proto::domain::SkipReason;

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
                decision: DecisionRecord::continue_only(
                    "client",
                    vec![SkipReason::FirstObservation],
                ),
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
        assert_eq!(lines[2]["decision"]["skip_reasons"][0], "first_observation");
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
            decision: DecisionRecord::continue_only("client", vec![]),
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
}
