//! The session actor: one task per session that owns its state and runs the step loop.
//!
//! Requests reach the actor through a bounded queue (`server.session_queue_depth`); it
//! handles them one at a time, in order. The actor, not the gRPC stream, owns the session,
//! so the session outlives a dropped stream and a new stream can resume it.
//!
//! `retry` answers an observation sent again after a lost response.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use fare_proto::convert::observation_from_proto;
use fare_proto::domain::{
    HypothesisKind, Keyframe, Observation, ObservationKind, ObservationSpec, StepDecision,
    StepOutput, Timing,
};
use fare_proto::v1;
use futures_util::FutureExt;
use tokio::sync::{mpsc, oneshot};
use tokio::time::Instant;
use tokio_util::task::TaskTracker;
use tracing::Instrument;

use crate::activity::{Activity, ActivitySink, StepStage};
use crate::config::HypothesisNoise;
use crate::engine::{
    CacheStats, CandidateSummary, Controller, Engine, ExecutedQuery, HypothesisOutcome,
    ImaginedQuery, ImaginedViews, NextObservation, NoiseKey, Plan, ProgressEstimate,
    ProgressSource, Revision, SessionSpec, StepInput,
};
use crate::error::{EngineError, ServerError};
use crate::pool::{panic_message, Admission, EnginePool};
use crate::trace::{ChunkTrace, TraceHandle, TraceMsg};

mod retry;

pub use retry::observation_digest;
use retry::replay_last;
pub(crate) use retry::LastResponse;

/// Where a session stands (readable without asking the actor).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SessionStatus {
    /// Chunk index of the next response.
    pub next_chunk_index: u64,
    /// Committed cache.
    pub cache: CacheStats,
    /// Recoveries committed.
    pub interventions: u32,
    /// What the next observation must carry.
    pub next: NextObservation,
}

/// The part of a session shared between its actor, the manager and the gRPC handlers.
#[derive(Debug)]
pub struct SessionShared {
    /// What the session was opened with.
    pub spec: SessionSpec,
    status: Mutex<SessionStatus>,
    last_active: Mutex<Instant>,
    in_flight: AtomicUsize,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A poisoned lock only means a panic elsewhere while holding plain data; the data
    // (counters, an instant) is still consistent.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl SessionShared {
    pub(crate) fn new(spec: SessionSpec, status: SessionStatus) -> Self {
        Self {
            spec,
            status: Mutex::new(status),
            last_active: Mutex::new(Instant::now()),
            in_flight: AtomicUsize::new(0),
        }
    }

    /// Session id.
    pub fn id(&self) -> &str {
        &self.spec.id
    }

    /// Current status.
    pub fn status(&self) -> SessionStatus {
        *lock(&self.status)
    }

    /// Time since the last request started or finished.
    pub fn idle(&self) -> Duration {
        lock(&self.last_active).elapsed()
    }

    /// Requests queued or running.
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::SeqCst)
    }

    pub(crate) fn touch(&self) {
        *lock(&self.last_active) = Instant::now();
    }

    pub(crate) fn begin(&self) {
        self.in_flight.fetch_add(1, Ordering::SeqCst);
        self.touch();
    }

    pub(crate) fn end(&self) {
        self.in_flight.fetch_sub(1, Ordering::SeqCst);
        self.touch();
    }
}

/// A request to the actor.
#[derive(Debug)]
pub(crate) enum Command {
    Step {
        observation: v1::Observation,
        arrived: Instant,
        reply: oneshot::Sender<Result<StepOutput, ServerError>>,
    },
    Close {
        reason: String,
    },
}

/// Step-loop settings from `[server]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StepSettings {
    pub speculative_continue: bool,
    pub progress_timeout: Duration,
    /// The session's `fare.hypothesis_noise`.
    pub hypothesis_noise: HypothesisNoise,
}

