//! The session manager: creates sessions (within `max_sessions`), routes requests to their
//! actors through bounded queues, closes them, and expires idle ones.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use fare_proto::domain::{Keyframe, ObservationSpec, SessionRequest, StepOutput};
use fare_proto::v1;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;

use crate::activity::ActivitySink;
use crate::config::{Config, FareSettings};
use crate::engine::{ControllerFactory, Engine, ProgressFactory, SessionSpec};
use crate::error::{short_id, EngineError, ServerError};
use crate::pool::EnginePool;
use crate::session::{Command, SessionActor, SessionShared, SessionStatus, StepSettings};
use crate::trace::{SessionHeader, TraceHandle, TraceSink, TraceWriters};

/// Random bytes in a session id (128 bits: unguessable, so ids double as capabilities).
const SESSION_ID_BYTES: usize = 16;

/// Whether the engine can serve.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Readiness {
    /// Warm-up still running.
    WarmingUp,
    /// Serving.
    Ready,
    /// Warm-up failed; the message says why.
    Failed(String),
}

/// Limits and settings the manager applies.
#[derive(Debug, Clone)]
pub struct ManagerSettings {
    /// Most sessions.
    pub max_sessions: usize,
    /// Requests queued per session.
    pub session_queue_depth: usize,
    /// Idle expiry (None: never).
    pub idle_timeout: Option<Duration>,
    /// Speculative Continue.
    pub speculative_continue: bool,
    /// Progress deadline.
    pub progress_timeout: Duration,
    /// Trace queue depth per session.
    pub trace_queue_depth: usize,
    /// FaRe settings sessions start from.
    pub fare: FareSettings,
}

impl ManagerSettings {
    /// From the config file sections.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            max_sessions: cfg.server.max_sessions,
            session_queue_depth: cfg.server.session_queue_depth,
            idle_timeout: (cfg.server.session_idle_timeout_s > 0)
                .then(|| Duration::from_secs(cfg.server.session_idle_timeout_s)),
            speculative_continue: cfg.server.speculative_continue,
            progress_timeout: Duration::from_millis(cfg.server.progress_timeout_ms),
            trace_queue_depth: cfg.trace.queue_depth,
            fare: cfg.fare.clone(),
        }
    }
}

struct Handle {
    tx: mpsc::Sender<Command>,
    shared: Arc<SessionShared>,
}

#[derive(Default)]
struct Table {
    sessions: HashMap<String, Handle>,
    /// Slots reserved by CreateSession calls still opening their session.
    opening: usize,
}

/// A reserved session slot (see [`SessionManager::reserve`]); dropping it unfilled frees it.
pub struct SlotReservation<'a> {
    table: &'a Mutex<Table>,
    filled: bool,
}

impl std::fmt::Debug for SlotReservation<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SlotReservation")
            .field("filled", &self.filled)
            .finish()
    }
}

impl Table {
    /// Drops the sessions whose actor has ended without a Close (it panicked): their slots
    /// are free again and their ids are not found.
    fn prune_dead(&mut self) {
        let before = self.sessions.len();
        self.sessions.retain(|id, h| {
            let alive = !h.tx.is_closed();
            if !alive {
                tracing::warn!(session = %short_id(id), "session actor ended: the session is gone and its slot is free");
            }
            alive
        });
        let gone = before - self.sessions.len();
        if gone > 0 {
            metrics::counter!("fare_sessions_closed_total", "reason" => "failed")
                .increment(gone as u64);
            metrics::gauge!("fare_sessions_active").set(self.sessions.len() as f64);
        }
    }
}

fn lock_table(table: &Mutex<Table>) -> std::sync::MutexGuard<'_, Table> {
    table
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl SlotReservation<'_> {
    /// Turns the reservation into the session `id`, under one lock. Returns the sessions held.
    fn fill(mut self, id: String, handle: Handle) -> usize {
        let mut t = lock_table(self.table);
        t.opening -= 1;
        t.sessions.insert(id, handle);
        self.filled = true;
        let n = t.sessions.len();
        drop(t);
        n
    }
}

impl Drop for SlotReservation<'_> {
    fn drop(&mut self) {
        if !self.filled {
            lock_table(self.table).opening -= 1;
        }
    }
}

