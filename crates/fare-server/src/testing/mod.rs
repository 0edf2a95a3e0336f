//! **Test doubles** of the engine boundary, for exercising the server (session manager,
//! actors, streams, validation, traces) before the model crates exist. Nothing here is a
//! model or the FaRe controller, and nothing here is used by the `fare` binary:
//!
//! - [`ScriptedEngine`]: "generates" deterministic pseudo-random actions from the seed, the
//!   noise key, the observation's mean pixel and the kept history, and keeps a fake cache as
//!   a list of chunk records so tests can check cache lengths, snapshot isolation and commit
//!   atomicity. It logs every call, can hold its warm-up until released, and can fail a
//!   chosen generation.
//! - [`ScriptedController`]: a tiny rule (NOT FaRe): after `stall_steps` consecutive valid
//!   p_t <= `epsilon`, verify every configured hypothesis; choose by
//!   p^ - (mean |first imagined - o_t|) / 255.
//! - [`HeldSink`]: a trace sink whose `open` blocks while held, to park a CreateSession
//!   inside the session's opening (after its slot is reserved).
//! - [`ScriptedProgress`]: executed p_t = the client's value (like the `client` backend);
//!   imagined p^ from a fixed table per hypothesis; can hold executed answers until released.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use fare_proto::domain::{ActionChunk, CameraSpec, HypothesisKind, Keyframe, Observation};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::Notify;

use crate::config::ArmLayout;
use crate::engine::{
    BoxFuture, CacheStats, CandidateSummary, Engine, EngineInfo, ExecutedQuery, ImaginedQuery,
    ImaginedViews, ModelDescription, NoiseKey, ProgressEstimate, ProgressFactory, ProgressSource,
    Revision, SessionSpec,
};
use crate::error::EngineError;

mod controller;
pub mod wire;

pub use controller::{ScriptedController, ScriptedControllerFactory};

/// Bytes the fake cache "holds" per chunk segment (only for the reported size).
pub const FAKE_BYTES_PER_CHUNK: u64 = 1000;

/// A small layout for fast tests: two cameras, 4 keyframes per chunk, 8 x 4 actions
/// (one arm: xyz 0..2, gripper 3).
pub fn small_info() -> EngineInfo {
    let arms = vec![ArmLayout {
        name: "left".into(),
        position: [0, 1, 2],
        quaternion: [4, 5, 6, 7],
        gripper: 3,
    }];
    EngineInfo {
        cameras: vec![
            CameraSpec {
                name: "cam_high".into(),
                height: 16,
                width: 20,
            },
            CameraSpec {
                name: "cam_wrist".into(),
                height: 8,
                width: 10,
            },
        ],
        channels: EngineInfo::channels_from_arms(&arms, 8),
        arms,
        frame_chunk_size: 2,
        action_per_frame: 4,
        keyframes_per_chunk: 4,
        temporal_compression: 2,
        model: test_model("test-double:small"),
    }
}

fn test_model(source: &str) -> ModelDescription {
    ModelDescription {
        source: source.into(),
        family: "test double (no model)".into(),
        layers: 0,
        width: 0,
        heads: 0,
        video_steps: 0,
        action_steps: 0,
        guidance: 0.0,
        device: "cpu".into(),
        attn_window: 0,
        text_len: 0,
        kv_bytes_per_chunk: 0,
        latent_height: 0,
        latent_width: 0,
    }
}

/// One chunk in the fake cache.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeSegment {
    /// The chunk it stands for.
    pub chunk_index: u64,
    /// Mean pixel of the observation that closed it.
    pub mean_pixel: f32,
}

/// The double's committed session state.
#[derive(Debug, Clone)]
pub struct FakeSession {
    seed: u64,
    /// Real segments (one per executed chunk) plus the predicted chunk last committed.
    pub segments: Vec<FakeSegment>,
    predicted: Option<FakeSegment>,
}

/// The double's branch: the history with the new observation ingested.
#[derive(Debug, Clone)]
pub struct FakeBranch {
    seed: u64,
    history: Vec<FakeSegment>,
    current: Keyframe,
    mean_pixel: f32,
}

