//! Errors of the server and the one mapping to `tonic::Status` at the edge.

use fare_proto::domain::FieldError;
use tonic::{Code, Status};

/// An error of the engine boundary (model, encoders, controller).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// The input is well-formed on the wire but the engine cannot take it (e.g. an
    /// instruction the tokenizer rejects); names the field.
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The engine cannot serve yet (not loaded, warming up, not built).
    #[error("{0}")]
    Unavailable(String),
    /// A session-state precondition failed (e.g. a plan refers to a chunk that is gone).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A bug or a numerical failure inside the engine.
    #[error("{0}")]
    Internal(String),
}

/// Everything a request can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// A request field is invalid.
    #[error(transparent)]
    InvalidArgument(#[from] FieldError),
    /// No such session.
    #[error("session {0} not found (closed, expired or never created)")]
    SessionNotFound(String),
    /// A limit is reached (sessions, queues).
    #[error("{0}")]
    ResourceExhausted(String),
    /// The request does not fit the session's state (e.g. expected_chunk_index).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The server cannot serve yet.
    #[error("{0}")]
    Unavailable(String),
    /// A missing or wrong API key.
    #[error("{0}")]
    Unauthenticated(String),
    /// The engine failed.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// A server bug (a panicked job, a poisoned lock).
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServerError {
    /// The gRPC code this error maps to.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::SessionNotFound(_) => Code::NotFound,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::FailedPrecondition(_) => Code::FailedPrecondition,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::Engine(EngineError::Invalid(_)) => Code::InvalidArgument,
            Self::Engine(EngineError::Unavailable(_)) => Code::Unavailable,
            Self::Engine(EngineError::FailedPrecondition(_)) => Code::FailedPrecondition,
            Self::Engine(EngineError::Internal(_)) | Self::Internal(_) => Code::Internal,
        }
    }

    /// A short label for metrics.
    pub fn label(&self) -> &'static str {
        match self.code() {
            Code::InvalidArgument => "invalid_argument",
            Code::NotFound => "not_found",
            Code::ResourceExhausted => "resource_exhausted",
            Code::FailedPrecondition => "failed_precondition",
            Code::Unavailable => "unavailable",
            Code::Unauthenticated => "unauthenticated",
            _ => "internal",
        }
    }
}

/// The single mapping from server errors to gRPC statuses.
impl From<ServerError> for Status {
    fn from(e: ServerError) -> Self {
        Status::new(e.code(), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_and_messages() {
        let s: Status = ServerError::InvalidArgument(FieldError::new(
            "observation.keyframes[2].views[1].height",
            "expected 128, got 120",
        ))
        .into();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(
            s.message(),
            "observation.keyframes[2].views[1].height: expected 128, got 120"
        );
        let s: Status = ServerError::SessionNotFound("abc".into()).into();
        assert_eq!(s.code(), Code::NotFound);
        assert!(s.message().contains("abc"));
        let s: Status = ServerError::Engine(EngineError::Unavailable("warming".into())).into();
        assert_eq!(s.code(), Code::Unavailable);
        let s: Status = ServerError::Engine(EngineError::Invalid(FieldError::new("i", "m"))).into();
        assert_eq!((s.code(), s.message()), (Code::InvalidArgument, "i: m"));
        assert_eq!(
            Status::from(ServerError::ResourceExhausted("full".into())).code(),
            Code::ResourceExhausted
        );
        assert_eq!(ServerError::Internal("x".into()).label(), "internal");
    }
}
