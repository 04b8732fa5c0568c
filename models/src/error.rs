//! The error type of the models crate.

use std::path::PathBuf;

use crate::policy::Stage;

/// Result alias of the models crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;

/// Everything that can go wrong loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A request field is malformed; `field` is its protobuf path.
    #[error("{field}: {reason}")]
    InvalidInput {
        /// Protobuf path of the offending field, e.g. `observation.images["wrist"]`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The request asks a model for what its stage does not do.
    #[error("the model is an {stage}-stage model: {reason}")]
    WrongStage {
        /// The model's stage.
        stage: Stage,
        /// What was asked.
        reason: String,
    },
    /// A checkpoint file is missing, unreadable or inconsistent.
    #[error("{}: {reason}", path.display())]
    Checkpoint {
        /// The file (or directory) at fault.
        path: PathBuf,
        /// What is wrong, naming the key where there is one.
        reason: String,
    },
    /// The tokenizer failed.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A broken invariant inside the crate.
    #[error("internal error: {0}")]
    Internal(String),
    /// The forward pass stopped early because its stop condition held (see
    /// [`crate::policy::with_stop`]): its callers left, their deadlines passed, or the server
    /// is shutting down.
    #[error("the forward pass was stopped before it finished")]
    Cancelled,
}

impl PolicyError {
    /// An [`PolicyError::InvalidInput`] for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        PolicyError::InvalidInput { field: field.into(), reason: reason.into() }
    }

    /// A [`PolicyError::Checkpoint`] for `path`.
    pub fn checkpoint(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        PolicyError::Checkpoint { path: path.into(), reason: reason.into() }
    }

    /// A stable name per variant, for metric labels.
    pub fn error_type(&self) -> &'static str {
        match self {
            PolicyError::InvalidInput { .. } => "invalid_input",
            PolicyError::WrongStage { .. } => "wrong_stage",
            PolicyError::Checkpoint { .. } => "checkpoint",
            PolicyError::Tokenizer(_) => "tokenizer",
            PolicyError::Candle(_) => "tensor",
            PolicyError::Internal(_) => "internal",
            PolicyError::Cancelled => "cancelled",
        }
    }
}