/// The double's candidate.
#[derive(Debug, Clone)]
pub struct FakeCandidate {
    summary: CandidateSummary,
    history: Vec<FakeSegment>,
    predicted: FakeSegment,
    imagined: ImaginedViews,
}

/// See the module docs. Deterministic; logs calls.
pub struct ScriptedEngine {
    info: EngineInfo,
    warm_gate: Mutex<Option<std::sync::mpsc::Receiver<()>>>,
    log: Mutex<Vec<String>>,
    fail_generate: Mutex<Option<(u64, HypothesisKind)>>,
    poison_generate: Mutex<Option<(u64, HypothesisKind)>>,
    panic_at: Mutex<Option<(PanicAt, u64)>>,
    hold_generate: Mutex<Option<(u64, HypothesisKind, std::sync::mpsc::Receiver<()>)>>,
    generated: Notify,
    generations: AtomicU64,
}

/// Where [`ScriptedEngine::panic_once`] panics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PanicAt {
    /// In `Engine::ingest` (which only reads the session).
    Ingest,
    /// In `Engine::commit`, after it began changing the session.
    Commit,
    /// In `Engine::summary`, which the session's actor calls on its own task (not in an
    /// engine job): a panic of the actor itself.
    Summary,
}

impl std::fmt::Debug for ScriptedEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScriptedEngine").finish_non_exhaustive()
    }
}

fn mean_pixel(k: &Keyframe) -> f32 {
    let (sum, n) = k.views.iter().fold((0u64, 0u64), |(s, n), v| {
        (
            s + v.as_raw().iter().map(|&b| u64::from(b)).sum::<u64>(),
            n + v.as_raw().len() as u64,
        )
    });
    if n == 0 {
        0.0
    } else {
        sum as f32 / n as f32
    }
}

fn kind_code(h: HypothesisKind) -> u64 {
    match h {
        HypothesisKind::Continue => 1,
        HypothesisKind::Prefix => 2,
        HypothesisKind::Reset => 3,
    }
}

impl ScriptedEngine {
    /// A double with `info`, warm at once.
    pub fn new(info: EngineInfo) -> Self {
        Self {
            info,
            warm_gate: Mutex::new(None),
            log: Mutex::new(Vec::new()),
            fail_generate: Mutex::new(None),
            poison_generate: Mutex::new(None),
            panic_at: Mutex::new(None),
            hold_generate: Mutex::new(None),
            generated: Notify::new(),
            generations: AtomicU64::new(0),
        }
    }

    /// A double whose warm-up blocks until the returned sender sends (or is dropped).
    pub fn with_warm_gate(info: EngineInfo) -> (Self, std::sync::mpsc::Sender<()>) {
        let (tx, rx) = std::sync::mpsc::channel();
        let e = Self::new(info);
        *e.warm_gate.lock().unwrap() = Some(rx);
        (e, tx)
    }

    /// Makes the generation of `hypothesis` for `chunk_index` fail (once).
    pub fn fail_generate_once(&self, chunk_index: u64, hypothesis: HypothesisKind) {
        *self.fail_generate.lock().unwrap() = Some((chunk_index, hypothesis));
    }

    /// Makes the generation of `hypothesis` for `chunk_index` block (once) until the
    /// returned sender sends or is dropped; its end is logged (`generated 4 reset`).
    pub fn hold_generate_once(
        &self,
        chunk_index: u64,
        hypothesis: HypothesisKind,
    ) -> std::sync::mpsc::Sender<()> {
        let (tx, rx) = std::sync::mpsc::channel();
        *self.hold_generate.lock().unwrap() = Some((chunk_index, hypothesis, rx));
        tx
    }

    /// Makes the engine panic (once) in `stage` of the step that produces `chunk_index`, as
    /// a bug in a model would.
    pub fn panic_once(&self, stage: PanicAt, chunk_index: u64) {
        *self.panic_at.lock().unwrap() = Some((stage, chunk_index));
    }

