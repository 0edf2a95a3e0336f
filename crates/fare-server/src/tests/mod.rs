//! Unit tests of the session manager and the session actor against the test doubles
//! (`crate::testing`): lifecycle, limits, atomicity, speculation, the recovery path,
//! determinism, idle expiry and traces. None of them depends on wall-clock speed.
//!
//! This file holds the rig they share (a scripted engine behind a session manager) and the
//! requests and observations they send; the tests are grouped by topic in the submodules.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use fare_proto::domain::{FareOverrides, SessionRequest, StepOutput};
use fare_proto::v1;
use tokio::time::Instant;

use crate::config::Config;
use crate::engine::{EngineInfo, ProgressFactory};
use crate::error::ServerError;
use crate::manager::{ManagerSettings, Readiness, SessionManager};
use crate::pool::EnginePool;
use crate::testing::wire::{self, image};
use crate::testing::{
    small_info, ScriptedControllerFactory, ScriptedEngine, ScriptedProgressFactory,
};
use crate::trace::TraceSink;

mod atomicity;
mod lifecycle;
mod progress;
mod recovery;
mod traces;

fn settings() -> ManagerSettings {
    let mut s = ManagerSettings::from_config(&Config::embedded().unwrap());
    s.max_sessions = 4;
    s.session_queue_depth = 2;
    s.idle_timeout = Some(Duration::from_secs(60));
    s
}

struct Rig {
    engine: Arc<ScriptedEngine>,
    manager: Arc<SessionManager<ScriptedEngine>>,
    pool: Arc<EnginePool>,
}

impl Rig {
    /// Opens a session for [`request`]`(seed)`, which must succeed: its id.
    async fn open(&self, seed: u64) -> String {
        self.manager
            .create(request(seed))
            .await
            .unwrap()
            .id()
            .to_owned()
    }

    /// One step of session `id` with `obs`, arriving now.
    async fn step(&self, id: &str, obs: v1::Observation) -> Result<StepOutput, ServerError> {
        self.manager.step(id, obs, Instant::now()).await
    }
}

fn rig_with(
    settings: ManagerSettings,
    progress: ScriptedProgressFactory,
    trace: Option<Arc<dyn TraceSink>>,
) -> Rig {
    rig_with_factory(small_info(), settings, Arc::new(progress), trace)
}

fn rig_with_factory(
    info: EngineInfo,
    settings: ManagerSettings,
    progress: Arc<dyn ProgressFactory>,
    trace: Option<Arc<dyn TraceSink>>,
) -> Rig {
    let engine = Arc::new(ScriptedEngine::new(info));
    let pool = Arc::new(EnginePool::new(2, 8));
    let manager = Arc::new(SessionManager::new(
        engine.clone(),
        pool.clone(),
        progress,
        Arc::new(ScriptedControllerFactory),
        trace,
        settings,
    ));
    manager.set_readiness(Readiness::Ready);
    Rig {
        engine,
        manager,
        pool,
    }
}

fn rig() -> Rig {
    rig_with(settings(), ScriptedProgressFactory::default(), None)
}

/// A ready manager on the scripted engine with the embedded settings but `max_sessions`, and a
/// one-thread pool: the rig of the manager's and the service's own tests.
pub(crate) fn scripted_manager(
    max_sessions: usize,
    trace: Option<Arc<dyn TraceSink>>,
) -> Arc<SessionManager<ScriptedEngine>> {
    let mut s = ManagerSettings::from_config(&Config::embedded().unwrap());
    s.max_sessions = max_sessions;
    let manager = Arc::new(SessionManager::new(
        Arc::new(ScriptedEngine::new(small_info())),
        Arc::new(EnginePool::new(1, 4)),
        Arc::new(ScriptedProgressFactory::default()),
        Arc::new(ScriptedControllerFactory),
        trace,
        s,
    ));
    manager.set_readiness(Readiness::Ready);
    manager
}

/// A plain session request (also the manager's tests').
pub(crate) fn request(seed: u64) -> SessionRequest {
    SessionRequest {
        instruction: "stack the blocks".into(),
        seed,
        goal: None,
        fare: FareOverrides::default(),
        fare_enabled: None,
        any_view_size: false,
    }
}

/// The observation of step `k` (0: the initial frame), with pixel value `v`, as
/// [`wire::observation`] builds it but without an `expected_chunk_index`: these tests also
/// step sessions out of turn.
fn observation(info: &EngineInfo, k: u64, v: u8, progress: Option<f32>) -> v1::Observation {
    v1::Observation {
        expected_chunk_index: None,
        ..wire::observation(info, k, v, progress)
    }
}

/// Observation `k` of [`run_episode`]'s episode.
fn chunk(info: &EngineInfo, k: u64) -> v1::Observation {
    observation(info, k, (k * 7) as u8, Some(0.2))
}

async fn run_episode(r: &Rig, id: &str, chunks: u64) -> Vec<StepOutput> {
    let info = r.engine.info_clone();
    let mut out = Vec::new();
    for k in 0..chunks {
        out.push(r.step(id, chunk(&info, k)).await.unwrap());
    }
    out
}

/// The episode a fresh rig gives for `seed` over `chunks` chunks: what a clean run returns.
async fn clean_episode(seed: u64, chunks: u64) -> Vec<StepOutput> {
    let clean = rig();
    let id = clean.open(seed).await;
    run_episode(&clean, &id, chunks).await
}

/// A rig whose executed progress estimates wait on `gate`, with a session (seed 3) that has
/// stepped its initial frame; returns the rig, the session id and the engine's info.
async fn gated_session(
    settings: ManagerSettings,
    gate: Arc<tokio::sync::Semaphore>,
) -> (Rig, String, EngineInfo) {
    let r = rig_with(
        settings,
        ScriptedProgressFactory {
            imagined: HashMap::new(),
            gate: Some(gate),
            panic_on: None,
        },
        None,
    );
    let id = r.open(3).await;
    let info = r.engine.info_clone();
    r.step(&id, observation(&info, 0, 1, None)).await.unwrap();
    (r, id, info)
}

impl ScriptedEngine {
    fn info_clone(&self) -> EngineInfo {
        crate::engine::Engine::info(self).clone()
    }
}
