//! The model engine `fare serve` runs: a thin adapter of [`fare_episode`] (LingBot-VA in
//! candle with the Wan2.2 VAE and umT5) to the server's [`Engine`] boundary. The episode
//! decisions (what a step encodes, which cache each revision generates on, what the robot
//! gets, which frames verification sees) live in fare-episode; this module maps the
//! server's configuration, observations, noise keys and errors onto it.

use std::sync::{Arc, Mutex, OnceLock};

use fare_episode::{
    noise_rng, EpisodeError, EpisodeModel, Executed, KvCache, ModelSpec, Revision, WanConfig,
};
use fare_proto::domain::{ActionChunk, FieldError, HypothesisKind, Keyframe, Observation};
use image::RgbImage;

use crate::activity::{Activity, ActivitySink};
use crate::config::{camera_layout, Config, ConfigError};
use crate::engine::{
    CacheStats, CandidateSummary, Engine, EngineInfo, ImaginedViews, NextObservation, NoiseKey,
    SessionSpec,
};
use crate::error::EngineError;

/// Instruction of the warm-up pass.
const WARM_UP_INSTRUCTION: &str = "warm up";
/// Grey level of the warm-up pass's synthetic first frame.
const WARM_UP_GREY: u8 = 128;

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_owned(),
        message: message.into(),
    }
}

/// Everything the engine needs from the configuration, resolved and checked.
#[derive(Debug, Clone)]
pub struct WamSettings {
    /// What fare-episode loads.
    pub model: ModelSpec,
    /// Run one chunk through the whole pipeline before reporting SERVING.
    pub warm_up_chunk: bool,
}

impl WamSettings {
    /// Resolves `[model]`, `[cameras]` and `[actions]`.
    pub fn from_config(cfg: &Config) -> Result<Self, ConfigError> {
        let channel_names = EngineInfo::channels_from_arms(&cfg.actions.arms, cfg.actions.channels)
            .into_iter()
            .map(|c| c.name)
            .collect();
        Ok(Self {
            model: cfg.model.spec(
                camera_layout(cfg)?,
                channel_names,
                cfg.actions.max_normalized_abs,
            ),
            warm_up_chunk: cfg.model.warm_up_chunk,
        })
    }
}

/// A setting error of fare-episode under `[model]`.
fn model_key(e: EpisodeError) -> ConfigError {
    match e {
        EpisodeError::Setting { field, message } => invalid(&format!("model.{field}"), message),
        e => invalid("model", e.to_string()),
    }
}

impl From<EpisodeError> for EngineError {
    fn from(e: EpisodeError) -> Self {
        match e {
            EpisodeError::Invalid { field, message } => {
                EngineError::Invalid(FieldError::new(field, message))
            }
            EpisodeError::FailedPrecondition(m) => EngineError::FailedPrecondition(m),
            EpisodeError::Unavailable(m) => EngineError::Unavailable(m),
            e @ (EpisodeError::Setting { .. } | EpisodeError::Internal(_)) => {
                EngineError::Internal(e.to_string())
            }
        }
    }
}

/// The `fare serve` engine. See the module docs.
pub struct WamEngine {
    info: EngineInfo,
    settings: WamSettings,
    wan: WanConfig,
    loaded: OnceLock<EpisodeModel>,
    loading: Mutex<()>,
    activity: Option<Arc<dyn ActivitySink>>,
}

impl std::fmt::Debug for WamEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WamEngine")
            .field("weights", &self.settings.model.weights)
            .field("ready", &self.loaded.get().is_some())
            .finish_non_exhaustive()
    }
}

/// A session's committed state: the episode.
pub type WamSession = fare_episode::Episode;
/// One ingested observation.
pub type WamBranch = fare_episode::Branch;

/// One generated hypothesis with the summary the controller sees.
pub struct WamCandidate {
    summary: CandidateSummary,
    inner: fare_episode::Candidate,
}

impl WamCandidate {
    /// The candidate's cache (predicted entries of its chunk included).
    pub fn cache(&self) -> &KvCache {
        self.inner.cache()
    }
}

impl WamEngine {
    /// An engine for `cfg` (nothing loads until [`Engine::warm_up`]). Fails on a config the
    /// model cannot run (names the key), e.g. a run config that does not fit the checkpoint.
    pub fn new(cfg: &Config, activity: Option<Arc<dyn ActivitySink>>) -> Result<Self, ConfigError> {
        let settings = WamSettings::from_config(cfg)?;
        let wan = settings.model.wan_config().map_err(model_key)?;
        let mut info = EngineInfo::from_config(cfg);
        info.model.layers = wan.num_layers as u32;
        info.model.width = wan.dim() as u32;
        info.model.heads = wan.num_attention_heads as u32;
        info.model.kv_bytes_per_chunk = settings
            .model
            .run
            .kv_bytes_per_chunk(&wan, settings.model.dtype)
            as u64;
        Ok(Self {
            info,
            settings,
            wan,
            loaded: OnceLock::new(),
            loading: Mutex::new(()),
            activity,
        })
    }

    /// The resolved settings.
    pub fn settings(&self) -> &WamSettings {
        &self.settings
    }

    /// The transformer config (known before loading).
    pub fn wan_config(&self) -> &WanConfig {
        &self.wan
    }

    /// The loaded model (benchmarks and tools), once warmed up.
    pub fn episode_model(&self) -> Option<&EpisodeModel> {
        self.loaded.get()
    }

