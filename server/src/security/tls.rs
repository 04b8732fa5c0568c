//! TLS material: the server's certificate chain and key, and an optional client CA that makes
//! TLS mutual. Loaded and checked once at start (a bad file fails the start, naming the file),
//! then handed to tonic for gRPC and to the metrics listener as a rustls acceptor.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio_rustls::TlsAcceptor;
use tokio_rustls::rustls::crypto::{CryptoProvider, ring};
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::server::WebPkiClientVerifier;
use tokio_rustls::rustls::{RootCertStore, ServerConfig};
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use super::SecurityError;

/// Longest a TLS handshake may take before the connection is dropped (slow or idle peers).
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Names the three inputs in error messages: file paths, or labels for in-memory PEM.
struct Sources<'a> {
    cert: &'a Path,
    key: &'a Path,
    client_ca: &'a Path,
}

/// A checked certificate chain, private key and optional client CA, all PEM.
#[derive(Clone)]
pub struct TlsMaterial {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    client_ca_pem: Option<Vec<u8>>,
    http1: Arc<ServerConfig>,
}

impl fmt::Debug for TlsMaterial {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsMaterial")
            .field("cert_pem_bytes", &self.cert_pem.len())
            .field("key", &"<redacted>")
            .field("mutual", &self.client_ca_pem.is_some())
            .finish()
    }
}

impl TlsMaterial {
    /// Reads and checks PEM files: `cert` (the chain, leaf first), `key` (PKCS#8, PKCS#1 or
    /// SEC1) and, for mutual TLS, `client_ca` (the CA certificates client certificates must
    /// chain to).
    pub fn load(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<Self, SecurityError> {
        let read =
            |path: &Path| std::fs::read(path).map_err(|source| SecurityError::Read { path: path.into(), source });
        let client_ca_pem = client_ca.map(read).transpose()?;
        let sources = Sources { cert, key, client_ca: client_ca.unwrap_or(Path::new("client CA")) };
        Self::build(read(cert)?, read(key)?, client_ca_pem, &sources)
    }

    /// The same from PEM bytes (errors name them "certificate", "private key", "client CA").
    pub fn from_pem(
        cert_pem: Vec<u8>,
        key_pem: Vec<u8>,
        client_ca_pem: Option<Vec<u8>>,
    ) -> Result<Self, SecurityError> {
        let sources = Sources {
            cert: Path::new("certificate"),
            key: Path::new("private key"),
            client_ca: Path::new("client CA"),
        };
        Self::build(cert_pem, key_pem, client_ca_pem, &sources)
    }

    fn build(
        cert_pem: Vec<u8>,
        key_pem: Vec<u8>,
        client_ca_pem: Option<Vec<u8>>,
        sources: &Sources<'_>,
    ) -> Result<Self, SecurityError> {
        let provider = install_provider()?;

        let invalid = |path: &Path, reason: String| SecurityError::Invalid { path: path.to_path_buf(), reason };
        let chain = certificates(&cert_pem).map_err(|r| invalid(sources.cert, r))?;
        let key = PrivateKeyDer::from_pem_slice(&key_pem)
            .map_err(|e| invalid(sources.key, format!("no usable private key (PKCS#8, PKCS#1 or SEC1 PEM): {e}")))?;
        let builder = ServerConfig::builder_with_provider(Arc::clone(&provider))
            .with_safe_default_protocol_versions()
            .map_err(|e| invalid(sources.cert, e.to_string()))?;
        let builder = match &client_ca_pem {
            None => builder.with_no_client_auth(),
            Some(pem) => {
                let mut roots = RootCertStore::empty();
                for cert in certificates(pem).map_err(|r| invalid(sources.client_ca, r))? {
                    roots.add(cert).map_err(|e| invalid(sources.client_ca, e.to_string()))?;
                }
                let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), Arc::clone(&provider))
                    .build()
                    .map_err(|e| invalid(sources.client_ca, e.to_string()))?;
                builder.with_client_cert_verifier(verifier)
            }
        };
        let mut http1 = builder
            .with_single_cert(chain, key)
            .map_err(|e| invalid(sources.key, format!("cannot serve with this certificate: {e}")))?;
        http1.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(TlsMaterial { cert_pem, key_pem, client_ca_pem, http1: Arc::new(http1) })
    }

    /// Whether clients must present a certificate signed by the client CA.
    pub fn is_mutual(&self) -> bool {
        self.client_ca_pem.is_some()
    }

    /// tonic's configuration of the gRPC listener (HTTP/2 over TLS).
    pub fn grpc(&self) -> ServerTlsConfig {
        let config = ServerTlsConfig::new()
            .identity(Identity::from_pem(&self.cert_pem, &self.key_pem))
            .timeout(HANDSHAKE_TIMEOUT);
        match &self.client_ca_pem {
            Some(ca) => config.client_ca_root(Certificate::from_pem(ca)),
            None => config,
        }
    }

    /// An acceptor for HTTP/1.1 listeners (metrics), with the same certificate and client CA.
    pub fn http1_acceptor(&self) -> TlsAcceptor {
        TlsAcceptor::from(Arc::clone(&self.http1))
    }
}

/// Makes ring the process-wide rustls provider, which tonic's TLS configuration takes, so that
/// it is defined whatever rustls features other crates enable (rustls panics when two are and
/// none is installed), and returns the installed one, which ours takes too.
fn install_provider() -> Result<Arc<CryptoProvider>, SecurityError> {
    // ring has no post-quantum key exchange (hence the deprecation); aws-lc-rs, which has,
    // needs cmake and nasm to build. Installing again fails harmlessly.
    #[allow(deprecated)]
    let _ = ring::default_provider().install_default();
    CryptoProvider::get_default()
        .cloned()
        .ok_or_else(|| SecurityError::Flags("no rustls crypto provider is installed".into()))
}

/// Every CERTIFICATE block of a PEM file; at least one.
fn certificates(pem: &[u8]) -> Result<Vec<CertificateDer<'static>>, String> {
    let certs = CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("not a PEM certificate file: {e}"))?;
    if certs.is_empty() {
        return Err("no CERTIFICATE block".into());
    }
    Ok(certs)
}

/// Paths of the TLS flags, checked for consistency.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TlsPaths {
    /// Certificate chain, PEM.
    pub cert: Option<PathBuf>,
    /// Private key, PEM.
    pub key: Option<PathBuf>,
    /// Client CA, PEM (mutual TLS).
    pub client_ca: Option<PathBuf>,
}

impl TlsPaths {
    /// Loads the material when a certificate is configured; `None` for plaintext.
    pub fn load(&self) -> Result<Option<TlsMaterial>, SecurityError> {
        match (&self.cert, &self.key) {
            (Some(cert), Some(key)) => TlsMaterial::load(cert, key, self.client_ca.as_deref()).map(Some),
            (None, None) if self.client_ca.is_some() => {
                Err(SecurityError::Flags("--tls-client-ca needs --tls-cert and --tls-key".into()))
            }
            (None, None) => Ok(None),
            _ => Err(SecurityError::Flags("--tls-cert and --tls-key go together".into())),
        }
    }
}
