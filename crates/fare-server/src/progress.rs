//! The progress estimator `fare serve` runs: fare-progress's backends behind the
//! [`ProgressFactory`] / [`ProgressSource`] boundary, one [`EpisodeContext`] per session.
//!
//! - `[progress]` of fare's TOML names a backend per role (`executed`, `imagined`) and keeps
//!   the backends' settings in `[progress.openai]` and `[progress.goal]`;
//!   [`crate::config::progress_config`] turns that into fare-progress's [`ProgressConfig`] (unknown keys
//!   are rejected and named).
//! - A session's context (instruction, first observation o_0, optional goal) is created
//!   when the actor reports o_0 ([`ProgressSource::start_episode`]); GRM's "reference start"
//!   image and the goal backend's d_0 come from it.
//! - Imagined estimates of all hypotheses go to the backend as one batch with one deadline
//!   (the server's `progress_timeout_ms`).
//! - Every failure is an invalid estimate with its reason, never a failed step; "progress
//!   off" (`none`, or `goal` without a goal observation) says so in the reason.

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use fare_progress::{EpisodeContext, ProgressError, ProgressModels};

use crate::config::{progress_config, Config, ConfigError};
use crate::engine::{
    BoxFuture, ExecutedQuery, ImaginedQuery, ProgressEstimate, ProgressFactory, ProgressSource,
    SessionSpec,
};
use crate::error::EngineError;
use fare_progress::BackendKind;
use fare_proto::domain::{FieldError, Keyframe};

/// Prefix of the reason of an estimate that is invalid because progress is switched off for
/// the role (not a failure).
pub const PROGRESS_OFF: &str = "progress off";

/// The `fare serve` progress factory over fare-progress.
#[derive(Debug, Clone)]
pub struct ModelProgressFactory {
    models: ProgressModels,
    executed: BackendKind,
    imagined: BackendKind,
    deadline: Duration,
}

impl ModelProgressFactory {
    /// From `[progress]` and the server's progress deadline.
    pub fn from_config(cfg: &Config) -> Result<Self, ConfigError> {
        let pc = progress_config(&cfg.progress)?;
        // The server's file keeps one `[progress.openai]` for both roles: errors name it.
        let opts = fare_progress::OpenAiOptions {
            openai_section: Some("progress.openai".into()),
            ..fare_progress::OpenAiOptions::default()
        };
        let models = ProgressModels::from_config_with(&pc, "progress", &opts).map_err(|e| {
            ConfigError::Invalid {
                key: "progress".into(),
                message: format!("cannot build the progress backends: {e}"),
            }
        })?;
        Ok(Self {
            models,
            executed: cfg.progress.executed,
            imagined: cfg.progress.imagined,
            deadline: Duration::from_millis(cfg.server.progress_timeout_ms),
        })
    }

    /// The backends of both roles (health checks, `fare progress-probe`).
    pub fn models(&self) -> &ProgressModels {
        &self.models
    }
}

impl ProgressFactory for ModelProgressFactory {
    fn backends(&self) -> (String, String) {
        (
            self.executed.as_str().to_owned(),
            self.imagined.as_str().to_owned(),
        )
    }

    fn for_session(&self, spec: &SessionSpec) -> Result<Arc<dyn ProgressSource>, EngineError> {
        let goal = spec
            .goal
            .as_ref()
            .map(|g| observation(g))
            .transpose()
            .map_err(|e| EngineError::Invalid(FieldError::new("goal", e.to_string())))?;
        Ok(Arc::new(SessionProgress {
            models: self.models.clone(),
            executed: self.executed.as_str(),
            imagined: self.imagined.as_str(),
            deadline: self.deadline,
            instruction: spec.instruction.clone(),
            goal,
            ctx: OnceLock::new(),
        }))
    }
}

fn observation(k: &Keyframe) -> Result<fare_progress::Observation, ProgressError> {
    fare_progress::Observation::new(k.views.clone())
}

/// One session's estimator.
struct SessionProgress {
    models: ProgressModels,
    executed: &'static str,
    imagined: &'static str,
    deadline: Duration,
    instruction: String,
    goal: Option<fare_progress::Observation>,
    /// Set from o_0; an error (e.g. a goal that does not match o_0's views) makes every
    /// estimate of the session invalid with that reason.
    ctx: OnceLock<Result<EpisodeContext, String>>,
}

