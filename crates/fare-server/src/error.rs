//! Errors of the server and the one mapping to `tonic::Status` at the edge.

use fare_proto::domain::FieldError;
use tonic::{Code, Status};

/// Characters of a client-given id that messages show; the rest is elided.
pub const SHOWN_ID_CHARS: usize = 64;

/// Longest `grpc-message` the server sends, in bytes. A message echoes client input at
/// most this far, so a status always fits a default client's header limits.
pub const MAX_STATUS_MESSAGE_BYTES: usize = 1024;

/// `id` for messages: as is up to [`SHOWN_ID_CHARS`] characters, else its head, an
/// ellipsis and its length.
pub fn short_id(id: &str) -> std::borrow::Cow<'_, str> {
    match id.char_indices().nth(SHOWN_ID_CHARS) {
        None => std::borrow::Cow::Borrowed(id),
        Some((cut, _)) => {
            std::borrow::Cow::Owned(format!("{}... ({} bytes)", &id[..cut], id.len()))
        }
    }
}

/// `message` cut to at most `max` bytes at a character boundary (with a marker when cut).
pub fn bounded_message(message: String, max: usize) -> String {
    if message.len() <= max {
        return message;
    }
    const MARK: &str = "... (truncated)";
    let mut cut = max.saturating_sub(MARK.len());
    while !message.is_char_boundary(cut) {
        cut -= 1;
    }
    format!("{}{MARK}", &message[..cut])
}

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
    /// No such session (the message shows at most [`SHOWN_ID_CHARS`] characters of the id).
    #[error("session {} not found (closed, expired or never created)", short_id(.0))]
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
        Status::new(e.code(), e.shown())
    }
}

impl ServerError {
    /// The message a non-gRPC front end (the websocket) sends its client: the gRPC code's
    /// name, then the message, bounded as a Status message is.
    pub fn client_message(&self) -> String {
        bounded_message(
            format!("{:?}: {}", self.code(), self.shown()),
            MAX_STATUS_MESSAGE_BYTES,
        )
    }

    /// What a client is shown. An internal error (a bug, a panic, an engine failure) may
    /// carry panic text, file paths or upstream addresses: the client gets a short message
    /// and a fresh error id, and the log gets the detail under that id. Every other error
    /// is about the request and is shown as is, bounded.
    fn shown(&self) -> String {
        if self.code() != Code::Internal {
            return bounded_message(self.to_string(), MAX_STATUS_MESSAGE_BYTES);
        }
        let id = format!("{:016x}", rand::random::<u64>());
        tracing::error!(error_id = %id, detail = %self, "internal error; the client was sent its error id only");
        format!("internal error (error id {id}); the server's log has the detail")
    }
}

/// The start of tonic's message for a request over `max_decoding_message_size`.
const TONIC_OVERSIZE: &str = "Error, decoded message length too large";

/// tonic reports a request message over the decoding limit as OUT_OF_RANGE; the gRPC
/// status-code guide says RESOURCE_EXHAUSTED. Returns that status (through the one mapping
/// above) for such a status, None for any other.
pub fn oversize_to_resource_exhausted(s: &Status) -> Option<Status> {
    (s.code() == Code::OutOfRange && s.message().starts_with(TONIC_OVERSIZE)).then(|| {
        ServerError::ResourceExhausted(format!(
            "request message too large (server.max_message_bytes): {}",
            s.message()
        ))
        .into()
    })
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

    #[test]
    fn internal_errors_show_an_error_id_and_never_their_detail() {
        let detail =
            "an engine job panicked at /home/ci/fare/src/wam.rs:12 (http://10.0.0.5:8000/v1)";
        for e in [
            ServerError::Internal(detail.into()),
            ServerError::Engine(EngineError::Internal(detail.into())),
        ] {
            let ws = e.client_message();
            let s: Status = e.into();
            assert_eq!(s.code(), Code::Internal);
            for shown in [s.message(), ws.as_str()] {
                assert!(
                    !shown.contains("wam.rs") && !shown.contains("10.0.0.5"),
                    "{shown}"
                );
                let id = shown
                    .split("error id ")
                    .nth(1)
                    .and_then(|t| t.get(..16))
                    .unwrap_or_else(|| panic!("no error id in {shown:?}"));
                assert!(id.chars().all(|c| c.is_ascii_hexdigit()), "{shown}");
            }
        }
        // Two errors, two ids.
        let a: Status = ServerError::Internal("x".into()).into();
        let b: Status = ServerError::Internal("x".into()).into();
        assert_ne!(a.message(), b.message());
        // Request errors keep their message.
        let s: Status = ServerError::FailedPrecondition("expected chunk 3".into()).into();
        assert_eq!(s.message(), "expected chunk 3");
    }

    #[test]
    fn long_ids_are_shortened_and_messages_bounded() {
        let id = "x".repeat(20_000);
        let s: Status = ServerError::SessionNotFound(id.clone()).into();
        assert_eq!(s.code(), Code::NotFound);
        assert!(s.message().len() < 200, "{}", s.message().len());
        assert!(s.message().contains(&"x".repeat(SHOWN_ID_CHARS)));
        assert!(s.message().contains("(20000 bytes)"));
        assert_eq!(short_id("abc"), "abc");
        // Cut at a character boundary.
        let wide = "é".repeat(100);
        assert_eq!(short_id(&wide).chars().filter(|&c| c == 'é').count(), 64);
        let s: Status = ServerError::FailedPrecondition("ü".repeat(5000)).into();
        assert!(s.message().len() <= MAX_STATUS_MESSAGE_BYTES);
        assert!(s.message().ends_with("(truncated)"));
        let s: Status = ServerError::FailedPrecondition("short".into()).into();
        assert_eq!(s.message(), "short");
    }

    #[test]
    fn an_oversized_request_is_resource_exhausted() {
        let tonic = Status::out_of_range(
            "Error, decoded message length too large: found 2000 bytes, the limit is: 1024 bytes",
        );
        let s = oversize_to_resource_exhausted(&tonic).unwrap();
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(s.message().contains("server.max_message_bytes"));
        assert!(s.message().contains("found 2000 bytes"));
        assert!(oversize_to_resource_exhausted(&Status::out_of_range("other")).is_none());
        assert!(oversize_to_resource_exhausted(&Status::internal(TONIC_OVERSIZE)).is_none());
    }
}