/// One session's actor.
pub(crate) struct SessionActor<E: Engine> {
    pub engine: Arc<E>,
    pub pool: Arc<EnginePool>,
    pub progress: Arc<dyn ProgressSource>,
    /// The committed engine state. It moves into each pool job by value and comes back with
    /// the job's result; `None` only after a job panicked holding it (the state is lost, and
    /// every later step says so).
    pub session: Option<E::Session>,
    pub controller: Box<dyn Controller>,
    pub shared: Arc<SessionShared>,
    pub obs_spec: ObservationSpec,
    pub settings: StepSettings,
    pub trace: Option<TraceHandle>,
    /// Progress displays.
    pub activity: Option<Arc<dyn ActivitySink>>,
    /// o_t of the previous step (the "before" of the next p_t).
    pub prev_current: Option<Arc<Keyframe>>,
    /// The response of the chunk last committed, with the digest of the observation that
    /// produced it: a retry of that observation gets it again (see [`Self::replay`]).
    pub last: Option<LastResponse>,
    /// The generations the running step spawned. A step that does not use one (a
    /// speculative Continue the plan did not need, the other hypotheses after one failed)
    /// still waits for it, after its reply, before its admission is released: no engine
    /// work outlives the step that started it.
    pub tasks: TaskTracker,
    /// The running step's admission (`server.engine_queue_depth`), held until its
    /// generations are done.
    pub admission: Option<Admission>,
}

type GenResult<C> = Result<(C, Option<ImaginedViews>), ServerError>;

/// Where a step's time went (for [`Timing`]).
#[derive(Debug, Clone, Copy, Default)]
struct StepTimes {
    /// Waiting: in the session's queue before the step, and for an engine-pool worker.
    queue: Duration,
    /// Decode plus the ingest job, without the wait for a worker.
    encode: Duration,
    /// Waiting for the progress estimates (p_t, then p^).
    progress: Duration,
}

impl StepTimes {
    /// The step's timing, the model's share being what the rest leaves of `total`.
    fn timing(&self, total: Duration) -> Timing {
        let model = total.saturating_sub(self.queue + self.encode + self.progress);
        Timing {
            encode_ms: ms(self.encode),
            model_ms: ms(model),
            progress_ms: ms(self.progress),
            queue_ms: ms(self.queue),
            total_ms: ms(total),
        }
    }
}

/// The noise keys of one step's hypotheses (`fare.hypothesis_noise`).
#[derive(Debug, Clone, Copy)]
struct NoiseKeys {
    policy: HypothesisNoise,
    chunk_index: u64,
}

impl NoiseKeys {
    fn of(self, r: Revision) -> NoiseKey {
        NoiseKey::new(self.policy, self.chunk_index, HypothesisKind::from(r))
    }
}

/// What the verification of one step works on.
struct Verification<'a, B> {
    chunk_index: u64,
    branch: &'a Arc<B>,
    current: &'a Arc<Keyframe>,
    noise: NoiseKeys,
}

/// The trigger and recovery counters of a committed decision.
fn count_recovery(decision: &StepDecision) {
    if decision.triggered() {
        metrics::counter!("fare_triggers_total").increment(1);
        let choice = HypothesisKind::from(decision.choice());
        if choice != HypothesisKind::Continue {
            metrics::counter!("fare_recoveries_total", "choice" => choice.as_str()).increment(1);
        }
    }
}