    fn maybe_panic(&self, stage: PanicAt, chunk_index: u64) {
        let mut p = self.panic_at.lock().unwrap();
        if *p == Some((stage, chunk_index)) {
            *p = None;
            drop(p);
            panic!("scripted panic in {stage:?} of chunk {chunk_index}");
        }
    }

    /// Makes the generation of `hypothesis` for `chunk_index` return a NaN action (once), as
    /// a model whose state overflowed would.
    pub fn poison_generate_once(&self, chunk_index: u64, hypothesis: HypothesisKind) {
        *self.poison_generate.lock().unwrap() = Some((chunk_index, hypothesis));
    }

    /// Every call so far, e.g. `ingest 1`, `generate 1 continue`, `commit 1 prefix`.
    pub fn log(&self) -> Vec<String> {
        self.log.lock().unwrap().clone()
    }

    /// Waits until at least `n` generations have started.
    pub async fn wait_generations(&self, n: u64) {
        loop {
            let notified = self.generated.notified();
            if self.generations.load(Ordering::SeqCst) >= n {
                return;
            }
            notified.await;
        }
    }

    fn push(&self, s: String) {
        self.log.lock().unwrap().push(s);
    }
}

impl Engine for ScriptedEngine {
    type Session = FakeSession;
    type Branch = FakeBranch;
    type Candidate = FakeCandidate;

    // Warm-up first: the script's gate (`warm_gate`) holds the server at NOT_SERVING here.
    fn warm_up(&self) -> Result<(), EngineError> {
        let gate = self.warm_gate.lock().unwrap().take();
        if let Some(rx) = gate {
            let _ = rx.recv();
        }
        self.push("warm_up".into());
        Ok(())
    }

    fn info(&self) -> &EngineInfo {
        &self.info
    }

    fn open_session(&self, spec: &SessionSpec) -> Result<FakeSession, EngineError> {
        self.push(format!("open {}", spec.seed));
        Ok(FakeSession {
            seed: spec.seed,
            segments: Vec::new(),
            predicted: None,
        })
    }

    fn ingest(&self, s: &FakeSession, obs: &Observation) -> Result<FakeBranch, EngineError> {
        self.maybe_panic(
            PanicAt::Ingest,
            s.predicted.as_ref().map_or(0, |p| p.chunk_index + 1),
        );
        let current = obs.current().clone();
        let m = mean_pixel(&current);
        let mut history = s.segments.clone();
        // Cache construction: the predicted chunk becomes real with what was observed.
        if let Some(p) = &s.predicted {
            history.push(FakeSegment {
                chunk_index: p.chunk_index,
                mean_pixel: m,
            });
        }
        self.push(format!("ingest {}", history.len()));
        Ok(FakeBranch {
            seed: s.seed,
            history,
            current,
            mean_pixel: m,
        })
    }

