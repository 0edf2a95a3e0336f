//! The engine pool: where blocking model work runs, off the async runtime.
//!
//! Two bounds: at most `workers` blocking jobs run at once (each on tokio's blocking
//! threads), and at most `workers + queue_depth` steps are admitted to the engine at once.
//! A step that cannot be admitted fails right away with RESOURCE_EXHAUSTED instead of
//! queueing without bound. Jobs of an admitted step wait for a worker.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::ServerError;

/// Bounded blocking-job executor shared by all sessions.
#[derive(Debug)]
pub struct EnginePool {
    workers: Arc<Semaphore>,
    admission: Arc<Semaphore>,
    admitted_max: usize,
}

/// Proof that a step was admitted; dropping it frees the slot.
#[derive(Debug)]
pub struct Admission {
    _permit: OwnedSemaphorePermit,
}

impl EnginePool {
    /// A pool with `workers` concurrent jobs and `queue_depth` waiting steps.
    pub fn new(workers: usize, queue_depth: usize) -> Self {
        let workers = workers.max(1);
        let admitted_max = workers + queue_depth;
        Self {
            workers: Arc::new(Semaphore::new(workers)),
            admission: Arc::new(Semaphore::new(admitted_max)),
            admitted_max,
        }
    }

    /// Admits one step, or RESOURCE_EXHAUSTED when the engine queue is full.
    pub fn admit(&self) -> Result<Admission, ServerError> {
        self.admission
            .clone()
            .try_acquire_owned()
            .map(|p| Admission { _permit: p })
            .map_err(|_| {
                metrics::counter!("fare_rejected_total", "reason" => "engine_queue_full").increment(1);
                ServerError::ResourceExhausted(format!(
                    "engine queue full: {} steps already admitted (server.engine_workers + server.engine_queue_depth)",
                    self.admitted_max
                ))
            })
    }

    /// Steps admitted now.
    pub fn admitted(&self) -> usize {
        self.admitted_max - self.admission.available_permits()
    }

    /// Runs `f` on a blocking thread once a worker is free. Returns how long it waited for
    /// the worker and its result; a panic in `f` becomes an internal error.
    pub async fn run<T, F>(&self, f: F) -> Result<(Duration, T), ServerError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let waited = tokio::time::Instant::now();
        let permit = self
            .workers
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ServerError::Internal("engine pool closed".into()))?;
        let wait = waited.elapsed();
        metrics::gauge!("fare_engine_jobs_running").increment(1.0);
        let out = tokio::task::spawn_blocking(move || {
            let out = f();
            drop(permit);
            out
        })
        .await;
        metrics::gauge!("fare_engine_jobs_running").decrement(1.0);
        match out {
            Ok(v) => Ok((wait, v)),
            Err(e) if e.is_panic() => Err(ServerError::Internal(format!(
                "an engine job panicked: {}",
                panic_message(e.into_panic())
            ))),
            Err(e) => Err(ServerError::Internal(format!("engine job cancelled: {e}"))),
        }
    }
}

pub(crate) fn panic_message(p: Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[tokio::test]
    async fn admission_is_bounded() {
        let pool = EnginePool::new(1, 1);
        let a = pool.admit().unwrap();
        let b = pool.admit().unwrap();
        assert_eq!(pool.admitted(), 2);
        let e = pool.admit().unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        drop(a);
        assert!(pool.admit().is_ok());
        drop(b);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn at_most_workers_jobs_run_at_once() {
        let pool = Arc::new(EnginePool::new(2, 8));
        let running = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let mut jobs = Vec::new();
        for _ in 0..6 {
            let (pool, running, peak) = (pool.clone(), running.clone(), peak.clone());
            jobs.push(tokio::spawn(async move {
                pool.run(move || {
                    let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                    peak.fetch_max(now, Ordering::SeqCst);
                    std::thread::sleep(Duration::from_millis(20));
                    running.fetch_sub(1, Ordering::SeqCst);
                })
                .await
                .unwrap();
            }));
        }
        for j in jobs {
            j.await.unwrap();
        }
        assert!(peak.load(Ordering::SeqCst) <= 2);
    }

    #[tokio::test]
    async fn a_panicking_job_is_an_internal_error() {
        let pool = EnginePool::new(1, 0);
        let e = pool.run(|| -> u32 { panic!("boom") }).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
        assert!(e.to_string().contains("boom"));
        // The worker slot was released.
        assert_eq!(pool.run(|| 5).await.unwrap().1, 5);
    }
}
