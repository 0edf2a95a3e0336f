//! The writer threads: [`TraceHandle`] queues a session's records to its own thread, and
//! [`TraceWriters`] counts the threads so shutdown can wait until each has closed its file.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use super::{lock, ChunkTrace, SessionTrace};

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
