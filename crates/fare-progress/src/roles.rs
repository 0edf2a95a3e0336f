//! [`ProgressModels`]: the two roles (executed, imagined), each with its own backend, as the
//! server holds them.

use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;

use crate::backend::HealthReport;
use crate::backend::{estimate_batch, ProgressBackend, ProgressEstimate, Role};
use crate::client::ClientBackend;
use crate::config::{BackendConfig, ProgressConfig};
use crate::error::{ConfigError, ProgressError};
use crate::goal::GoalBackend;
use crate::none::NoneBackend;
use crate::observation::{EpisodeContext, Observation};
use crate::openai::{OpenAiBackend, OpenAiOptions};

/// The backends of both roles. Cheap to clone; share one per server.
#[derive(Debug, Clone)]
pub struct ProgressModels {
    executed: Arc<dyn ProgressBackend>,
    imagined: Arc<dyn ProgressBackend>,
}

/// Health of both roles.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RolesHealth {
    /// The executed role's backend.
    pub executed: HealthReport,
    /// The imagined role's backend.
    pub imagined: HealthReport,
}

/// Build one backend from its config. `path` names the section in errors
/// (`progress.executed`).
pub fn build_backend(
    cfg: &BackendConfig,
    path: &str,
    opts: &OpenAiOptions,
) -> Result<Arc<dyn ProgressBackend>, ConfigError> {
    cfg.validate(path)?;
    Ok(match cfg {
        BackendConfig::Openai(c) => Arc::new(OpenAiBackend::with_options(
            c.clone(),
            OpenAiOptions {
                field_path: opts
                    .openai_section
                    .clone()
                    .unwrap_or_else(|| path.to_owned()),
                ..opts.clone()
            },
        )?),
        BackendConfig::Goal(c) => Arc::new(GoalBackend::new(c.clone())),
        BackendConfig::Client {} => Arc::new(ClientBackend),
        BackendConfig::None {} => Arc::new(NoneBackend),
    })
}

impl ProgressModels {
    /// Build both roles from config; `prefix` is the section's path in the caller's file
    /// (`progress`). When both roles use `openai` with identical settings they share one
    /// backend, hence one connection pool, breaker, concurrency limit and image cache (the
    /// hypotheses' BEFORE images are then byte-identical to the executed AFTER images).
    pub fn from_config(cfg: &ProgressConfig, prefix: &str) -> Result<Self, ConfigError> {
        Self::from_config_with(cfg, prefix, &OpenAiOptions::default())
    }

    /// [`Self::from_config`] with an injected clock / sleeper for the `openai` backends.
    pub fn from_config_with(
        cfg: &ProgressConfig,
        prefix: &str,
        opts: &OpenAiOptions,
    ) -> Result<Self, ConfigError> {
        cfg.validate(prefix)?;
        let executed = build_backend(&cfg.executed, &format!("{prefix}.executed"), opts)?;
        let imagined = match (&cfg.executed, &cfg.imagined) {
            (BackendConfig::Openai(a), BackendConfig::Openai(b)) if a == b => executed.clone(),
            _ => build_backend(&cfg.imagined, &format!("{prefix}.imagined"), opts)?,
        };
        Self::new(executed, imagined)
    }

    /// Assemble from ready backends; rejects a backend that cannot serve its role
    /// (`client` as imagined).
    pub fn new(
        executed: Arc<dyn ProgressBackend>,
        imagined: Arc<dyn ProgressBackend>,
    ) -> Result<Self, ConfigError> {
        if !imagined.kind().supports(Role::Imagined) {
            return Err(ConfigError::ClientCannotServeImagined {
                field: "progress.imagined.kind".into(),
            });
        }
        Ok(ProgressModels { executed, imagined })
    }

    /// The backend of `role`.
    pub fn backend(&self, role: Role) -> &Arc<dyn ProgressBackend> {
        match role {
            Role::Executed => &self.executed,
            Role::Imagined => &self.imagined,
        }
    }

    /// p_t = R(o_t, o_{t+1}, ℓ) for an executed chunk (`before` = o_t, `after` = o_{t+1},
    /// carrying the client's value for the `client` backend).
    pub async fn estimate_executed(
        &self,
        ctx: &EpisodeContext,
        before: &Observation,
        after: &Observation,
    ) -> Result<ProgressEstimate, ProgressError> {
        self.executed.estimate(ctx.hop(before, after)?).await
    }

