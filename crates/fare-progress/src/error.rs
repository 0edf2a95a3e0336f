//! Typed errors: [`ProgressError`] for one estimate, [`ConfigError`] for building backends.
//!
//! Callers (the session loop) treat *every* [`ProgressError`] as "no valid progress for this
//! step"; the variants exist so that traces, metrics and decision records can say why.

use serde::Serialize;

/// Why a progress estimate could not be produced.
///
/// Two groups matter to callers: [`ProgressError::is_disabled`] errors mean progress is *off*
/// for this role or session (backend `none`, or `goal` without a goal observation), which a
/// decision record reports as "no progress model" rather than as a fault; everything else is a
/// failure of the estimate and is reported as such.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProgressError {
    /// The role is configured with the `none` backend.
    #[error("progress is disabled (backend `none`)")]
    Disabled,
    /// The `goal` backend needs a goal observation and the session was created without one.
    #[error("the session has no goal observation, so the `goal` backend has no progress to give")]
    NoGoalObservation,
    /// The `client` backend found no progress value on the AFTER observation.
    #[error("`after.reported_progress` is missing: the `client` backend needs the observation to carry it")]
    NotReported,
    /// An argument was malformed; `field` names it (e.g. `after.views`).
    #[error("invalid `{field}`: {reason}")]
    InvalidInput {
        /// Dotted path of the offending argument.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `goal` backend: the first observation already equals the goal, so d_0 = 0 and
    /// Φ = 1 − d/d_0 has no scale.
    #[error("the episode's first observation equals the goal (d_0 = {d0:e}); goal progress is undefined")]
    DegenerateGoal {
        /// The offending d_0 (mean per-view MSE of the first observation to the goal).
        d0: f64,
    },
    /// The TCP connection to the endpoint could not be opened (refused, unreachable, DNS).
    #[error("cannot connect to the progress endpoint {url}: {detail}")]
    Connect {
        /// The URL that was requested.
        url: String,
        /// The transport's own message.
        detail: String,
    },
    /// One attempt ran past the configured per-request timeout.
    #[error("progress request timed out after {timeout_ms} ms")]
    Timeout {
        /// The per-attempt timeout that expired.
        timeout_ms: u64,
    },
    /// The connection broke after it was opened (dropped, reset, truncated body).
    #[error("progress request failed in transport: {detail}")]
    Transport {
        /// The transport's own message.
        detail: String,
    },
    /// The endpoint answered with a non-success HTTP status (other than 429).
    #[error("progress endpoint answered HTTP {status}: {body}")]
    Http {
        /// The HTTP status code.
        status: u16,
        /// The start of the response body, for diagnosis.
        body: String,
    },
    /// The endpoint answered 429 and retries were exhausted, or its Retry-After exceeded
    /// `max_retry_after_ms`.
    #[error("progress endpoint is rate limiting (HTTP 429, retry-after {retry_after_ms:?} ms)")]
    RateLimited {
        /// The Retry-After the server asked for, if it sent one we could read.
        retry_after_ms: Option<u64>,
    },
    /// The response body was not the JSON shape of a chat completion.
    #[error("malformed chat-completion response: {detail}")]
    MalformedResponse {
        /// What failed to parse.
        detail: String,
    },
    /// The response body is larger than the configured cap (`max_response_bytes`): refused
    /// on its Content-Length before any of it is read, or cut off as soon as the streamed
    /// body passes the cap.
    #[error("the progress endpoint's response body exceeds `{field}` = {limit_bytes} bytes ({})", oversize_detail(*.content_length, *.limit_bytes))]
    ResponseTooLarge {
        /// The config path of the cap, e.g. `progress.executed.max_response_bytes`.
        field: String,
        /// The cap in bytes.
        limit_bytes: u64,
        /// The Content-Length the endpoint declared, when it declared one.
        content_length: Option<u64>,
    },
    /// The response parsed but had an empty `choices` array.
    #[error("chat-completion response has no choices")]
    EmptyChoices,
    /// The model answered, but the answer holds no score. Never mapped to 0.
    #[error("the progress model's answer holds no parsable score: {raw:?}")]
    Unparsable {
        /// The model's answer, verbatim.
        raw: String,
    },
    /// The circuit breaker is open after repeated failures; no request was sent.
    #[error("progress backend is marked unhealthy (circuit open); next probe in {retry_in_ms} ms")]
    CircuitOpen {
        /// Time until the breaker lets a probe request through.
        retry_in_ms: u64,
    },
    /// A batch deadline expired before this estimate finished.
    #[error("progress estimate missed its deadline of {deadline_ms} ms")]
    DeadlineExceeded {
        /// The batch deadline.
        deadline_ms: u64,
    },
    /// JPEG encoding of a view failed.
    #[error("could not encode a view as JPEG: {detail}")]
    Encode {
        /// The encoder's message.
        detail: String,
    },
    /// A background task of the client failed (panicked or was cancelled).
    #[error("internal task of the progress client failed: {detail}")]
    Internal {
        /// The join error's message.
        detail: String,
    },
}

