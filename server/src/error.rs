//! The server's error type and its one mapping onto gRPC status codes.

use a4a_models::PolicyError;
use tonic::{Code, Status};

/// Everything a request can fail with between the network and the model.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Bad input, a wrong stage, or a failure inside the model.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// No model of that name is loaded.
    #[error("model: unknown model {name:?}; the server has {known:?}")]
    UnknownModel {
        /// The requested name.
        name: String,
        /// The loaded models.
        known: Vec<String>,
    },
    /// The model's queue is full.
    #[error("model {model:?} is overloaded: {capacity} requests already waiting")]
    Overloaded {
        /// The model.
        model: String,
        /// Its queue capacity.
        capacity: usize,
    },
    /// The caller's deadline (`grpc-timeout`) passed before the request ran.
    #[error("deadline exceeded after {waited_ms} ms, before the model ran the request")]
    DeadlineExceeded {
        /// How long the request had been in the server.
        waited_ms: u64,
    },
    /// The server is shutting down or the model cannot serve.
    #[error("{0}")]
    Unavailable(String),
    /// The request asks for something this build or model does not offer.
    #[error("{0}")]
    Unsupported(String),
    /// A broken invariant in the server.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServeError {
    /// The gRPC status code of this error.
    pub fn code(&self) -> Code {
        match self {
            ServeError::Policy(e) => match e {
                PolicyError::InvalidInput { .. } => Code::InvalidArgument,
                PolicyError::WrongStage { .. } => Code::FailedPrecondition,
                PolicyError::Checkpoint { .. }
                | PolicyError::Tokenizer(_)
                | PolicyError::Candle(_)
                | PolicyError::Internal(_) => Code::Internal,
                PolicyError::Cancelled => Code::Cancelled,
            },
            ServeError::UnknownModel { .. } => Code::NotFound,
            ServeError::Overloaded { .. } => Code::ResourceExhausted,
            ServeError::DeadlineExceeded { .. } => Code::DeadlineExceeded,
            ServeError::Unavailable(_) => Code::Unavailable,
            ServeError::Unsupported(_) => Code::FailedPrecondition,
            ServeError::Internal(_) => Code::Internal,
        }
    }

    /// A stable name per variant, for metric labels and logs.
    pub fn error_type(&self) -> &'static str {
        match self {
            ServeError::Policy(e) => e.error_type(),
            ServeError::UnknownModel { .. } => "unknown_model",
            ServeError::Overloaded { .. } => "overloaded",
            ServeError::DeadlineExceeded { .. } => "deadline_exceeded",
            ServeError::Unavailable(_) => "unavailable",
            ServeError::Unsupported(_) => "unsupported",
            ServeError::Internal(_) => "internal",
        }
    }

    /// An [`ServeError::Policy`] invalid-input error for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ServeError::Policy(PolicyError::invalid(field, reason))
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        let code = e.code();
        if code == Code::Internal {
            tracing::error!(error = %e, "internal error");
        }
        Status::new(code, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use a4a_models::Stage;

    #[test]
    fn codes_and_messages() {
        let s = Status::from(ServeError::invalid("observation.state", "3 values, expected 8"));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().starts_with("observation.state: "), "{}", s.message());

        let s = Status::from(ServeError::from(PolicyError::WrongStage {
            stage: Stage::Affordance,
            reason: "Predict needs an action model".into(),
        }));
        assert_eq!(s.code(), Code::FailedPrecondition);
        assert!(s.message().contains("affordance"), "{}", s.message());

        let s = Status::from(ServeError::UnknownModel { name: "x".into(), known: vec!["a".into()] });
        assert_eq!(s.code(), Code::NotFound);
        assert!(s.message().starts_with("model: "), "{}", s.message());

        assert_eq!(ServeError::Overloaded { model: "a".into(), capacity: 1 }.code(), Code::ResourceExhausted);
        assert_eq!(ServeError::DeadlineExceeded { waited_ms: 3 }.code(), Code::DeadlineExceeded);
    }
}
