//! The episode's errors, by who must act on them.

/// What went wrong, by who must act on it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EpisodeError {
    /// A setting the model cannot run with. `field` is relative to the model's settings
    /// (`preset`, `dir`, `run`, `run.<key>`); the caller prefixes its own section.
    #[error("{field}: {message}")]
    Setting {
        /// The setting at fault.
        field: String,
        /// Why.
        message: String,
    },
    /// Client input the model refuses; `field` is the wire name (`instruction`,
    /// `observation.executed_actions.data[7]`, ...). Nothing was changed.
    #[error("{field}: {message}")]
    Invalid {
        /// The input at fault.
        field: String,
        /// Why.
        message: String,
    },
    /// The call does not fit the episode's state (e.g. executed actions before the first
    /// chunk). Nothing was changed.
    #[error("{0}")]
    FailedPrecondition(String),
    /// The weights cannot be loaded or the device opened.
    #[error("{0}")]
    Unavailable(String),
    /// A fault of the model or of this crate.
    #[error("{0}")]
    Internal(String),
}

impl EpisodeError {
    pub(crate) fn setting(field: &str, message: impl Into<String>) -> Self {
        Self::Setting {
            field: field.to_owned(),
            message: message.into(),
        }
    }

    pub(crate) fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// `Result` with [`EpisodeError`].
pub type Result<T> = std::result::Result<T, EpisodeError>;

/// An internal error with what was being done.
pub(crate) fn internal<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> EpisodeError + '_ {
    move |e| EpisodeError::Internal(format!("{what}: {e}"))
}
