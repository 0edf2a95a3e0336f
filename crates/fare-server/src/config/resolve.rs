//! The configuration resolved into each subsystem's own config type, every error naming
//! its key: the model's run config and camera layout (through fare-episode), fare-progress's
//! config.

use std::time::Duration;

use fare_episode::{canvas_layout, CameraLayout, CanvasInput, RunConfig, WamError};
use fare_progress::{BackendConfig, ProgressConfig};

use super::{invalid, Config, ConfigError, ProgressSection};
use fare_progress::BackendKind;

/// `[model.run]`'s own checks ([`RunConfig::validate_fields`]), the error under
/// `model.run.<field>`. The checks against the model's sizes run when it loads.
pub fn check_run(run: &RunConfig) -> Result<(), ConfigError> {
    run.validate_fields("model.run").map_err(|e| match e {
        WamError::Config { field, message, .. } => invalid(&format!("model.run.{field}"), message),
        e => invalid("model.run", e.to_string()),
    })
}

/// The encoder's camera layout for `[cameras]` on the model's latent canvas
/// ([`fare_episode::canvas_layout`]), its errors named by config key.
pub fn camera_layout(cfg: &Config) -> Result<CameraLayout, ConfigError> {
    let names = cfg.cameras.views.iter().map(|v| v.name.clone()).collect();
    canvas_layout(&cfg.cameras.layout, names, &cfg.model.run).map_err(|e| {
        let key = match e.input {
            CanvasInput::Kind => "cameras.layout",
            CanvasInput::Cameras => "cameras.views",
            CanvasInput::LatH => "model.run.lat_h",
            CanvasInput::LatW => "model.run.lat_w",
        };
        invalid(key, e.message)
    })
}

fn backend_config(kind: BackendKind, section: &ProgressSection) -> BackendConfig {
    match kind {
        BackendKind::Openai => BackendConfig::Openai(section.openai.clone()),
        BackendKind::Goal => BackendConfig::Goal(section.goal.clone()),
        BackendKind::Client => BackendConfig::Client {},
        BackendKind::None => BackendConfig::None {},
    }
}

/// fare-progress's config for `[progress]`. The errors name the key.
pub fn progress_config(section: &ProgressSection) -> Result<ProgressConfig, ConfigError> {
    let cfg = ProgressConfig {
        executed: backend_config(section.executed, section),
        imagined: backend_config(section.imagined, section),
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
/// arithmetic is fare-progress's ([`fare_progress::OpenAiConfig::worst_case_latency`]).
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