    fn generate(
        &self,
        b: &FakeBranch,
        plan: Revision,
        noise: NoiseKey,
    ) -> Result<FakeCandidate, EngineError> {
        self.push(format!(
            "generate {} {}",
            noise.chunk_index,
            HypothesisKind::from(plan)
        ));
        self.generations.fetch_add(1, Ordering::SeqCst);
        self.generated.notify_waiters();
        let held = {
            let mut h = self.hold_generate.lock().unwrap();
            match h.take() {
                Some((c, k, rx)) if (c, k) == (noise.chunk_index, HypothesisKind::from(plan)) => {
                    Some(rx)
                }
                other => {
                    *h = other;
                    None
                }
            }
        };
        if let Some(rx) = held {
            let _ = rx.recv();
            self.push(format!(
                "generated {} {}",
                noise.chunk_index,
                HypothesisKind::from(plan)
            ));
        }
        {
            let mut f = self.fail_generate.lock().unwrap();
            if *f == Some((noise.chunk_index, HypothesisKind::from(plan))) {
                *f = None;
                return Err(EngineError::Internal(format!(
                    "injected failure generating {} for chunk {}",
                    HypothesisKind::from(plan),
                    noise.chunk_index
                )));
            }
        }
        let kept: Vec<FakeSegment> = match plan {
            Revision::Continue => b.history.clone(),
            Revision::Prefix { anchor } => {
                let keep = anchor + 1;
                if keep > b.history.len() {
                    return Err(EngineError::FailedPrecondition(format!(
                        "prefix anchor {anchor} is beyond the {} chunks of history",
                        b.history.len()
                    )));
                }
                b.history[..keep].to_vec()
            }
            Revision::Reset => Vec::new(),
        };
        let history_sum: f32 = kept.iter().map(|s| s.mean_pixel).sum();
        let mix = b.seed
            ^ noise.chunk_index.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (kind_code(noise.hypothesis) << 56)
            ^ u64::from((b.mean_pixel + history_sum).to_bits());
        let mut rng = ChaCha8Rng::seed_from_u64(mix);
        let steps = self.info.actions_per_chunk();
        let channels = self.info.channels.len();
        let mut data: Vec<f32> = (0..steps * channels)
            .map(|_| rng.random_range(-0.05f32..0.05))
            .collect();
        {
            let mut p = self.poison_generate.lock().unwrap();
            if *p == Some((noise.chunk_index, HypothesisKind::from(plan))) {
                *p = None;
                data[channels + 1] = f32::NAN;
            }
        }
        let shift = (kind_code(HypothesisKind::from(plan)) * 10) as u8;
        let shade = |img: &RgbImage| {
            let mut o = img.clone();
            o.pixels_mut()
                .for_each(|p| p.0 = p.0.map(|v| v.saturating_add(shift)));
            o
        };
        let views: Vec<RgbImage> = b.current.views.iter().map(shade).collect();
        Ok(FakeCandidate {
            summary: CandidateSummary {
                plan,
                actions: ActionChunk {
                    data,
                    steps,
                    channels,
                },
                kept_chunks: kept.len() as u64,
                pinned_steps: 0,
                scored_steps: steps as u32,
                pinned_actions: Vec::new(),
            },
            history: kept,
            predicted: FakeSegment {
                chunk_index: noise.chunk_index,
                mean_pixel: b.mean_pixel,
            },
            imagined: ImaginedViews {
                first: views.clone(),
                horizon: views,
            },
        })
    }

    fn summary<'c>(&self, c: &'c FakeCandidate) -> &'c CandidateSummary {
        self.maybe_panic(PanicAt::Summary, c.predicted.chunk_index);
        &c.summary
    }

    fn imagined_views(&self, c: &FakeCandidate) -> Result<ImaginedViews, EngineError> {
        self.push(format!("decode {}", HypothesisKind::from(c.summary.plan)));
        Ok(c.imagined.clone())
    }

    fn commit(
        &self,
        s: &mut FakeSession,
        _b: Arc<FakeBranch>,
        c: FakeCandidate,
    ) -> Result<CacheStats, EngineError> {
        let chunk = c.predicted.chunk_index;
        s.segments = c.history;
        // Half-way through (history written, predicted chunk not yet), as a commit that
        // fails after it began writing would.
        self.maybe_panic(PanicAt::Commit, chunk);
        self.push(format!(
            "commit {chunk} {}",
            HypothesisKind::from(c.summary.plan)
        ));
        s.predicted = Some(c.predicted);
        Ok(self.cache_stats(s))
    }

    fn cache_stats(&self, s: &FakeSession) -> CacheStats {
        let chunks = s.segments.len() as u64 + u64::from(s.predicted.is_some());
        CacheStats {
            chunks,
            bytes: chunks * FAKE_BYTES_PER_CHUNK,
        }
    }
}

/// See the module docs.
#[derive(Debug)]
pub struct ScriptedProgress {
    imagined: HashMap<HypothesisKind, f32>,
    gate: Option<Arc<tokio::sync::Semaphore>>,
    panic_on: Option<f32>,
}

/// Name the double reports for both roles.
pub const SCRIPTED_BACKEND: &str = "scripted";

