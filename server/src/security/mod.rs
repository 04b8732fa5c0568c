//! Transport security in front of every listener: TLS (optionally mutual) from PEM files, and
//! bearer tokens with scopes checked by a tower layer before any service sees the call.
//!
//! [`tls`] loads the certificate material once and hands it to tonic (gRPC) and to the
//! metrics listener; [`auth`] parses the token file and refuses calls with UNAUTHENTICATED or
//! PERMISSION_DENIED (docs/operations.md, "Security").

pub mod auth;
pub mod tls;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

pub use auth::{AuthLayer, AuthPolicy, Scope, TokenSet};
pub use tls::TlsMaterial;

/// TLS and token settings of the server; the default is neither (plaintext, no tokens).
#[derive(Debug, Clone, Default)]
pub struct SecurityOptions {
    /// Certificate, key and optional client CA; `None` serves plaintext.
    pub tls: Option<Arc<TlsMaterial>>,
    /// Tokens and the open services; `None` admits every call.
    pub auth: Option<Arc<AuthPolicy>>,
}

/// Why the TLS or token configuration cannot be used. Messages name the file and never
/// contain a token or a key.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A file cannot be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file's content is not what it should be.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file (or the environment variable, for tokens given there).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The flags do not fit together.
    #[error("{0}")]
    Flags(String),
}

/// What is missing on a listener bound to `addr`: a line per gap, empty on loopback or when
/// both TLS and tokens are on. `tokens` is `None` for listeners that take no tokens.
pub fn exposure_gaps(addr: SocketAddr, tls: bool, tokens: Option<bool>) -> Vec<&'static str> {
    if addr.ip().is_loopback() {
        return Vec::new();
    }
    let mut gaps = Vec::new();
    if !tls {
        gaps.push("no TLS: traffic, tokens included, travels in clear text");
    }
    if tokens == Some(false) {
        gaps.push("no bearer tokens: anyone who reaches the port can call every RPC");
    }
    gaps
}

/// Logs a warning per gap of [`exposure_gaps`] for the listener `what`.
pub fn warn_if_exposed(what: &str, addr: SocketAddr, tls: bool, tokens: Option<bool>) {
    for gap in exposure_gaps(addr, tls, tokens) {
        tracing::warn!(listener = what, addr = %addr, "listening on a non-loopback address with {gap}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_exposed_listeners_have_gaps() {
        let lo: SocketAddr = "127.0.0.1:50051".parse().unwrap();
        let lo6: SocketAddr = "[::1]:50051".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:50051".parse().unwrap();
        assert!(exposure_gaps(lo, false, Some(false)).is_empty());
        assert!(exposure_gaps(lo6, false, Some(false)).is_empty());
        assert_eq!(exposure_gaps(any, false, Some(false)).len(), 2);
        assert_eq!(exposure_gaps(any, true, Some(false)).len(), 1);
        assert_eq!(exposure_gaps(any, false, Some(true)).len(), 1);
        assert!(exposure_gaps(any, true, Some(true)).is_empty());
        assert!(exposure_gaps(any, true, None).is_empty());
        assert_eq!(exposure_gaps(any, false, None).len(), 1);
    }
}