/// Owns every session of the server.
pub struct SessionManager<E: Engine> {
    engine: Arc<E>,
    pool: Arc<EnginePool>,
    progress: Arc<dyn ProgressFactory>,
    controllers: Arc<dyn ControllerFactory>,
    trace: Option<Arc<dyn TraceSink>>,
    activity: Option<Arc<dyn ActivitySink>>,
    settings: ManagerSettings,
    table: Mutex<Table>,
    ready: watch::Sender<Readiness>,
    trace_writers: TraceWriters,
}

impl<E: Engine> std::fmt::Debug for SessionManager<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionManager")
            .field("settings", &self.settings)
            .field("sessions", &self.len())
            .finish_non_exhaustive()
    }
}

fn new_session_id() -> String {
    let bytes: [u8; SESSION_ID_BYTES] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl<E: Engine> SessionManager<E> {
    /// A manager over `engine`; sessions run their blocking work on `pool`, estimate
    /// progress through `progress` and decide through a controller from `controllers`.
    pub fn new(
        engine: Arc<E>,
        pool: Arc<EnginePool>,
        progress: Arc<dyn ProgressFactory>,
        controllers: Arc<dyn ControllerFactory>,
        trace: Option<Arc<dyn TraceSink>>,
        settings: ManagerSettings,
    ) -> Self {
        let (ready, _) = watch::channel(Readiness::WarmingUp);
        Self {
            engine,
            pool,
            progress,
            controllers,
            trace,
            activity: None,
            settings,
            table: Mutex::new(Table::default()),
            ready,
            trace_writers: TraceWriters::default(),
        }
    }

    /// The table, without the sessions whose actor has ended (see [`Table::prune_dead`]).
    fn table(&self) -> std::sync::MutexGuard<'_, Table> {
        let mut t = lock_table(&self.table);
        t.prune_dead();
        t
    }

    /// Reports step stages to `sink` (progress displays).
    pub fn with_activity(mut self, sink: Option<Arc<dyn ActivitySink>>) -> Self {
        self.activity = sink;
        self
    }

    /// The engine.
    pub fn engine(&self) -> &Arc<E> {
        &self.engine
    }

    /// The settings.
    pub fn settings(&self) -> &ManagerSettings {
        &self.settings
    }

    /// The progress factory.
    pub fn progress(&self) -> &Arc<dyn ProgressFactory> {
        &self.progress
    }

    /// Marks the engine ready or failed (called after warm-up).
    pub fn set_readiness(&self, r: Readiness) {
        self.ready.send_replace(r);
    }

    /// Current readiness.
    pub fn readiness(&self) -> Readiness {
        self.ready.borrow().clone()
    }

    /// Waits until the readiness is no longer WarmingUp.
    pub async fn wait_ready(&self) -> Readiness {
        let mut rx = self.ready.subscribe();
        let r = rx
            .wait_for(|r| *r != Readiness::WarmingUp)
            .await
            .map(|r| r.clone());
        r.unwrap_or_else(|_| self.readiness())
    }

    fn check_ready(&self) -> Result<(), ServerError> {
        match self.readiness() {
            Readiness::Ready => Ok(()),
            Readiness::WarmingUp => Err(ServerError::Unavailable(
                "the model is still warming up; retry when health says SERVING".into(),
            )),
            Readiness::Failed(why) => Err(ServerError::Unavailable(format!(
                "the model engine is not available: {why}"
            ))),
        }
    }

    /// Sessions held.
    pub fn len(&self) -> usize {
        self.table().sessions.len()
    }

    /// No sessions held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Reserves a session slot (readiness and `server.max_sessions` are checked here, before
    /// any work on the request). The slot counts against the limit until the reservation
    /// becomes a session in [`Self::create_in`] or is dropped: a CreateSession cancelled at
    /// any await point (a client deadline, a dropped connection) frees its slot.
    pub fn reserve(&self) -> Result<SlotReservation<'_>, ServerError> {
        self.check_ready()?;
        let mut t = self.table();
        if t.sessions.len() + t.opening >= self.settings.max_sessions {
            metrics::counter!("fare_rejected_total", "reason" => "max_sessions").increment(1);
            return Err(ServerError::ResourceExhausted(format!(
                "the server holds its maximum of {} sessions (server.max_sessions); close one first",
                self.settings.max_sessions
            )));
        }
        t.opening += 1;
        Ok(SlotReservation {
            table: &self.table,
            filled: false,
        })
    }

    /// Slots reserved by CreateSession calls still opening their session.
    pub fn opening(&self) -> usize {
        self.table().opening
    }

    /// Opens a session: reserves a slot, opens the engine state on the pool, starts its actor.
    pub async fn create(&self, req: SessionRequest) -> Result<Arc<SessionShared>, ServerError> {
        let slot = self.reserve()?;
        self.create_in(slot, req).await
    }

    /// Opens a session in a slot reserved by [`Self::reserve`]: opens the engine state on the
    /// pool and starts its actor. The slot is released on failure and on cancellation.
    pub async fn create_in(
        &self,
        slot: SlotReservation<'_>,
        req: SessionRequest,
    ) -> Result<Arc<SessionShared>, ServerError> {
        let (handle, shared) = self.open(req).await?;
        let active = slot.fill(shared.id().to_owned(), handle);
        metrics::counter!("fare_sessions_created_total").increment(1);
        metrics::gauge!("fare_sessions_active").set(active as f64);
        Ok(shared)
    }

    async fn open(&self, req: SessionRequest) -> Result<(Handle, Arc<SessionShared>), ServerError> {
        let req_any_view_size = req.any_view_size;
        let fare = self
            .settings
            .fare
            .with_overrides(&req.fare, req.fare_enabled);
        // The one range check of the FaRe settings, before anything is built for the session.
        fare.validate("fare").map_err(|e| {
            ServerError::from(fare_proto::domain::FieldError::new(e.field, e.reason))
        })?;
        let spec = SessionSpec {
            id: new_session_id(),
            instruction: req.instruction,
            seed: req.seed,
            goal: req.goal.map(Arc::new),
            fare,
        };
        let progress = self.progress.for_session(&spec)?;
        let controller = self.controllers.for_session(&spec)?;
        let (engine, spec2) = (self.engine.clone(), spec.clone());
        let (_, opened) = self
            .pool
            .run(move || -> Result<_, EngineError> {
                let session = engine.open_session(&spec2)?;
                let stats = engine.cache_stats(&session);
                let next = engine.next_observation(&session);
                Ok((session, stats, next))
            })
            .await?;
        let (session, stats, next) = opened?;
        let trace = match &self.trace {
            None => None,
            Some(sink) => {
                let header = SessionHeader {
                    session_id: spec.id.clone(),
                    instruction: spec.instruction.clone(),
                    seed: spec.seed,
                    cameras: self
                        .engine
                        .info()
                        .cameras
                        .iter()
                        .map(|c| c.name.clone())
                        .collect(),
                    fare: spec.fare.clone(),
                    goal: spec.goal.clone(),
                };
                let sink = sink.clone();
                let opened = tokio::task::spawn_blocking(move || sink.open(&header))
                    .await
                    .map_err(|e| ServerError::Internal(format!("trace open task failed: {e}")))?;
                match opened {
                    Ok(t) => Some(TraceHandle::spawn(
                        t,
                        self.settings.trace_queue_depth,
                        &spec.id,
                        &self.trace_writers,
                    )),
                    Err(e) => {
                        return Err(ServerError::Internal(format!(
                            "cannot open the trace of session {}: {e}",
                            spec.id
                        )))
                    }
                }
            }
        };
        let hypothesis_noise = spec.fare.hypothesis_noise;
        let any_view_size = req_any_view_size;
        let shared = Arc::new(SessionShared::new(
            spec,
            SessionStatus {
                next_chunk_index: 0,
                cache: stats,
                interventions: 0,
                next,
            },
        ));
        let (tx, rx) = mpsc::channel(self.settings.session_queue_depth);
        let actor = SessionActor::<E> {
            engine: self.engine.clone(),
            pool: self.pool.clone(),
            progress,
            session: Some(session),
            controller,
            shared: shared.clone(),
            obs_spec: ObservationSpec {
                any_view_size,
                ..self.engine.info().observation_spec()
            },
            settings: StepSettings {
                speculative_continue: self.settings.speculative_continue,
                progress_timeout: self.settings.progress_timeout,
                hypothesis_noise,
            },
            trace,
            activity: self.activity.clone(),
            prev_current: None,
            last: None,
            tasks: tokio_util::task::TaskTracker::new(),
            admission: None,
        };
        tokio::spawn(actor.run(rx));
        Ok((
            Handle {
                tx,
                shared: shared.clone(),
            },
            shared,
        ))
    }

    /// The shared state of a session.
    pub fn get(&self, id: &str) -> Result<Arc<SessionShared>, ServerError> {
        self.table()
            .sessions
            .get(id)
            .map(|h| h.shared.clone())
            .ok_or_else(|| ServerError::SessionNotFound(id.to_owned()))
    }

    /// Queues one observation on a session and waits for its response.
    /// A full session queue is RESOURCE_EXHAUSTED; nothing is queued then.
    pub async fn step(
        &self,
        id: &str,
        observation: v1::Observation,
        arrived: Instant,
    ) -> Result<StepOutput, ServerError> {
        let (tx, shared) = {
            let t = self.table();
            let h = t
                .sessions
                .get(id)
                .ok_or_else(|| ServerError::SessionNotFound(id.to_owned()))?;
            (h.tx.clone(), h.shared.clone())
        };
        let (reply, rx) = oneshot::channel();
        shared.begin();
        let sent = tx.try_send(Command::Step {
            observation,
            arrived,
            reply,
        });
        if let Err(e) = sent {
            // Not queued: undo the in-flight mark.
            shared.end();
            return Err(match e {
                mpsc::error::TrySendError::Full(_) => {
                    metrics::counter!("fare_rejected_total", "reason" => "session_queue_full")
                        .increment(1);
                    ServerError::ResourceExhausted(format!(
                        "session {} already has {} requests queued (server.session_queue_depth)",
                        short_id(id),
                        self.settings.session_queue_depth
                    ))
                }
                mpsc::error::TrySendError::Closed(_) => ServerError::SessionNotFound(id.to_owned()),
            });
        }
        rx.await
            .map_err(|_| ServerError::SessionNotFound(id.to_owned()))?
    }

    /// Closes a session: it leaves the table at once; requests already queued still finish.
    pub fn close(&self, id: &str, reason: &str) -> Result<Arc<SessionShared>, ServerError> {
        let h = {
            let mut t = self.table();
            let h = t
                .sessions
                .remove(id)
                .ok_or_else(|| ServerError::SessionNotFound(id.to_owned()))?;
            metrics::gauge!("fare_sessions_active").set(t.sessions.len() as f64);
            h
        };
        metrics::counter!("fare_sessions_closed_total", "reason" => reason.to_owned()).increment(1);
        let tx = h.tx.clone();
        let reason = reason.to_owned();
        // The close command waits behind queued steps; do not block the caller on it.
        tokio::spawn(async move {
            let _ = tx.send(Command::Close { reason }).await;
        });
        Ok(h.shared)
    }

    /// On shutdown: closes every session (reason `shutdown`; steps already queued still run)
    /// and waits at most `timeout` until every trace writer has written its last chunk and
    /// its `closed` line. Returns whether they all finished.
    pub async fn shutdown(&self, timeout: Duration) -> bool {
        let ids: Vec<String> = self.table().sessions.keys().cloned().collect();
        for id in &ids {
            let _ = self.close(id, "shutdown");
        }
        let done = self.trace_writers.wait_idle(timeout).await;
        if !done {
            tracing::warn!(
                writers = self.trace_writers.running(),
                "trace writers still running at shutdown: their last records may be lost"
            );
        }
        done
    }

    /// Closes every session idle for at least the idle timeout with nothing in flight.
    /// Returns the ids closed.
    pub fn reap_idle(&self) -> Vec<String> {
        let Some(limit) = self.settings.idle_timeout else {
            return Vec::new();
        };
        let idle: Vec<String> = self
            .table()
            .sessions
            .values()
            .filter(|h| h.shared.in_flight() == 0 && h.shared.idle() >= limit)
            .map(|h| h.shared.id().to_owned())
            .collect();
        for id in &idle {
            if self.close(id, "idle").is_ok() {
                tracing::info!(session = %id, "session closed after idle timeout");
            }
        }
        idle
    }

    /// Runs [`Self::reap_idle`] periodically until the manager is dropped.
    pub fn spawn_reaper(self: &Arc<Self>) -> Option<tokio::task::JoinHandle<()>> {
        let limit = self.settings.idle_timeout?;
        // Check four times per timeout, so a session lives at most 1.25x the limit.
        let every = (limit / 4).max(Duration::from_millis(100));
        let weak = Arc::downgrade(self);
        Some(tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let Some(m) = weak.upgrade() else { break };
                m.reap_idle();
            }
        }))
    }

    /// A goal keyframe's presence, for SessionInfo.
    pub fn has_goal(shared: &SessionShared) -> bool {
        shared
            .spec
            .goal
            .as_ref()
            .is_some_and(|g: &Arc<Keyframe>| !g.views.is_empty())
    }
}

