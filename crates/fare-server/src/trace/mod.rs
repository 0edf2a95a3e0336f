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
//!
//! # Layout
//! This file holds the record types ([`SessionHeader`], [`ChunkTrace`]) and the sink traits;
//! `jsonl` the JSONL files, `line` their lines, `retention` the size cap, `writer` the writer
//! threads, `tests` the unit tests.

use std::fs;
use std::io;
use std::path::Path;
use std::sync::{Arc, Mutex};

use fare_proto::domain::{ActionChunk, Keyframe, StepDecision, Timing};

use crate::config::FareSettings;
use crate::engine::ProgressEstimate;

mod jsonl;
mod line;
mod retention;
#[cfg(test)]
mod tests;
mod writer;

pub use jsonl::{JsonlSessionTrace, JsonlTraceSink};
pub use line::image_sha256;
pub use writer::TraceWriters;
pub(crate) use writer::{TraceHandle, TraceMsg};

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
    pub decision: StepDecision,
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

/// Reads a JSONL trace back as JSON values (for tests and tools).
pub fn read_trace(path: &Path) -> io::Result<Vec<serde_json::Value>> {
    fs::read_to_string(path)?
        .lines()
        .map(|l| serde_json::from_str(l).map_err(io::Error::other))
        .collect()
}