impl ProgressSource for ScriptedProgress {
    fn executed_backend(&self) -> &str {
        SCRIPTED_BACKEND
    }
    fn imagined_backend(&self) -> &str {
        SCRIPTED_BACKEND
    }
    fn executed(&self, q: ExecutedQuery) -> BoxFuture<'_, ProgressEstimate> {
        Box::pin(async move {
            if let Some(g) = &self.gate {
                if let Ok(p) = g.acquire().await {
                    p.forget();
                }
            }
            if q.client_progress.is_some() && q.client_progress == self.panic_on {
                panic!("scripted panic in the executed progress estimate");
            }
            match q.client_progress {
                Some(v) => ProgressEstimate::Valid {
                    value: v,
                    backend: SCRIPTED_BACKEND.into(),
                },
                None => ProgressEstimate::invalid(SCRIPTED_BACKEND, "no client progress"),
            }
        })
    }
    fn imagined(&self, qs: Vec<ImaginedQuery>) -> BoxFuture<'_, Vec<ProgressEstimate>> {
        Box::pin(async move {
            qs.iter()
                .map(|q| match self.imagined.get(&q.hypothesis) {
                    Some(v) => ProgressEstimate::Valid {
                        value: *v,
                        backend: SCRIPTED_BACKEND.into(),
                    },
                    None => ProgressEstimate::invalid(SCRIPTED_BACKEND, "no scripted value"),
                })
                .collect()
        })
    }
}

/// Makes [`ScriptedProgress`] per session.
#[derive(Debug, Clone, Default)]
pub struct ScriptedProgressFactory {
    /// p^ per hypothesis.
    pub imagined: HashMap<HypothesisKind, f32>,
    /// When set, each executed estimate waits for one permit.
    pub gate: Option<Arc<tokio::sync::Semaphore>>,
    /// When set, an executed estimate of an observation whose client progress is this value
    /// panics: a panic on the session actor's own task (the actor polls the estimate).
    pub panic_on: Option<f32>,
}

impl ProgressFactory for ScriptedProgressFactory {
    fn backends(&self) -> (String, String) {
        (SCRIPTED_BACKEND.into(), SCRIPTED_BACKEND.into())
    }
    fn for_session(&self, _spec: &SessionSpec) -> Result<Arc<dyn ProgressSource>, EngineError> {
        Ok(Arc::new(ScriptedProgress {
            imagined: self.imagined.clone(),
            gate: self.gate.clone(),
            panic_on: self.panic_on,
        }))
    }
}

/// A trace sink whose `open` blocks while held, so a CreateSession parks inside the
/// session's opening, after its slot is reserved. Its traces discard what they get.
#[derive(Debug, Default)]
pub struct HeldSink {
    held: Mutex<bool>,
    cv: std::sync::Condvar,
    entered: std::sync::atomic::AtomicUsize,
}

struct Discard;

impl crate::trace::SessionTrace for Discard {
    fn append(&mut self, _: &crate::trace::ChunkTrace) -> std::io::Result<()> {
        Ok(())
    }
    fn close(&mut self, _: &str) -> std::io::Result<()> {
        Ok(())
    }
}

impl crate::trace::TraceSink for HeldSink {
    fn open(
        &self,
        _: &crate::trace::SessionHeader,
    ) -> std::io::Result<Box<dyn crate::trace::SessionTrace>> {
        self.entered.fetch_add(1, Ordering::SeqCst);
        let mut held = self.held.lock().unwrap();
        while *held {
            held = self.cv.wait(held).unwrap();
        }
        Ok(Box::new(Discard))
    }
}

impl HeldSink {
    /// Holds (`true`) or releases (`false`) every `open`.
    pub fn hold(&self, on: bool) {
        *self
            .held
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = on;
        self.cv.notify_all();
    }

    /// How many `open` calls have started.
    pub fn entered(&self) -> usize {
        self.entered.load(Ordering::SeqCst)
    }

    /// Releases the sink when the guard drops, so a failing test unwinds instead of
    /// leaving blocking threads parked (the runtime waits for them).
    pub fn release_on_drop(self: &Arc<Self>) -> ReleaseOnDrop {
        ReleaseOnDrop(self.clone())
    }
}

/// See [`HeldSink::release_on_drop`].
#[derive(Debug)]
pub struct ReleaseOnDrop(Arc<HeldSink>);

impl Drop for ReleaseOnDrop {
    fn drop(&mut self) {
        self.0.hold(false);
    }
}