#[cfg(test)]
mod tests {
    use crate::tests::request;

    use super::*;
    use crate::testing::{HeldSink, ScriptedEngine};

    fn manager(max_sessions: usize, sink: Arc<HeldSink>) -> Arc<SessionManager<ScriptedEngine>> {
        crate::tests::scripted_manager(max_sessions, Some(sink as Arc<dyn TraceSink>))
    }

    async fn wait_entered(sink: &HeldSink, n: usize) {
        while sink.entered() < n {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    #[tokio::test]
    async fn a_create_cancelled_mid_open_frees_its_slot() {
        let sink = Arc::new(HeldSink::default());
        let _release = sink.release_on_drop();
        let m = manager(3, sink.clone());
        // One session open, then three creates parked inside open() and cancelled there.
        m.create(request(0)).await.unwrap();
        sink.hold(true);
        let mut tasks = Vec::new();
        for seed in 1..=2 {
            let m = m.clone();
            tasks.push(tokio::spawn(async move { m.create(request(seed)).await }));
        }
        wait_entered(&sink, 3).await;
        assert_eq!(m.opening(), 2);
        // Full now: the two reserved slots count.
        let e = m.create(request(9)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        for t in &tasks {
            t.abort();
        }
        for t in tasks {
            assert!(t.await.unwrap_err().is_cancelled());
        }
        assert_eq!(m.opening(), 0);
        assert_eq!(m.len(), 1);
        // Every slot is usable again, and the limit still holds.
        sink.hold(false);
        m.create(request(3)).await.unwrap();
        m.create(request(4)).await.unwrap();
        assert_eq!(m.len(), 3);
        let e = m.create(request(5)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert_eq!(m.opening(), 0);
    }

    #[tokio::test]
    async fn a_dropped_create_future_frees_its_slot() {
        let sink = Arc::new(HeldSink::default());
        let _release = sink.release_on_drop();
        let m = manager(1, sink.clone());
        sink.hold(true);
        {
            let fut = m.create(request(1));
            tokio::pin!(fut);
            // Poll it until it is parked inside open(), then drop it.
            tokio::select! {
                _ = &mut fut => panic!("open should be held"),
                () = wait_entered(&sink, 1) => {}
            }
            assert_eq!(m.opening(), 1);
        }
        assert_eq!(m.opening(), 0);
        sink.hold(false);
        m.create(request(2)).await.unwrap();
        assert_eq!(m.len(), 1);
    }

    #[tokio::test]
    async fn an_unused_reservation_frees_its_slot() {
        let sink = Arc::new(HeldSink::default());
        let m = manager(1, sink);
        let slot = m.reserve().unwrap();
        assert_eq!(m.opening(), 1);
        assert_eq!(
            m.reserve().unwrap_err().code(),
            tonic::Code::ResourceExhausted
        );
        drop(slot);
        assert_eq!(m.opening(), 0);
        m.create(request(1)).await.unwrap();
        assert_eq!(m.opening(), 0);
    }
}
