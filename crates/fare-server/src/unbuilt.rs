//! The engine `fare serve` runs until the model crates are wired in (issue 6, phase 2):
//! it describes the configured cameras, layouts and model source, and refuses all model
//! work with UNAVAILABLE. Its warm-up fails, so health stays NOT_SERVING and CreateSession
//! is UNAVAILABLE: nothing pretends to be a model.

use std::sync::Arc;

use fare_proto::domain::{DecisionRecord, Keyframe, Observation};

use crate::config::Config;
use crate::engine::{
    CacheStats, CandidateSummary, Controller, Engine, EngineInfo, HypothesisOutcome,
    HypothesisPlan, ImaginedViews, ModelDescription, NoiseKey, Plan, SessionSpec, StepInput,
};
use crate::error::EngineError;

/// Why every call fails.
pub const NOT_BUILT: &str =
    "model engine not built yet: fare-wam, fare-encoders and fare-controller are wired in with issue 6 phase 2";

/// Engine info from the config alone (what GetServerInfo reports before an engine exists).
pub fn info_from_config(cfg: &Config) -> EngineInfo {
    let run = &cfg.model.run;
    EngineInfo {
        cameras: cfg.cameras.views.clone(),
        arms: cfg.actions.arms.clone(),
        channels: EngineInfo::channels_from_arms(&cfg.actions.arms, cfg.actions.channels),
        frame_chunk_size: run.frame_chunk_size,
        action_per_frame: run.action_per_frame,
        keyframes_per_chunk: cfg.keyframes_per_chunk() as u32,
        model: ModelDescription {
            source: cfg.model.source_label(),
            family: "lingbot-va (WanTransformer3DModel)".into(),
            layers: 0,
            width: 0,
            heads: 0,
            video_steps: run.video_steps,
            action_steps: run.action_steps,
            guidance: run.guidance,
            device: cfg.model.device.clone(),
        },
    }
}

/// An engine that is not built: info only.
#[derive(Debug, Clone)]
pub struct UnbuiltEngine {
    info: EngineInfo,
}

impl UnbuiltEngine {
    /// From the config.
    pub fn new(cfg: &Config) -> Self {
        Self {
            info: info_from_config(cfg),
        }
    }
}

fn unavailable<T>() -> Result<T, EngineError> {
    Err(EngineError::Unavailable(NOT_BUILT.into()))
}

/// The controller type of [`UnbuiltEngine`]; never constructed.
#[derive(Debug, Clone)]
pub struct UnbuiltController;

impl Controller for UnbuiltController {
    fn decide(&mut self, _input: &StepInput<'_>) -> Result<Plan, EngineError> {
        unavailable()
    }
    fn choose(
        &mut self,
        _c: &Keyframe,
        _o: &[HypothesisOutcome<'_>],
    ) -> Result<usize, EngineError> {
        unavailable()
    }
    fn record(&self) -> DecisionRecord {
        DecisionRecord::continue_only("none", Vec::new())
    }
    fn interventions(&self) -> u32 {
        0
    }
}

impl Engine for UnbuiltEngine {
    type Session = ();
    type Branch = ();
    type Candidate = CandidateSummary;
    type Controller = UnbuiltController;

    fn info(&self) -> &EngineInfo {
        &self.info
    }
    fn warm_up(&self) -> Result<(), EngineError> {
        unavailable()
    }
    fn open_session(&self, _spec: &SessionSpec) -> Result<(), EngineError> {
        unavailable()
    }
    fn controller(&self, _spec: &SessionSpec) -> Result<UnbuiltController, EngineError> {
        unavailable()
    }
    fn ingest(&self, _s: &(), _obs: &Observation) -> Result<(), EngineError> {
        unavailable()
    }
    fn generate(
        &self,
        _b: &(),
        _p: HypothesisPlan,
        _n: NoiseKey,
    ) -> Result<CandidateSummary, EngineError> {
        unavailable()
    }
    fn summary<'c>(&self, c: &'c CandidateSummary) -> &'c CandidateSummary {
        c
    }
    fn imagined_views(&self, _c: &CandidateSummary) -> Result<ImaginedViews, EngineError> {
        unavailable()
    }
    fn commit(
        &self,
        _s: &mut (),
        _b: Arc<()>,
        _c: CandidateSummary,
    ) -> Result<CacheStats, EngineError> {
        unavailable()
    }
    fn cache_stats(&self, _s: &()) -> CacheStats {
        CacheStats::default()
    }
}