    fn stage(&self, stage: String) {
        tracing::info!("{stage}");
        if let Some(a) = &self.activity {
            a.report(Activity::WarmUp { stage });
        }
    }

    fn loaded(&self) -> Result<&EpisodeModel, EngineError> {
        self.loaded.get().ok_or_else(|| {
            EngineError::Unavailable("the model is not loaded yet (warming up)".into())
        })
    }

    /// One chunk through encode, generation and decoding, on a throw-away session.
    fn warm_up_pass(&self) -> Result<(), EngineError> {
        let spec = SessionSpec {
            id: "warm-up".into(),
            instruction: WARM_UP_INSTRUCTION.into(),
            seed: 0,
            goal: None,
            fare: Config::embedded()
                .map_err(|e| EngineError::Internal(e.to_string()))?
                .fare,
        };
        let session = self.open_session(&spec)?;
        let views = self
            .info
            .cameras
            .iter()
            .map(|c| RgbImage::from_pixel(c.width, c.height, image::Rgb([WARM_UP_GREY; 3])))
            .collect();
        let obs = Observation {
            keyframes: Arc::new(vec![Keyframe {
                views,
                capture_time_s: 0.0,
            }]),
            executed_actions: None,
            robot_state: None,
            client_progress: None,
            expected_chunk_index: None,
        };
        let branch = self.ingest(&session, &obs)?;
        let key = NoiseKey {
            chunk_index: 0,
            hypothesis: HypothesisKind::Continue,
        };
        let c = self.generate(&branch, Revision::Continue, key)?;
        self.imagined_views(&c)?;
        Ok(())
    }
}

/// The robot's part of a candidate's chunk, in the wire vocabulary.
fn robot_chunk(c: &fare_episode::Candidate) -> ActionChunk {
    ActionChunk {
        data: c.robot_actions().to_vec(),
        steps: c.robot_steps(),
        channels: c.channels(),
    }
}

impl Engine for WamEngine {
    type Session = WamSession;
    type Branch = WamBranch;
    type Candidate = WamCandidate;

    fn info(&self) -> &EngineInfo {
        &self.info
    }

    fn warm_up(&self) -> Result<(), EngineError> {
        let _guard = self
            .loading
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if self.loaded.get().is_none() {
            let loaded = EpisodeModel::load(&self.settings.model, &|s| self.stage(s));
            let loaded = match loaded {
                Ok(l) => l,
                Err(e) => {
                    if let Some(a) = &self.activity {
                        a.report(Activity::WarmUpDone);
                    }
                    return Err(e.into());
                }
            };
            let _ = self.loaded.set(loaded);
        }
        let result = if self.settings.warm_up_chunk {
            self.stage("warm-up pass: one chunk through encode, generate, decode".into());
            self.warm_up_pass()
        } else {
            Ok(())
        };
        if let Some(a) = &self.activity {
            a.report(Activity::WarmUpDone);
        }
        result
    }

    fn open_session(&self, spec: &SessionSpec) -> Result<WamSession, EngineError> {
        Ok(self.loaded()?.open(
            &spec.instruction,
            spec.seed,
            spec.fare.score_horizon,
            spec.fare.history_capacity as usize,
        )?)
    }

    fn ingest(&self, s: &WamSession, obs: &Observation) -> Result<WamBranch, EngineError> {
        let frames: Vec<Vec<RgbImage>> = obs.keyframes.iter().map(|k| k.views.clone()).collect();
        let executed = obs.executed_actions.as_ref().map(|a| Executed {
            data: &a.data,
            steps: a.steps,
            channels: a.channels,
        });
        Ok(self.loaded()?.ingest(s, &frames, executed)?)
    }

    fn generate(
        &self,
        b: &WamBranch,
        revision: Revision,
        noise: NoiseKey,
    ) -> Result<WamCandidate, EngineError> {
        let mut rng = noise_rng(b.seed(), noise.chunk_index, noise.hypothesis);
        let inner = self.loaded()?.generate(b, revision, &mut rng)?;
        let summary = CandidateSummary {
            plan: inner.revision(),
            actions: robot_chunk(&inner),
            kept_chunks: inner.kept_chunks() as u64,
            pinned_steps: inner.pinned_steps() as u32,
            scored_steps: inner.scored_steps() as u32,
            pinned_actions: inner.pinned_actions().to_vec(),
        };
        Ok(WamCandidate { summary, inner })
    }

    fn summary<'c>(&self, c: &'c WamCandidate) -> &'c CandidateSummary {
        &c.summary
    }

    fn imagined_views(&self, c: &WamCandidate) -> Result<ImaginedViews, EngineError> {
        let i = self.loaded()?.imagined_frames(&c.inner)?;
        Ok(ImaginedViews {
            first: i.first,
            horizon: i.horizon,
        })
    }

    fn commit(
        &self,
        s: &mut WamSession,
        _branch: Arc<WamBranch>,
        c: WamCandidate,
    ) -> Result<CacheStats, EngineError> {
        self.loaded()?.commit(s, c.inner);
        Ok(self.cache_stats(s))
    }

    fn cache_stats(&self, s: &WamSession) -> CacheStats {
        s.cache_stats()
    }

    fn next_observation(&self, s: &WamSession) -> NextObservation {
        match s.last_chunk_pinned() {
            None => NextObservation::INITIAL,
            Some(pinned) => self.info.next_after(pinned),
        }
    }
}

#[cfg(test)]
mod tests;
