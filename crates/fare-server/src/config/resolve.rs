//! The configuration resolved into each subsystem's own config type, every error naming
//! its key: fare-wam's run config, fare-encoders' camera layout, fare-progress's config.

use std::time::Duration;

use fare_encoders::observation::{CameraLayout, CanvasInput, WAN22_SPATIAL_FACTOR};
use fare_progress::{BackendConfig, GoalConfig, OpenAiConfig, ProgressConfig};
use fare_wam::RunConfig;

use super::{invalid, Config, ConfigError, ProgressBackend, ProgressSection, RunSettings};

/// fare-wam's run config from `[model.run]`: every key but `text_len` (the text encoder's)
/// is handed over, so a key fare-wam does not know is named in the error.
pub fn run_config(run: &RunSettings) -> Result<RunConfig, ConfigError> {
    let mut table = toml::Table::try_from(run)
        .map_err(|e| invalid("model.run", format!("cannot convert: {e}")))?;
    table.remove("text_len");
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| invalid("model.run", e.message()))
}

/// The encoder's camera layout for `[cameras]` on the model's latent canvas
/// ([`CameraLayout::for_canvas`]), its errors named by config key.
pub fn camera_layout(cfg: &Config) -> Result<CameraLayout, ConfigError> {
    let names = cfg.cameras.views.iter().map(|v| v.name.clone()).collect();
    CameraLayout::for_canvas(
        &cfg.cameras.layout,
        names,
        cfg.model.run.lat_h as usize,
        cfg.model.run.lat_w as usize,
        WAN22_SPATIAL_FACTOR,
    )
    .map_err(|e| {
        let key = match e.input {
            CanvasInput::Kind => "cameras.layout",
            CanvasInput::Cameras => "cameras.views",
            CanvasInput::LatH => "model.run.lat_h",
            CanvasInput::LatW => "model.run.lat_w",
        };
        invalid(key, e.message)
    })
}

fn backend_config(
    kind: ProgressBackend,
    section: &ProgressSection,
) -> Result<BackendConfig, ConfigError> {
    Ok(match kind {
        ProgressBackend::Openai => {
            let mut t = section.openai.extra.clone();
            t.insert("base_url".into(), section.openai.base_url.clone().into());
            t.insert("model".into(), section.openai.model.clone().into());
            let c: OpenAiConfig = toml::Value::Table(t)
                .try_into()
                .map_err(|e: toml::de::Error| invalid("progress.openai", e.message()))?;
            BackendConfig::Openai(c)
        }
        ProgressBackend::Goal => {
            let c: GoalConfig = toml::Value::Table(section.goal.clone())
                .try_into()
                .map_err(|e: toml::de::Error| invalid("progress.goal", e.message()))?;
            BackendConfig::Goal(c)
        }
        ProgressBackend::Client => BackendConfig::Client {},
        ProgressBackend::None => BackendConfig::None {},
    })
}

/// fare-progress's config for `[progress]`. The errors name the key.
pub fn progress_config(section: &ProgressSection) -> Result<ProgressConfig, ConfigError> {
    let cfg = ProgressConfig {
        executed: backend_config(section.executed, section)?,
        imagined: backend_config(section.imagined, section)?,
    };
    cfg.validate("progress").map_err(|e| match e {
        fare_progress::ConfigError::Invalid { field, reason } => ConfigError::Invalid {
            // fare-progress names the role (`progress.executed.timeout_ms`); our file keeps
            // the settings per backend (`progress.openai.timeout_ms`).
            key: rename_role_key(&field, section),
            message: reason,
        },
        other => invalid("progress", other.to_string()),
    })?;
    Ok(cfg)
}

/// Checks that every `openai` role's per-request timeout, retries and backoff fit inside the
/// server's progress deadline (`server.progress_timeout_ms`), so the client's own timeout, not
/// the server's cancellation, ends a hung request and the circuit breaker counts it. The
/// arithmetic is fare-progress's ([`OpenAiConfig::worst_case_latency`]).
pub fn check_deadline_fit(section: &ProgressSection, deadline_ms: u64) -> Result<(), ConfigError> {
    progress_config(section)?
        .check_deadline("progress", Duration::from_millis(deadline_ms))
        .map_err(|e| match e {
            fare_progress::ConfigError::Invalid { field, reason } => ConfigError::Invalid {
                key: rename_role_key(&field, section),
                message: format!(
                    "{reason} (the deadline is server.progress_timeout_ms = {deadline_ms}; \
                     backoff_max_ms bounds the backoff)"
                ),
            },
            other => invalid("progress", other.to_string()),
        })
}

fn rename_role_key(field: &str, section: &ProgressSection) -> String {
    for (role, kind) in [
        ("progress.executed.", section.executed),
        ("progress.imagined.", section.imagined),
    ] {
        if let Some(rest) = field.strip_prefix(role) {
            return format!("progress.{}.{rest}", kind.as_str());
        }
    }
    field.to_owned()
}
