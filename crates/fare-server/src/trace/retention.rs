//! The size cap (`trace.max_bytes`): what the trace folder holds per session, and the
//! deletion of the oldest closed sessions' folders when it is over the cap.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::{self, BufRead};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::lock;

/// Bytes under a folder (files only, recursively; unreadable entries count 0).
pub(super) fn dir_bytes(dir: &Path) -> u64 {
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
pub(super) fn started_ms(dir: &Path) -> u128 {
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
pub(super) struct Usage {
    /// Closed sessions by (start time, id): their bytes.
    pub(super) closed: BTreeMap<(u128, String), u64>,
    /// Open sessions: (start time, bytes written so far).
    pub(super) open: HashMap<String, (u128, u64)>,
}

impl Usage {
    pub(super) fn total(&self) -> u64 {
        self.closed.values().sum::<u64>() + self.open.values().map(|(_, b)| b).sum::<u64>()
    }
}

/// The size cap shared by a sink and its session traces.
#[derive(Debug)]
pub(super) struct Retention {
    pub(super) dir: PathBuf,
    /// 0: no cap.
    pub(super) max_bytes: u64,
    pub(super) usage: Mutex<Usage>,
}

impl Retention {
    /// Deletes the oldest closed sessions until the folder fits the cap (or none is left).
    /// The victims are chosen under the lock and deleted after it is released, so a slow
    /// file system never holds up the other sessions' writers.
    pub(super) fn enforce(&self) {
        if self.max_bytes == 0 {
            return;
        }
        let victims = {
            let mut u = lock(&self.usage);
            let mut total = u.total();
            let mut victims = Vec::new();
            while total > self.max_bytes {
                let Some(((_started, id), bytes)) = u.closed.pop_first() else {
                    break;
                };
                total = total.saturating_sub(bytes);
                victims.push((id, bytes));
            }
            victims
        };
        for (id, bytes) in victims {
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
        }
    }

    pub(super) fn add(&self, session: &str, bytes: u64) {
        if let Some(e) = lock(&self.usage).open.get_mut(session) {
            e.1 += bytes;
        }
        self.enforce();
    }

    pub(super) fn close(&self, session: &str) {
        // The folder's real size (PNGs shared between chunks are counted once), measured
        // before taking the lock: walking a folder is a file-system call that can block.
        let bytes = dir_bytes(&self.dir.join(session));
        let mut u = lock(&self.usage);
        if let Some((started, _)) = u.open.remove(session) {
            u.closed.insert((started, session.to_owned()), bytes);
        }
        drop(u);
        self.enforce();
    }
}
