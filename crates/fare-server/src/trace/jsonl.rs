//! The JSONL trace files: [`JsonlTraceSink`] opens `<dir>/<session_id>/trace.jsonl` per
//! session, and [`JsonlSessionTrace`] appends its lines and writes its content-addressed PNGs.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use fare_proto::domain::Keyframe;
use image::RgbImage;

use super::line::{image_sha256, unix_ms, KeyframeRef, Line, ViewRef};
use super::retention::{dir_bytes, started_ms, Retention, Usage};
use super::{lock, ChunkTrace, SessionHeader, SessionTrace, TraceSink};
use crate::config::TraceImages;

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
        // The session's record is complete: put it on disk before saying so (this runs
        // on the session's own writer thread, never on the runtime).
        let synced = self.out.get_ref().sync_all();
        self.closed = true;
        self.retention.close(&self.session_id);
        r.and(synced)
    }
}
