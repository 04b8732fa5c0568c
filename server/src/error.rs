//! The server's error type and its one mapping onto gRPC status codes.

use a4a_models::PolicyError;
use a4a_models::policy::echo;
use tonic::{Code, Status};

/// Longest status message sent to a client, in characters; the log keeps the whole error.
/// gRPC carries the message in a trailer, and a trailer over the peer's header limit turns the
/// real status into a transport error.
pub const MAX_STATUS_MESSAGE_CHARS: usize = 1024;
/// Prefix of every INTERNAL message.
const INTERNAL_PREFIX: &str = "internal error: ";

/// Everything a request can fail with between the network and the model.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Bad input, a wrong stage, or a failure inside the model.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// No model of that name is loaded.
    #[error("model: unknown model {:?}; the server has {known:?}", echo(name))]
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
    /// The model's decoded-pixel budget per second is spent (see [`crate::budget`]).
    #[error("{field}: {message}")]
    RateLimited {
        /// The request field whose cost was refused.
        field: String,
        /// What was refused and when to retry.
        message: String,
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
            ServeError::Overloaded { .. } | ServeError::RateLimited { .. } => Code::ResourceExhausted,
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
            ServeError::RateLimited { .. } => "rate_limited",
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

    /// The message a client gets: for INTERNAL errors one `internal error:` line without
    /// backtraces or file paths (those stay in the server's log), for the rest the error text;
    /// both cut to [`MAX_STATUS_MESSAGE_CHARS`].
    pub fn client_message(&self) -> String {
        let text = match self {
            ServeError::Policy(PolicyError::Candle(e)) => format!("{INTERNAL_PREFIX}{}", candle_message(e)),
            e if e.code() == Code::Internal => {
                let text = e.to_string();
                // Backtraces (candle's, with RUST_BACKTRACE set) start on the second line.
                let mut line = text.lines().next().unwrap_or_default();
                while let Some(rest) = line.strip_prefix(INTERNAL_PREFIX) {
                    line = rest;
                }
                format!("{INTERNAL_PREFIX}{line}")
            }
            e => e.to_string(),
        };
        match text.char_indices().nth(MAX_STATUS_MESSAGE_CHARS) {
            Some((cut, _)) => format!("{}…", &text[..cut]),
            None => text,
        }
    }
}

/// A candle error's message without the backtraces and paths it may carry.
fn candle_message(e: &candle_core::Error) -> String {
    use candle_core::Error;
    match e {
        Error::WithBacktrace { inner, .. } | Error::WithPath { inner, .. } => candle_message(inner),
        Error::Context { inner, context } => format!("{context}: {}", candle_message(inner)),
        other => other.to_string().lines().next().unwrap_or_default().to_string(),
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        let code = e.code();
        if code == Code::Internal {
            tracing::error!(error = %e, "internal error");
        }
        Status::new(code, e.client_message())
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

    #[test]
    fn echoed_input_and_messages_are_bounded() {
        let s = Status::from(ServeError::UnknownModel { name: "m".repeat(100_000), known: vec!["a".into()] });
        assert_eq!(s.code(), Code::NotFound);
        assert!(s.message().len() < 200, "{} bytes", s.message().len());
        assert!(s.message().contains(&format!("{}…", "m".repeat(64))), "{}", s.message());
        let s = Status::from(ServeError::invalid("f", "x".repeat(10_000)));
        assert_eq!(s.message().chars().count(), MAX_STATUS_MESSAGE_CHARS + 1);
    }

    #[test]
    fn internal_messages_carry_no_backtrace_and_one_prefix() {
        // A model thread re-wraps a model's internal error, as `worker::duplicate` does.
        let inner = ServeError::from(PolicyError::Internal("the cache vanished".into()));
        let s = Status::from(ServeError::Internal(inner.to_string()));
        assert_eq!(s.message(), "internal error: the cache vanished");
        let traced = candle_core::Error::WithBacktrace {
            inner: Box::new(candle_core::Error::Msg("shape mismatch".into())),
            backtrace: Box::new(std::backtrace::Backtrace::force_capture()),
        };
        let wrapped = candle_core::Error::Context { inner: Box::new(traced), context: Box::new("matmul") };
        let e = ServeError::from(PolicyError::Candle(wrapped));
        assert!(e.to_string().lines().count() > 1, "the log keeps the backtrace");
        let s = Status::from(e);
        assert_eq!(s.code(), Code::Internal);
        assert_eq!(s.message(), "internal error: matmul: shape mismatch");
        let s = Status::from(ServeError::Internal(format!("boom\n{}", std::backtrace::Backtrace::force_capture())));
        assert_eq!(s.message(), "internal error: boom");
    }
}