/// A generated chunk with a NaN or an infinity is never sent or committed: the step fails
/// (INTERNAL) and the session stays as it was.
fn check_finite(summary: &CandidateSummary, noise: NoiseKey) -> Result<(), EngineError> {
    let a = &summary.actions;
    match a.data.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(EngineError::Internal(format!(
            "the model generated a non-finite action ({} at step {}, channel {}) for the {} \
             hypothesis of chunk {}; nothing was committed",
            a.data[i],
            i / a.channels.max(1),
            i % a.channels.max(1),
            noise.hypothesis,
            noise.chunk_index
        ))),
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl<E: Engine> SessionActor<E> {
    /// Serves commands until Close or until every sender is gone.
    pub(crate) async fn run(mut self, mut rx: mpsc::Receiver<Command>) {
        let mut close_reason = "dropped".to_owned();
        while let Some(cmd) = rx.recv().await {
            match cmd {
                Command::Step {
                    observation,
                    arrived,
                    reply,
                } => {
                    let chunk = self.shared.status().next_chunk_index;
                    let span = tracing::info_span!("step", session = %self.shared.id(), chunk);
                    // A panic in the actor's own code (not in an engine job, which the pool
                    // catches) leaves the session's state in doubt: the step fails, the
                    // session closes and its slot is freed; the server goes on serving.
                    let step = AssertUnwindSafe(self.step(observation, arrived).instrument(span));
                    let (result, panicked) = match step.catch_unwind().await {
                        Ok(r) => (r, false),
                        Err(p) => {
                            // Closed before the reply goes out: whoever gets it finds the
                            // session gone, and its slot free.
                            rx.close();
                            let why = panic_message(p);
                            tracing::error!(session = %self.shared.id(), chunk, panic = %why, "a step panicked in the session's actor: the session is closed");
                            metrics::counter!("fare_session_panics_total").increment(1);
                            let e = ServerError::Internal(format!(
                                "the step panicked ({why}); the session is closed"
                            ));
                            (Err(e), true)
                        }
                    };
                    if result.is_err() {
                        // Whatever the failed step decided never happened.
                        self.controller.abort();
                    }
                    self.report(|session| Activity::StepDone { session, chunk });
                    self.shared.end();
                    let trace = match result {
                        Ok((out, trace)) => {
                            let outcome = if out.replayed { "replayed" } else { "ok" };
                            metrics::counter!("fare_steps_total", "outcome" => outcome)
                                .increment(1);
                            if !out.replayed {
                                metrics::histogram!("fare_step_duration_seconds")
                                    .record(out.timing.total_ms / 1e3);
                            }
                            // A failed send means the client left; the step stays committed
                            // and GetSession reports it, so a resumed client can see where it is.
                            let _ = reply.send(Ok(out));
                            trace
                        }
                        Err(e) => {
                            metrics::counter!("fare_steps_total", "outcome" => e.label())
                                .increment(1);
                            if e.code() == tonic::Code::Internal {
                                tracing::error!(session = %self.shared.id(), chunk, code = ?e.code(), error = %e, "step failed");
                            } else {
                                tracing::warn!(session = %self.shared.id(), chunk, code = ?e.code(), error = %e, "step failed");
                            }
                            let _ = reply.send(Err(e));
                            None
                        }
                    };
                    self.settle().await;
                    if let (Some(t), Some(rec)) = (&self.trace, trace) {
                        t.send(TraceMsg::Chunk(Box::new(rec))).await;
                    }
                    if panicked {
                        close_reason = "panic".to_owned();
                        break;
                    }
                }
                Command::Close { reason } => {
                    close_reason = reason;
                    break;
                }
            }
        }
        if let Some(t) = &self.trace {
            t.send(TraceMsg::Close(close_reason)).await;
        }
    }

    /// After a step's reply: waits for every generation it spawned, then releases its
    /// admission.
    async fn settle(&mut self) {
        self.tasks.close();
        self.tasks.wait().await;
        self.tasks.reopen();
        self.admission = None;
    }

    fn report(&self, make: impl FnOnce(String) -> Activity) {
        if let Some(a) = &self.activity {
            a.report(make(self.shared.id().to_owned()));
        }
    }

    fn stage(&self, chunk: u64, stage: StepStage) {
        self.report(|session| Activity::Step {
            session,
            chunk,
            stage,
        });
    }

    fn spawn_generate(
        &self,
        branch: &Arc<E::Branch>,
        plan: Revision,
        noise: NoiseKey,
        decode: bool,
    ) -> tokio::task::JoinHandle<GenResult<E::Candidate>> {
        let (engine, pool, branch) = (self.engine.clone(), self.pool.clone(), branch.clone());
        self.tasks.spawn(async move {
            let (_, out) = pool
                .run(move || -> Result<_, EngineError> {
                    let c = engine.generate(&branch, plan, noise)?;
                    check_finite(engine.summary(&c), noise)?;
                    let views = if decode {
                        Some(engine.imagined_views(&c)?)
                    } else {
                        None
                    };
                    Ok((c, views))
                })
                .await?;
            Ok(out?)
        })
    }

    async fn join(h: tokio::task::JoinHandle<GenResult<E::Candidate>>) -> GenResult<E::Candidate> {
        h.await
            .map_err(|e| ServerError::Internal(format!("generation task failed: {e}")))?
    }

    /// For an `expected_chunk_index` that is not the next chunk: the last response when it
    /// names the chunk just committed (see [`replay_last`]), else FAILED_PRECONDITION.
    fn replay_candidate(
        &self,
        expected: u64,
        chunk_index: u64,
    ) -> Result<LastResponse, ServerError> {
        match &self.last {
            Some(l) if l.out.chunk_index == expected && expected + 1 == chunk_index => {
                Ok(l.clone())
            }
            _ => Err(ServerError::FailedPrecondition(format!(
                "observation.expected_chunk_index is {expected} but session {} is at chunk \
                 {chunk_index}",
                self.shared.id()
            ))),
        }
    }

    /// One step, in named stages. Nothing of the session changes unless it returns Ok.
    async fn step(
        &mut self,
        raw: v1::Observation,
        arrived: Instant,
    ) -> Result<(StepOutput, Option<ChunkTrace>), ServerError> {
        let started = Instant::now();
        let mut t = StepTimes {
            queue: started - arrived,
            ..StepTimes::default()
        };
        let status = self.shared.status();
        let chunk_index = status.next_chunk_index;
        let guarded = raw.expected_chunk_index.is_some();
        if let Some(expected) = raw.expected_chunk_index {
            if expected != chunk_index {
                // Owned copies: the actor is not Sync, so no `&self` may cross an await.
                let last = self.replay_candidate(expected, chunk_index)?;
                let id = self.shared.id().to_owned();
                return replay_last(raw, last, &id, chunk_index).await;
            }
        }
        // 1-2. Validate and decode; encode and cache construction on a branch.
        let (obs, digest) = self.decode(raw, &status).await?;
        // A retry without `expected_chunk_index`: the observation that produced the chunk
        // just committed, byte for byte (a real next observation always differs: its
        // keyframes are later and its executed actions are that chunk's). Its response
        // again, nothing committed twice.
        if let Some(l) = self
            .last
            .as_ref()
            .filter(|l| !guarded && l.digest == digest)
        {
            tracing::info!(
                session = %self.shared.id(),
                chunk = l.out.chunk_index,
                "observation sent again without expected_chunk_index: the last response replayed"
            );
            let mut out = l.out.clone();
            out.replayed = true;
            return Ok((out, None));
        }
        self.admission = Some(self.pool.admit()?);
        let queued = t.queue;
        let branch = self.ingest(chunk_index, &obs, &mut t).await?;
        // Decode plus the ingest job, without the wait for a worker.
        t.encode = started.elapsed().saturating_sub(t.queue - queued);
        // 3. p_t, with Continue generated speculatively meanwhile.
        let current = Arc::new(obs.current().clone());
        self.stage(chunk_index, StepStage::Progress);
        let noise = NoiseKeys {
            policy: self.settings.hypothesis_noise,
            chunk_index,
        };
        let mut speculative = self.settings.speculative_continue.then(|| {
            self.spawn_generate(
                &branch,
                Revision::Continue,
                noise.of(Revision::Continue),
                false,
            )
        });
        let t_progress = Instant::now();
        let progress = self.executed_progress(chunk_index, &obs, &current).await;
        t.progress = t_progress.elapsed();
        // 4. Decide (nothing is the controller's state before its commit in stage 6).
        let plan = self.controller.decide(&StepInput {
            chunk_index,
            observation: &obs,
            progress: &progress,
            cache_chunks: status.cache.chunks,
        })?;
        // 5. Generate what the plan needs (and verify).
        let hypotheses = match &plan {
            Plan::Verify(p) => p.len(),
            _ => 1,
        };
        self.stage(chunk_index, StepStage::Generate { hypotheses });
        let candidate = match plan {
            Plan::Commit(Revision::Continue) => match speculative.take() {
                Some(h) => Self::join(h).await?.0,
                None => {
                    let h = self.spawn_generate(
                        &branch,
                        Revision::Continue,
                        noise.of(Revision::Continue),
                        false,
                    );
                    Self::join(h).await?.0
                }
            },
            Plan::Commit(p) => {
                let h = self.spawn_generate(&branch, p, noise.of(p), false);
                Self::join(h).await?.0
            }
            Plan::Verify(plans) => {
                let pending = Verification {
                    chunk_index,
                    branch: &branch,
                    current: &current,
                    noise,
                };
                self.verify(pending, plans, speculative.take(), &mut t)
                    .await?
            }
        };
        // 6. Commit: the model, then the controller.
        let summary = self.engine.summary(&candidate);
        let (actions, pinned_steps) = (summary.actions.clone(), summary.pinned_steps);
        let pinned_actions = summary.pinned_actions.clone();
        let (stats, next) = self.commit(chunk_index, branch, candidate, &mut t).await?;
        self.controller.commit()?;
        if chunk_index == 0 {
            // Nothing before this point needs o_0 there: a first step that fails leaves no
            // o_0 behind in the progress source.
            self.progress.start_episode(current.clone());
        }
        self.prev_current = Some(current);
        *lock(&self.shared.status) = SessionStatus {
            next_chunk_index: chunk_index + 1,
            cache: stats,
            interventions: self.controller.interventions(),
            next,
        };
        let decision = self.controller.record();
        count_recovery(&decision);
        // 7. Respond.
        let timing = t.timing(arrived.elapsed());
        let out = StepOutput {
            session_id: self.shared.id().to_owned(),
            chunk_index,
            actions: actions.clone(),
            decision: decision.clone(),
            timing,
            cache_chunks: stats.chunks,
            cache_bytes: stats.bytes,
            pinned_steps,
            pinned_actions,
            next_keyframes: next.keyframes as u32,
            next_action_steps: next.action_steps as u32,
            replayed: false,
        };
        self.last = Some(LastResponse {
            digest,
            out: out.clone(),
        });
        let trace = self.trace.as_ref().map(|_| ChunkTrace {
            chunk_index,
            keyframes: obs.keyframes.clone(),
            executed_actions: obs.executed_actions.clone(),
            robot_state: obs.robot_state.clone(),
            client_progress: obs.client_progress,
            progress,
            decision,
            actions,
            timing,
            cache_chunks: stats.chunks,
            cache_bytes: stats.bytes,
            replay: self.controller.replay_record(),
        });
        Ok((out, trace))
    }

    /// Stage 1: validate and decode (CPU work: a blocking thread, not the engine pool). The
    /// counts are what the previous response asked for (fewer after a pinned chunk).
    async fn decode(
        &mut self,
        raw: v1::Observation,
        status: &SessionStatus,
    ) -> Result<(Arc<Observation>, [u8; 32]), ServerError> {
        let chunk_index = status.next_chunk_index;
        let kind = if chunk_index == 0 {
            ObservationKind::Initial
        } else {
            ObservationKind::ChunkBoundary
        };
        self.stage(chunk_index, StepStage::Decode);
        let mut spec = self.obs_spec.clone();
        spec.keyframes_per_chunk = status.next.keyframes;
        spec.actions_per_chunk = status.next.action_steps;
        let (obs, digest) = tokio::task::spawn_blocking(move || {
            observation_from_proto(&raw, &spec, kind, "observation")
                .map(|o| (o, observation_digest(&raw)))
        })
        .await
        .map_err(|e| ServerError::Internal(format!("decode task failed: {e}")))??;
        Ok((Arc::new(obs), digest))
    }

    /// Stage 2: encode and cache construction on a branch (the session is untouched).
    async fn ingest(
        &mut self,
        chunk_index: u64,
        obs: &Arc<Observation>,
        t: &mut StepTimes,
    ) -> Result<Arc<E::Branch>, ServerError> {
        self.stage(chunk_index, StepStage::Encode);
        let (engine, obs) = (self.engine.clone(), obs.clone());
        let session = self.take_session()?;
        let (wait, (session, branch)) = self
            .pool
            .run(move || {
                // ingest only reads the session, so a panic in it leaves the state intact:
                // the step fails and the session is kept as it was.
                let branch =
                    std::panic::catch_unwind(AssertUnwindSafe(|| engine.ingest(&session, &obs)))
                        .unwrap_or_else(|p| {
                            Err(EngineError::Internal(format!(
                                "an engine job panicked: {}",
                                panic_message(p)
                            )))
                        });
                (session, branch)
            })
            .await?;
        self.session = Some(session);
        t.queue += wait;
        Ok(Arc::new(branch?))
    }

    /// Stage 3: p_t of the chunk just executed, under the server's deadline; every failure is
    /// an invalid estimate with its reason.
    async fn executed_progress(
        &mut self,
        chunk_index: u64,
        obs: &Observation,
        current: &Arc<Keyframe>,
    ) -> ProgressEstimate {
        let Some(before) = &self.prev_current else {
            return ProgressEstimate::invalid(
                self.progress.executed_backend(),
                "first observation: nothing was executed yet",
            );
        };
        let q = ExecutedQuery {
            chunk_index: chunk_index - 1,
            before: before.clone(),
            after: current.clone(),
            client_progress: obs.client_progress,
        };
        let timeout = self.settings.progress_timeout;
        match tokio::time::timeout(timeout, self.progress.executed(q)).await {
            Ok(p) => p,
            Err(_) => ProgressEstimate::invalid(
                self.progress.executed_backend(),
                format!("timed out after {} ms", timeout.as_millis()),
            ),
        }
    }

    /// Stage 5 of a verifying plan: every hypothesis from the same branch, concurrently (the
    /// speculative Continue is reused; it only lacks its decoded frames), their imagined
    /// frames, p^ for each under the server's deadline, and the controller's choice.
    async fn verify(
        &mut self,
        v: Verification<'_, E::Branch>,
        plans: Vec<Revision>,
        mut speculative: Option<tokio::task::JoinHandle<GenResult<E::Candidate>>>,
        t: &mut StepTimes,
    ) -> Result<E::Candidate, ServerError> {
        if plans.is_empty() {
            return Err(
                EngineError::Internal("controller asked to verify no hypothesis".into()).into(),
            );
        }
        let mut jobs = Vec::with_capacity(plans.len());
        for p in &plans {
            let reused = if *p == Revision::Continue {
                speculative.take()
            } else {
                None
            };
            let h =
                reused.unwrap_or_else(|| self.spawn_generate(v.branch, *p, v.noise.of(*p), true));
            jobs.push((*p, h));
        }
        let mut cands = Vec::with_capacity(jobs.len());
        let mut verifying = false;
        for (p, h) in jobs {
            let (c, views) = match Self::join(h).await? {
                (c, Some(v)) => (c, v),
                (c, None) => {
                    if !verifying {
                        verifying = true;
                        self.stage(v.chunk_index, StepStage::Verify);
                    }
                    let engine = self.engine.clone();
                    let (_, (c, views)) = self
                        .pool
                        .run(move || {
                            let views = engine.imagined_views(&c);
                            (c, views)
                        })
                        .await?;
                    (c, views?)
                }
            };
            cands.push((p, c, views));
        }
        let queries = cands
            .iter()
            .map(|(p, _, views)| ImaginedQuery {
                hypothesis: HypothesisKind::from(*p),
                current: v.current.clone(),
                imagined: Arc::new(views.horizon.clone()),
            })
            .collect::<Vec<_>>();
        let n = queries.len();
        let t_imagined = Instant::now();
        let timeout = self.settings.progress_timeout;
        let mut predicted = tokio::time::timeout(timeout, self.progress.imagined(queries))
            .await
            .unwrap_or_default();
        t.progress += t_imagined.elapsed();
        if predicted.len() != n {
            let reason = if predicted.is_empty() {
                format!("timed out after {} ms", timeout.as_millis())
            } else {
                format!(
                    "backend answered {} estimates for {n} hypotheses",
                    predicted.len()
                )
            };
            predicted =
                vec![ProgressEstimate::invalid(self.progress.imagined_backend(), reason); n];
        }
        let outcomes = cands
            .iter()
            .zip(&predicted)
            .map(|((_, c, views), p)| HypothesisOutcome {
                summary: self.engine.summary(c),
                imagined: views,
                predicted_progress: p,
            })
            .collect::<Vec<_>>();
        let idx = self.controller.choose(v.current, &outcomes)?;
        if idx >= cands.len() {
            return Err(EngineError::Internal(format!(
                "controller chose hypothesis {idx} of {}",
                cands.len()
            ))
            .into());
        }
        Ok(cands.swap_remove(idx).1)
    }

    /// Stage 6 (the model's part): the branch and the chosen candidate become the session's.
    async fn commit(
        &mut self,
        chunk_index: u64,
        branch: Arc<E::Branch>,
        candidate: E::Candidate,
        t: &mut StepTimes,
    ) -> Result<(CacheStats, NextObservation), ServerError> {
        self.stage(chunk_index, StepStage::Commit);
        let engine = self.engine.clone();
        let mut session = self.take_session()?;
        let (wait, (session, out)) = self
            .pool
            .run(move || {
                let out = engine
                    .commit(&mut session, branch, candidate)
                    .map(|stats| (stats, engine.next_observation(&session)));
                (session, out)
            })
            .await?;
        self.session = Some(session);
        t.queue += wait;
        Ok(out?)
    }

    /// The committed engine state, to move into a pool job (which hands it back). Fails
    /// only after a job panicked with it: the state is gone, and the session can only be
    /// closed.
    fn take_session(&mut self) -> Result<E::Session, ServerError> {
        self.session.take().ok_or_else(|| {
            ServerError::Internal(
                "the session's engine state was lost when an engine job panicked; close this \
                 session and open a new one"
                    .into(),
            )
        })
    }
}