fn reason(e: &ProgressError) -> String {
    if e.is_disabled() {
        format!("{PROGRESS_OFF}: {e}")
    } else {
        e.to_string()
    }
}

impl SessionProgress {
    fn context(&self) -> Result<&EpisodeContext, String> {
        match self.ctx.get() {
            None => Err("the episode has not started (no first observation yet)".into()),
            Some(Ok(c)) => Ok(c),
            Some(Err(e)) => Err(e.clone()),
        }
    }
}

impl ProgressSource for SessionProgress {
    fn start_episode(&self, first: Arc<Keyframe>) {
        let made = observation(&first)
            .and_then(|o0| EpisodeContext::new(self.instruction.clone(), o0, self.goal.clone()))
            .map_err(|e| format!("progress context: {e}"));
        if let Err(e) = &made {
            tracing::warn!(error = %e, "progress estimates are invalid for this session");
        }
        // Only the first call counts (the actor calls it once).
        let _ = self.ctx.set(made);
    }

    fn executed_backend(&self) -> &str {
        self.executed
    }

    fn imagined_backend(&self) -> &str {
        self.imagined
    }

    fn executed(&self, q: ExecutedQuery) -> BoxFuture<'_, ProgressEstimate> {
        Box::pin(async move {
            let backend = self.executed;
            let ctx = match self.context() {
                Ok(c) => c,
                Err(e) => return ProgressEstimate::invalid(backend, e),
            };
            let pair = observation(&q.before).and_then(|before| {
                let after = observation(&q.after)?;
                let after = match q.client_progress {
                    Some(p) => after.with_reported_progress(p)?,
                    None => after,
                };
                Ok((before, after))
            });
            let (before, after) = match pair {
                Ok(p) => p,
                Err(e) => return ProgressEstimate::invalid(backend, reason(&e)),
            };
            match self.models.estimate_executed(ctx, &before, &after).await {
                Ok(e) => ProgressEstimate::Valid {
                    value: e.value,
                    backend: backend.to_owned(),
                },
                Err(e) => ProgressEstimate::invalid(backend, reason(&e)),
            }
        })
    }

    fn imagined(&self, queries: Vec<ImaginedQuery>) -> BoxFuture<'_, Vec<ProgressEstimate>> {
        Box::pin(async move {
            let backend = self.imagined;
            let all_invalid =
                |why: String| vec![ProgressEstimate::invalid(backend, why); queries.len()];
            let ctx = match self.context() {
                Ok(c) => c,
                Err(e) => return all_invalid(e),
            };
            let Some(first) = queries.first() else {
                return Vec::new();
            };
            let current = match observation(&first.current) {
                Ok(o) => o,
                Err(e) => return all_invalid(reason(&e)),
            };
            let mut imagined = Vec::with_capacity(queries.len());
            for q in &queries {
                match fare_progress::Observation::new(q.imagined.as_ref().clone()) {
                    Ok(o) => imagined.push(o),
                    Err(e) => return all_invalid(reason(&e)),
                }
            }
            let refs: Vec<&fare_progress::Observation> = imagined.iter().collect();
            self.models
                .estimate_imagined(ctx, &current, &refs, self.deadline)
                .await
                .into_iter()
                .map(|r| match r {
                    Ok(e) => ProgressEstimate::Valid {
                        value: e.value,
                        backend: backend.to_owned(),
                    },
                    Err(e) => ProgressEstimate::invalid(backend, reason(&e)),
                })
                .collect()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ServeArgs;
    use fare_progress::{BackendConfig, GoalConfig};
    use fare_proto::domain::HypothesisKind;
    use image::RgbImage;

    fn kf(v: u8) -> Arc<Keyframe> {
        Arc::new(Keyframe {
            views: vec![
                RgbImage::from_pixel(16, 16, image::Rgb([v, v, v])),
                RgbImage::from_pixel(8, 8, image::Rgb([v, 0, 0])),
            ],
            capture_time_s: 0.0,
        })
    }

    fn spec(goal: Option<Arc<Keyframe>>) -> SessionSpec {
        SessionSpec {
            id: "s".into(),
            instruction: "lift".into(),
            seed: 0,
            goal,
            fare: Config::embedded().unwrap().fare,
        }
    }

    #[test]
    fn embedded_default_maps_to_client_and_goal() {
        let cfg = Config::embedded().unwrap();
        let pc = progress_config(&cfg.progress).unwrap();
        assert_eq!(pc.executed, BackendConfig::Client {});
        assert_eq!(
            pc.imagined,
            BackendConfig::Goal(GoalConfig {
                width: 80,
                height: 64
            })
        );
    }

    #[test]
    fn openai_keys_are_fare_progress_config_and_typos_named() {
        let text = "[progress]\nexecuted = \"openai\"\n[progress.openai]\ntimeout_ms = 1234\n";
        let cfg = Config::from_layers(Some(("f", text)), &ServeArgs::default()).unwrap();
        match progress_config(&cfg.progress).unwrap().executed {
            BackendConfig::Openai(o) => {
                assert_eq!(o.timeout_ms, 1234);
                assert_eq!(o.base_url, "http://127.0.0.1:8000/v1");
            }
            other => panic!("{other:?}"),
        }
        let text = "[progress]\nexecuted = \"openai\"\n[progress.openai]\ntimeuot_ms = 1\n";
        let e = Config::from_layers(Some(("f", text)), &ServeArgs::default()).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("timeuot_ms") && msg.contains("in `progress.openai`"),
            "{msg}"
        );
        let text = "[progress]\nexecuted = \"openai\"\n[progress.openai]\ntimeout_ms = 0\n";
        let e = Config::from_layers(Some(("f", text)), &ServeArgs::default()).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("config key progress.openai.timeout_ms:"),
            "{e}"
        );
        let text = "[progress.goal]\nwidth = 0\n";
        let e = Config::from_layers(Some(("f", text)), &ServeArgs::default()).unwrap_err();
        assert!(
            e.to_string().starts_with("config key progress.goal.width:"),
            "{e}"
        );
    }

    #[test]
    fn the_robotwin_config_builds_openai_for_both_roles_without_connecting() {
        let text = include_str!("../../../config/lingbot-va-robotwin.toml");
        let cfg = Config::from_layers(Some(("robotwin", text)), &ServeArgs::default()).unwrap();
        let f = ModelProgressFactory::from_config(&cfg).unwrap();
        assert_eq!(f.backends(), ("openai".into(), "openai".into()));
        match progress_config(&cfg.progress).unwrap().imagined {
            BackendConfig::Openai(o) => {
                assert_eq!(o.model, "Robo-Dopamine-GRM-2.0-8B-Preview");
                assert_eq!((o.timeout_ms, o.max_tokens), (9000, 16));
                assert!(
                    o.worst_case_latency() <= Duration::from_millis(cfg.server.progress_timeout_ms)
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[tokio::test]
    async fn client_executed_and_goal_imagined_estimates() {
        let f = ModelProgressFactory::from_config(&Config::embedded().unwrap()).unwrap();
        assert_eq!(f.backends(), ("client".into(), "goal".into()));
        // With a goal: the goal backend answers for imagined frames.
        let s = f.for_session(&spec(Some(kf(200)))).unwrap();
        let q = ExecutedQuery {
            chunk_index: 0,
            before: kf(10),
            after: kf(20),
            client_progress: Some(0.25),
        };
        // Before the episode starts there is no context.
        assert!(s.executed(q.clone()).await.value().is_none());
        s.start_episode(kf(10));
        assert_eq!(s.executed(q.clone()).await.value(), Some(0.25));
        let no_client = ExecutedQuery {
            client_progress: None,
            ..q
        };
        assert!(s.executed(no_client).await.value().is_none());
        let im = |v: u8, h| ImaginedQuery {
            hypothesis: h,
            current: kf(10),
            imagined: Arc::new(kf(v).views.clone()),
        };
        let out = s
            .imagined(vec![
                im(10, HypothesisKind::Continue),
                im(200, HypothesisKind::Reset),
            ])
            .await;
        assert_eq!(out.len(), 2);
        let (a, b) = (out[0].value().unwrap(), out[1].value().unwrap());
        assert!(a.abs() < 1e-6, "no change, no progress: {a}");
        assert!(b > 0.9, "the goal itself is full progress: {b}");
        // Without a goal the goal backend is "progress off", not a failure.
        let s = f.for_session(&spec(None)).unwrap();
        s.start_episode(kf(10));
        let out = s.imagined(vec![im(200, HypothesisKind::Reset)]).await;
        match &out[0] {
            ProgressEstimate::Invalid { backend, reason } => {
                assert_eq!(backend, "goal");
                assert!(reason.starts_with(PROGRESS_OFF), "{reason}");
            }
            v => panic!("{v:?}"),
        }
    }
}
