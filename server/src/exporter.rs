//! The metrics listener: Prometheus text on `GET /metrics` and nothing else (404 for other
//! paths, 405 for other methods), HTTP/1.1, over TLS when the server has a certificate (with
//! the same client CA as gRPC, so mutual TLS covers it too).
//!
//! Connections are bounded ([`MAX_CONNECTIONS`]; more are closed at once), and so are the TLS
//! handshake and the wait for request headers, so idle or slow peers cannot pile up.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use http_body_util::Full;
use hyper::{Method, Request, Response, StatusCode, header};
use hyper_util::rt::{TokioIo, TokioTimer};
use metrics_exporter_prometheus::PrometheusHandle;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::sync::Semaphore;

use crate::security::{TlsMaterial, tls::HANDSHAKE_TIMEOUT, warn_if_exposed};

/// The one path served.
pub const METRICS_PATH: &str = "/metrics";
/// Connections served at once; Prometheus needs one per scraper.
pub const MAX_CONNECTIONS: usize = 32;
/// Longest wait for a request's headers.
const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// How often histograms are drained (what the exporter's own listener did for us).
const UPKEEP_INTERVAL: Duration = Duration::from_secs(5);
/// Content type of the Prometheus text format.
const TEXT_FORMAT: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Why the listener did not start.
#[derive(Debug, thiserror::Error)]
#[error("metrics listener on {addr}: {source}")]
pub struct ExporterError {
    addr: SocketAddr,
    #[source]
    source: std::io::Error,
}

/// A running metrics listener; dropping it stops it.
#[derive(Debug)]
pub struct MetricsListener {
    local_addr: SocketAddr,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl MetricsListener {
    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }
}

impl Drop for MetricsListener {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// Binds `addr` and serves `handle` on it, over TLS when `tls` is given. Needs a tokio runtime.
pub async fn serve(
    addr: SocketAddr,
    handle: PrometheusHandle,
    tls: Option<&TlsMaterial>,
) -> Result<MetricsListener, ExporterError> {
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|source| ExporterError { addr, source })?;
    let local_addr = listener.local_addr().map_err(|source| ExporterError { addr, source })?;
    warn_if_exposed("metrics", local_addr, tls.is_some(), None);
    let acceptor = tls.map(TlsMaterial::http1_acceptor);
    let upkeep = {
        let handle = handle.clone();
        tokio::spawn(async move {
            let mut every = tokio::time::interval(UPKEEP_INTERVAL);
            loop {
                every.tick().await;
                handle.run_upkeep();
            }
        })
    };
    let slots = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    let accept = tokio::spawn(async move {
        loop {
            let (stream, peer) = match listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    // Out of file descriptors and the like: back off instead of spinning.
                    tracing::warn!(error = %e, "metrics listener: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            };
            let Ok(slot) = Arc::clone(&slots).try_acquire_owned() else {
                tracing::debug!(%peer, "metrics listener: too many connections; closing");
                continue;
            };
            let handle = handle.clone();
            let acceptor = acceptor.clone();
            tokio::spawn(async move {
                let _slot = slot;
                match acceptor {
                    None => serve_connection(stream, handle).await,
                    Some(acceptor) => match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(stream)).await {
                        Ok(Ok(stream)) => serve_connection(stream, handle).await,
                        Ok(Err(e)) => tracing::debug!(%peer, error = %e, "metrics listener: TLS handshake failed"),
                        Err(_) => tracing::debug!(%peer, "metrics listener: TLS handshake timed out"),
                    },
                }
            });
        }
    });
    Ok(MetricsListener { local_addr, tasks: vec![accept, upkeep] })
}

async fn serve_connection<IO>(io: IO, handle: PrometheusHandle)
where
    IO: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let service = hyper::service::service_fn(move |request: Request<hyper::body::Incoming>| {
        let response = respond(request.method(), request.uri().path(), || handle.render());
        async move { Ok::<_, Infallible>(response) }
    });
    let connection = hyper::server::conn::http1::Builder::new()
        .timer(TokioTimer::new())
        .header_read_timeout(HEADER_READ_TIMEOUT)
        .serve_connection(TokioIo::new(io), service);
    if let Err(e) = connection.await {
        tracing::debug!(error = %e, "metrics listener: connection ended with an error");
    }
}

/// The answer to `method path`; `render` runs only for `GET /metrics`.
fn respond(method: &Method, path: &str, render: impl FnOnce() -> String) -> Response<Full<Bytes>> {
    let plain = |status: StatusCode, text: &'static str| {
        let mut r = Response::new(Full::new(Bytes::from_static(text.as_bytes())));
        *r.status_mut() = status;
        r.headers_mut().insert(header::CONTENT_TYPE, header::HeaderValue::from_static("text/plain; charset=utf-8"));
        r
    };
    if path != METRICS_PATH {
        return plain(StatusCode::NOT_FOUND, "not found: metrics are served at /metrics\n");
    }
    if method != Method::GET {
        let mut r = plain(StatusCode::METHOD_NOT_ALLOWED, "method not allowed: use GET\n");
        r.headers_mut().insert(header::ALLOW, header::HeaderValue::from_static("GET"));
        return r;
    }
    let mut r = Response::new(Full::new(Bytes::from(render())));
    r.headers_mut().insert(header::CONTENT_TYPE, header::HeaderValue::from_static(TEXT_FORMAT));
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_get_metrics_renders() {
        let ok = respond(&Method::GET, "/metrics", || "a4a_x 1\n".into());
        assert_eq!(ok.status(), StatusCode::OK);
        assert_eq!(ok.headers()[header::CONTENT_TYPE], TEXT_FORMAT);
        for path in ["/", "/metrics/", "/metricsx", "/other"] {
            let r = respond(&Method::GET, path, || panic!("rendered for {path}"));
            assert_eq!(r.status(), StatusCode::NOT_FOUND, "{path}");
        }
        for method in [Method::POST, Method::HEAD, Method::PUT, Method::DELETE] {
            let r = respond(&method, "/metrics", || panic!("rendered for {method}"));
            assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED, "{method}");
            assert_eq!(r.headers()[header::ALLOW], "GET");
        }
    }
}