fn oversize_detail(content_length: Option<u64>, limit_bytes: u64) -> String {
    match content_length {
        Some(n) => format!("Content-Length {n}"),
        None => format!("more than {limit_bytes} bytes arrived"),
    }
}

/// A stable, machine-readable name for each [`ProgressError`] variant, for metrics labels
/// (`fare_progress_errors_total{kind=...}`) and decision records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// [`ProgressError::Disabled`]
    Disabled,
    /// [`ProgressError::NoGoalObservation`]
    NoGoalObservation,
    /// [`ProgressError::NotReported`]
    NotReported,
    /// [`ProgressError::InvalidInput`]
    InvalidInput,
    /// [`ProgressError::DegenerateGoal`]
    DegenerateGoal,
    /// [`ProgressError::Connect`]
    Connect,
    /// [`ProgressError::Timeout`]
    Timeout,
    /// [`ProgressError::Transport`]
    Transport,
    /// [`ProgressError::Http`]
    Http,
    /// [`ProgressError::RateLimited`]
    RateLimited,
    /// [`ProgressError::MalformedResponse`]
    MalformedResponse,
    /// [`ProgressError::ResponseTooLarge`]
    ResponseTooLarge,
    /// [`ProgressError::EmptyChoices`]
    EmptyChoices,
    /// [`ProgressError::Unparsable`]
    Unparsable,
    /// [`ProgressError::CircuitOpen`]
    CircuitOpen,
    /// [`ProgressError::DeadlineExceeded`]
    DeadlineExceeded,
    /// [`ProgressError::Encode`]
    Encode,
    /// [`ProgressError::Internal`]
    Internal,
}

