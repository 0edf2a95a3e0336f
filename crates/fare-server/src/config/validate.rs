//! [`Config::validate`]: ranges and consistency, every error naming its key.

use super::*;

impl Config {
    /// Checks ranges and consistency; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.websocket.addr()?;
        if self.websocket.max_message_bytes < 1024 {
            return Err(invalid(
                "websocket.max_message_bytes",
                format!("must be >= 1024, got {}", self.websocket.max_message_bytes),
            ));
        }
        let w = &self.websocket;
        for (key, v) in [
            ("websocket.max_connections", w.max_connections as u64),
            ("websocket.handshake_timeout_s", w.handshake_timeout_s),
            ("websocket.idle_timeout_s", w.idle_timeout_s),
            ("websocket.write_timeout_s", w.write_timeout_s),
        ] {
            if v == 0 {
                return Err(invalid(key, "must be >= 1"));
            }
        }
        if let Some(o) = w.allowed_origins.iter().find(|o| o.trim().is_empty()) {
            return Err(invalid(
                "websocket.allowed_origins",
                format!("{o:?}: an origin must not be empty (\"*\" allows any)"),
            ));
        }
        let s = &self.server;
        if s.max_sessions == 0 {
            return Err(invalid("server.max_sessions", "must be >= 1"));
        }
        if s.session_queue_depth == 0 {
            return Err(invalid("server.session_queue_depth", "must be >= 1"));
        }
        if s.engine_workers == 0 {
            return Err(invalid("server.engine_workers", "must be >= 1"));
        }
        if s.max_message_bytes < 1024 {
            return Err(invalid("server.max_message_bytes", "must be >= 1024"));
        }
        for (key, v) in [
            ("server.max_connections", s.max_connections as u64),
            ("server.handshake_timeout_s", s.handshake_timeout_s),
            (
                "server.max_concurrent_streams",
                u64::from(s.max_concurrent_streams),
            ),
            (
                "server.http2_keepalive_timeout_s",
                s.http2_keepalive_timeout_s,
            ),
        ] {
            if v == 0 {
                return Err(invalid(key, "must be >= 1"));
            }
        }
        if s.progress_timeout_ms == 0 {
            return Err(invalid("server.progress_timeout_ms", "must be >= 1"));
        }
        if self.trace.queue_depth == 0 {
            return Err(invalid("trace.queue_depth", "must be >= 1"));
        }
        if self.trace.max_bytes != 0 && self.trace.max_bytes < MIN_TRACE_BYTES {
            return Err(invalid(
                "trace.max_bytes",
                format!(
                    "must be 0 (no cap) or >= {MIN_TRACE_BYTES}, got {}",
                    self.trace.max_bytes
                ),
            ));
        }
        self.validate_front()?;
        let m = &self.model;
        match m.source {
            ModelSource::Preset if !PRESETS.contains(&m.preset.as_str()) => {
                return Err(invalid(
                    "model.preset",
                    format!("unknown preset {:?}: expected one of {PRESETS:?}", m.preset),
                ))
            }
            ModelSource::Dir if m.dir.as_os_str().is_empty() => {
                return Err(invalid(
                    "model.dir",
                    "must be set when model.source = \"dir\" (or pass --model-dir)",
                ))
            }
            _ => {}
        }
        if !(m.device == "cpu"
            || m.device
                .strip_prefix("cuda:")
                .is_some_and(|n| n.parse::<u32>().is_ok()))
        {
            return Err(invalid(
                "model.device",
                format!("expected \"cpu\" or \"cuda:N\", got {:?}", m.device),
            ));
        }
        let r = &m.run;
        super::check_run(r)?;
        if r.used_action_channel_ids.len() != self.actions.channels {
            return Err(invalid(
                "model.run.used_action_channel_ids",
                format!(
                    "has {} entries but actions.channels is {}",
                    r.used_action_channel_ids.len(),
                    self.actions.channels
                ),
            ));
        }
        let c = &self.cameras;
        if !CAMERA_LAYOUTS.contains(&c.layout.as_str()) {
            return Err(invalid(
                "cameras.layout",
                format!(
                    "unknown layout {:?}: expected one of {CAMERA_LAYOUTS:?}",
                    c.layout
                ),
            ));
        }
        if c.temporal_compression == 0 {
            return Err(invalid("cameras.temporal_compression", "must be >= 1"));
        }
        if c.views.is_empty() {
            return Err(invalid("cameras.views", "needs at least one camera"));
        }
        for (i, v) in c.views.iter().enumerate() {
            if v.name.is_empty() {
                return Err(invalid(
                    &format!("cameras.views[{i}].name"),
                    "must not be empty",
                ));
            }
            if v.height == 0 || v.width == 0 {
                return Err(invalid(
                    &format!("cameras.views[{i}]"),
                    format!("size {}x{} must be positive", v.height, v.width),
                ));
            }
            if c.views[..i].iter().any(|o| o.name == v.name) {
                return Err(invalid(
                    &format!("cameras.views[{i}].name"),
                    format!("duplicate camera {:?}", v.name),
                ));
            }
        }
        let a = &self.actions;
        let mut seen = vec![false; a.channels];
        for (i, arm) in a.arms.iter().enumerate() {
            let chans = arm
                .position
                .iter()
                .chain(&arm.quaternion)
                .chain(std::iter::once(&arm.gripper));
            for &ch in chans {
                let key = format!("actions.arms[{i}]");
                if ch >= a.channels {
                    return Err(invalid(
                        &key,
                        format!("channel {ch} is outside actions.channels = {}", a.channels),
                    ));
                }
                if std::mem::replace(&mut seen[ch], true) {
                    return Err(invalid(&key, format!("channel {ch} is used twice")));
                }
            }
        }
        super::camera_layout(self)?;
        let p = &self.progress;
        if p.imagined == BackendKind::Client {
            return Err(invalid(
                "progress.imagined",
                "`client` cannot judge imagined frames (nobody can report their progress): use openai, goal or none",
            ));
        }
        if (p.executed == BackendKind::Openai || p.imagined == BackendKind::Openai)
            && (p.openai.base_url.is_empty() || p.openai.model.is_empty())
        {
            return Err(invalid(
                "progress.openai",
                "base_url and model must be set when a role uses `openai`",
            ));
        }
        super::progress_config(p)?;
        super::check_deadline_fit(p, s.progress_timeout_ms)?;
        if !(a.max_normalized_abs.is_finite() && a.max_normalized_abs >= 1.0) {
            return Err(invalid(
                "actions.max_normalized_abs",
                format!(
                    "must be finite and >= 1 (the q01..q99 range), got {}",
                    a.max_normalized_abs
                ),
            ));
        }
        self.validate_fare()
    }

    /// `[server.tls]` and `[server.decode]` (the files themselves are read at start-up).
    fn validate_front(&self) -> Result<(), ConfigError> {
        let s = &self.server;
        if s.decode.max_concurrent == 0 {
            return Err(invalid("server.decode.max_concurrent", "must be >= 1"));
        }
        let t = &s.tls;
        match (t.cert.as_os_str().is_empty(), t.key.as_os_str().is_empty()) {
            (false, true) => Err(invalid(
                "server.tls.key",
                "must be set when server.tls.cert is (or pass --tls-key)",
            )),
            (true, false) => Err(invalid(
                "server.tls.cert",
                "must be set when server.tls.key is (or pass --tls-cert)",
            )),
            _ => Ok(()),
        }
    }

    fn validate_fare(&self) -> Result<(), ConfigError> {
        self.fare
            .validate("fare")
            .map_err(|e| invalid(&e.field, e.reason))
    }
}