    /// p̂_q = R(o_t, ô^q_{t,H}, ℓ) for each hypothesis' last imagined frame, concurrently
    /// within `deadline`; one result per entry of `imagined`, in order.
    pub async fn estimate_imagined(
        &self,
        ctx: &EpisodeContext,
        current: &Observation,
        imagined: &[&Observation],
        deadline: Duration,
    ) -> Vec<Result<ProgressEstimate, ProgressError>> {
        let pairs: Vec<(&Observation, &Observation)> =
            imagined.iter().map(|after| (current, *after)).collect();
        estimate_batch(self.imagined.as_ref(), ctx, &pairs, deadline).await
    }

    /// Health of both roles (a shared backend is checked once).
    pub async fn health(&self) -> RolesHealth {
        let executed = self.executed.health().await;
        let imagined = if Arc::ptr_eq(&self.executed, &self.imagined) {
            executed.clone()
        } else {
            self.imagined.health().await
        };
        RolesHealth { executed, imagined }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::BackendKind;
    use crate::config::{GoalConfig, OpenAiConfig};
    use image::RgbImage;

    fn is_send_sync<T: Send + Sync>() {}
    fn is_send<T: Send>(_: &T) {}

    /// The server shares these across tasks and spawns the futures.
    #[test]
    fn thread_safety() {
        is_send_sync::<ProgressModels>();
        is_send_sync::<EpisodeContext>();
        is_send_sync::<Observation>();
        let m = ProgressModels::from_config(&ProgressConfig::default(), "progress").unwrap();
        let o = Observation::new(vec![RgbImage::new(1, 1)]).unwrap();
        let ctx = EpisodeContext::new("t", o.clone(), None).unwrap();
        let imagined = [&o];
        is_send(&m.estimate_executed(&ctx, &o, &o));
        is_send(&m.estimate_imagined(&ctx, &o, &imagined, Duration::from_secs(1)));
    }

    #[test]
    fn default_roles() {
        let m = ProgressModels::from_config(&ProgressConfig::default(), "progress").unwrap();
        assert_eq!(m.backend(Role::Executed).kind(), BackendKind::Client);
        assert_eq!(m.backend(Role::Imagined).kind(), BackendKind::Goal);
    }

    #[test]
    fn client_rejected_for_imagined() {
        let cfg = ProgressConfig {
            executed: BackendConfig::None {},
            imagined: BackendConfig::Client {},
        };
        assert!(matches!(
            ProgressModels::from_config(&cfg, "progress"),
            Err(ConfigError::ClientCannotServeImagined { .. })
        ));
        assert!(ProgressModels::new(Arc::new(NoneBackend), Arc::new(ClientBackend)).is_err());
    }

    #[test]
    fn identical_openai_roles_share_a_backend() {
        let o = BackendConfig::Openai(OpenAiConfig::default());
        let cfg = ProgressConfig {
            executed: o.clone(),
            imagined: o,
        };
        let m = ProgressModels::from_config(&cfg, "progress").unwrap();
        assert!(Arc::ptr_eq(
            m.backend(Role::Executed),
            m.backend(Role::Imagined)
        ));
        let cfg = ProgressConfig {
            executed: BackendConfig::Openai(OpenAiConfig::default()),
            imagined: BackendConfig::Openai(OpenAiConfig {
                max_tokens: 8,
                ..OpenAiConfig::default()
            }),
        };
        let m = ProgressModels::from_config(&cfg, "progress").unwrap();
        assert!(!Arc::ptr_eq(
            m.backend(Role::Executed),
            m.backend(Role::Imagined)
        ));
    }

    #[test]
    fn invalid_values_name_the_role() {
        let cfg = ProgressConfig {
            executed: BackendConfig::Client {},
            imagined: BackendConfig::Goal(GoalConfig {
                width: 0,
                height: 10,
            }),
        };
        let e = ProgressModels::from_config(&cfg, "progress").unwrap_err();
        assert!(
            matches!(e, ConfigError::Invalid { ref field, .. } if field == "progress.imagined.width")
        );
    }

    #[tokio::test]
    async fn imagined_without_goal_is_disabled_not_failed() {
        let m = ProgressModels::from_config(&ProgressConfig::default(), "progress").unwrap();
        let o = Observation::new(vec![RgbImage::new(8, 8)]).unwrap();
        let ctx = EpisodeContext::new("t", o.clone(), None).unwrap();
        let out = m
            .estimate_imagined(&ctx, &o, &[&o, &o], Duration::from_secs(1))
            .await;
        assert_eq!(out.len(), 2);
        for r in out {
            let e = r.unwrap_err();
            assert!(e.is_disabled(), "{e:?}");
        }
        let after = o.clone().with_reported_progress(0.3).unwrap();
        let p = m.estimate_executed(&ctx, &o, &after).await.unwrap();
        assert_eq!(p.value, 0.3);
        let h = m.health().await;
        assert!(h.executed.healthy && h.imagined.healthy);
    }
}