impl ErrorKind {
    /// The snake_case name, identical to the serde form.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorKind::Disabled => "disabled",
            ErrorKind::NoGoalObservation => "no_goal_observation",
            ErrorKind::NotReported => "not_reported",
            ErrorKind::InvalidInput => "invalid_input",
            ErrorKind::DegenerateGoal => "degenerate_goal",
            ErrorKind::Connect => "connect",
            ErrorKind::Timeout => "timeout",
            ErrorKind::Transport => "transport",
            ErrorKind::Http => "http",
            ErrorKind::RateLimited => "rate_limited",
            ErrorKind::MalformedResponse => "malformed_response",
            ErrorKind::ResponseTooLarge => "response_too_large",
            ErrorKind::EmptyChoices => "empty_choices",
            ErrorKind::Unparsable => "unparsable",
            ErrorKind::CircuitOpen => "circuit_open",
            ErrorKind::DeadlineExceeded => "deadline_exceeded",
            ErrorKind::Encode => "encode",
            ErrorKind::Internal => "internal",
        }
    }
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl ProgressError {
    /// The variant's stable name.
    pub fn kind(&self) -> ErrorKind {
        match self {
            ProgressError::Disabled => ErrorKind::Disabled,
            ProgressError::NoGoalObservation => ErrorKind::NoGoalObservation,
            ProgressError::NotReported => ErrorKind::NotReported,
            ProgressError::InvalidInput { .. } => ErrorKind::InvalidInput,
            ProgressError::DegenerateGoal { .. } => ErrorKind::DegenerateGoal,
            ProgressError::Connect { .. } => ErrorKind::Connect,
            ProgressError::Timeout { .. } => ErrorKind::Timeout,
            ProgressError::Transport { .. } => ErrorKind::Transport,
            ProgressError::Http { .. } => ErrorKind::Http,
            ProgressError::RateLimited { .. } => ErrorKind::RateLimited,
            ProgressError::MalformedResponse { .. } => ErrorKind::MalformedResponse,
            ProgressError::ResponseTooLarge { .. } => ErrorKind::ResponseTooLarge,
            ProgressError::EmptyChoices => ErrorKind::EmptyChoices,
            ProgressError::Unparsable { .. } => ErrorKind::Unparsable,
            ProgressError::CircuitOpen { .. } => ErrorKind::CircuitOpen,
            ProgressError::DeadlineExceeded { .. } => ErrorKind::DeadlineExceeded,
            ProgressError::Encode { .. } => ErrorKind::Encode,
            ProgressError::Internal { .. } => ErrorKind::Internal,
        }
    }

    /// True when progress is switched off for this role/session rather than failing:
    /// backend `none`, or backend `goal` in a session without a goal observation.
    pub fn is_disabled(&self) -> bool {
        matches!(
            self,
            ProgressError::Disabled | ProgressError::NoGoalObservation
        )
    }

    /// True for failures of the endpoint itself (transport, HTTP, protocol: a response that
    /// is not a chat completion or is larger than the cap), which count towards the circuit
    /// breaker and may be retried. An unparsable answer is not one: the endpoint worked, the
    /// model's text did not hold a score.
    pub fn is_endpoint_failure(&self) -> bool {
        matches!(
            self,
            ProgressError::Connect { .. }
                | ProgressError::Timeout { .. }
                | ProgressError::Transport { .. }
                | ProgressError::Http { .. }
                | ProgressError::RateLimited { .. }
                | ProgressError::MalformedResponse { .. }
                | ProgressError::ResponseTooLarge { .. }
                | ProgressError::EmptyChoices
        )
    }

    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ProgressError::InvalidInput {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Why a progress configuration could not be turned into backends.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// `client` was configured for the imagined role; nobody can report the progress of a
    /// frame that was only imagined.
    #[error("`{field}`: the `client` backend cannot serve the imagined role (nobody reports the progress of an imagined frame)")]
    ClientCannotServeImagined {
        /// The config path, e.g. `progress.imagined.kind`.
        field: String,
    },
    /// A value is out of range or inconsistent.
    #[error("`{field}`: {reason}")]
    Invalid {
        /// The config path of the value.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The prompt template file could not be read.
    #[error("`{field}`: cannot read prompt template {path}: {detail}")]
    TemplateRead {
        /// The config path of the override.
        field: String,
        /// The file that was named.
        path: String,
        /// The I/O error.
        detail: String,
    },
    /// reqwest refused to build the HTTP client.
    #[error("cannot build the HTTP client: {detail}")]
    HttpClient {
        /// reqwest's message.
        detail: String,
    },
}

impl ConfigError {
    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ConfigError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kind_names_match_serde() {
        for (err, name) in [
            (ProgressError::Disabled, "disabled"),
            (ProgressError::EmptyChoices, "empty_choices"),
            (ProgressError::Timeout { timeout_ms: 5 }, "timeout"),
            (ProgressError::Unparsable { raw: "x".into() }, "unparsable"),
            (
                ProgressError::ResponseTooLarge {
                    field: "f".into(),
                    limit_bytes: 1,
                    content_length: None,
                },
                "response_too_large",
            ),
        ] {
            assert_eq!(err.kind().as_str(), name);
            assert_eq!(
                serde_json::to_string(&err.kind()).unwrap(),
                format!("\"{name}\"")
            );
        }
    }

    #[test]
    fn groups() {
        assert!(ProgressError::Disabled.is_disabled());
        assert!(ProgressError::NoGoalObservation.is_disabled());
        assert!(!ProgressError::Timeout { timeout_ms: 1 }.is_disabled());
        assert!(ProgressError::Timeout { timeout_ms: 1 }.is_endpoint_failure());
        assert!(!ProgressError::Unparsable { raw: String::new() }.is_endpoint_failure());
        assert!(!ProgressError::CircuitOpen { retry_in_ms: 1 }.is_endpoint_failure());
    }

    #[test]
    fn an_oversized_response_names_the_cap() {
        let declared = ProgressError::ResponseTooLarge {
            field: "progress.executed.max_response_bytes".into(),
            limit_bytes: 1_048_576,
            content_length: Some(2_000_000),
        };
        assert!(declared.is_endpoint_failure());
        assert_eq!(
            declared.to_string(),
            "the progress endpoint's response body exceeds \
             `progress.executed.max_response_bytes` = 1048576 bytes (Content-Length 2000000)"
        );
        let streamed = ProgressError::ResponseTooLarge {
            field: "p.max_response_bytes".into(),
            limit_bytes: 4096,
            content_length: None,
        };
        assert_eq!(
            streamed.to_string(),
            "the progress endpoint's response body exceeds `p.max_response_bytes` = 4096 \
             bytes (more than 4096 bytes arrived)"
        );
    }
}
