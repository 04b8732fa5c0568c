//! openpi-compatible WebSocket endpoint (`serve --openpi-addr`): openpi's `WebsocketClientPolicy`
//! and `ActionChunkBroker` talk to a4a unchanged (docs/openpi.md).
//!
//! A transport adapter only: each frame becomes the same `PredictRequest` a gRPC client would
//! send and goes through [`PolicyApi`]'s admission, queue and batcher, so one robot's socket never
//! blocks another's and every limit and metric applies. The protocol: on upgrade (any path) the
//! server sends the metadata frame (`{}`), then answers each binary msgpack frame with one binary
//! frame `{actions, policy_timing, server_timing}`; an error is a text frame followed by close
//! 1011. `GET /healthz` answers `OK`; other plain HTTP gets 426. The socket keeps being read
//! while a request runs, so pings are answered during long inferences.

pub mod keys;
pub mod msgpack;

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use a4a_models::Stage;
use a4a_proto::v1 as pb;
use a4a_proto::v1::policy_service_server::PolicyService;
use futures_util::{SinkExt, StreamExt};
use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::header::{self, HeaderValue};
use hyper::{Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpListener;
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Message, Utf8Bytes};
use tokio_util::sync::CancellationToken;

use crate::registry::Registry;
use crate::security::{self, AuthPolicy, SecurityOptions, TlsMaterial, tls::HANDSHAKE_TIMEOUT};
use crate::service::PolicyApi;
use keys::{KeyMap, Preset};
use msgpack::{NdArray, Out};

/// The gRPC method whose scope an openpi request needs (it is a Predict).
const PREDICT_PATH: &str = "/a4a.v1.PolicyService/Predict";
/// Close reason openpi's server sends after an error frame.
const ERROR_CLOSE_REASON: &str = "Internal server error. Traceback included in previous frame.";

/// Settings of the openpi endpoint.
#[derive(Debug, Clone)]
pub struct OpenpiOptions {
    /// Listen address.
    pub addr: SocketAddr,
    /// Model to serve; `None` picks the first action model.
    pub model: Option<String>,
    /// Observation layout of the clients.
    pub preset: Preset,
    /// `KEY=CAMERA` overrides of the preset's camera mapping.
    pub cameras: Vec<(String, String)>,
    /// Prompt for requests that carry none.
    pub default_prompt: String,
    /// Largest frame accepted, bytes.
    pub max_frame_bytes: usize,
}

/// Why the endpoint did not start.
#[derive(Debug, thiserror::Error)]
pub enum OpenpiError {
    /// Binding failed.
    #[error("openpi endpoint: cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
    /// The model or key mapping is not usable.
    #[error("openpi endpoint: {0}")]
    Config(String),
}

/// What every connection shares.
#[derive(Clone)]
struct Endpoint {
    api: PolicyApi,
    model: String,
    keys: KeyMap,
    max_frame_bytes: usize,
    shutdown: CancellationToken,
    auth: Option<Arc<AuthPolicy>>,
}

/// A bound endpoint, not yet accepting.
pub struct Bound {
    listener: TcpListener,
    endpoint: Endpoint,
    tls: Option<Arc<TlsMaterial>>,
}

impl Bound {
    /// The bound address (port 0 resolved).
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Accepts connections until `shutdown` is cancelled.
    pub async fn serve(self) {
        let Bound { listener, endpoint, tls } = self;
        let acceptor = tls.as_deref().map(TlsMaterial::http1_acceptor);
        loop {
            let accepted = tokio::select! {
                _ = endpoint.shutdown.cancelled() => break,
                accepted = listener.accept() => accepted,
            };
            let (stream, peer) = match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "openpi endpoint: accept failed");
                    continue;
                }
            };
            let _ = stream.set_nodelay(true);
            let endpoint = endpoint.clone();
            let acceptor = acceptor.clone();
            tokio::spawn(async move {
                match acceptor {
                    None => endpoint.connection(stream, peer).await,
                    Some(acceptor) => match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(stream)).await {
                        Ok(Ok(stream)) => endpoint.connection(stream, peer).await,
                        Ok(Err(e)) => tracing::debug!(%peer, error = %e, "openpi endpoint: TLS handshake failed"),
                        Err(_) => tracing::debug!(%peer, "openpi endpoint: TLS handshake timed out"),
                    },
                }
            });
        }
    }
}

/// Binds the endpoint for the model it serves (checked now, so a bad mapping fails the start).
/// TLS and tokens are the gRPC listener's: openpi's client sends `Authorization: Api-Key <token>`,
/// accepted as well as `Bearer <token>`, and the token needs the `predict` scope.
pub async fn bind(
    options: &OpenpiOptions,
    api: PolicyApi,
    registry: &Registry,
    security: &SecurityOptions,
    shutdown: CancellationToken,
) -> Result<Bound, OpenpiError> {
    let model = match &options.model {
        Some(name) => registry.get(name).map_err(|e| OpenpiError::Config(e.to_string()))?,
        None => registry
            .models()
            .into_iter()
            .find(|m| m.policy.spec().stage == Stage::Action)
            .ok_or_else(|| OpenpiError::Config("no action model is loaded".into()))?,
    };
    if model.policy.spec().stage != Stage::Action {
        return Err(OpenpiError::Config(format!("model {:?} is a stage-one (affordance) model", model.name)));
    }
    let cameras: Vec<String> = model.policy.spec().cameras.iter().map(|c| c.name.clone()).collect();
    let keys = KeyMap::new(options.preset, &cameras, &options.cameras, options.default_prompt.clone())
        .map_err(OpenpiError::Config)?;
    let listener =
        TcpListener::bind(options.addr).await.map_err(|source| OpenpiError::Bind { addr: options.addr, source })?;
    let local_addr = listener.local_addr().unwrap_or(options.addr);
    security::warn_if_exposed("openpi", local_addr, security.tls.is_some(), Some(security.auth.is_some()));
    tracing::info!(
        addr = %local_addr,
        model = %model.name,
        preset = ?options.preset,
        cameras = ?keys.cameras(),
        "openpi endpoint"
    );
    let endpoint = Endpoint {
        api,
        model: model.name.clone(),
        keys,
        max_frame_bytes: options.max_frame_bytes,
        shutdown,
        auth: security.auth.clone(),
    };
    Ok(Bound { listener, endpoint, tls: security.tls.clone() })
}

fn plain(status: StatusCode, body: &'static str) -> Response<Full<Bytes>> {
    let mut resp = Response::new(Full::new(Bytes::from_static(body.as_bytes())));
    *resp.status_mut() = status;
    let headers = resp.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; charset=utf-8"));
    headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
    resp
}

fn header_has(req: &Request<Incoming>, name: header::HeaderName, token: &str) -> bool {
    req.headers()
        .get_all(name)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.split(',').any(|t| t.trim().eq_ignore_ascii_case(token)))
}

/// openpi's `Api-Key <token>` as the `Bearer <token>` the token check reads.
fn bearer_headers(headers: &hyper::HeaderMap) -> hyper::HeaderMap {
    let mut out = hyper::HeaderMap::new();
    if let Some(v) = headers.get(header::AUTHORIZATION) {
        let bytes = v.as_bytes();
        let value = match bytes.split_at_checked(8) {
            Some((scheme, token)) if scheme.eq_ignore_ascii_case(b"api-key ") => {
                HeaderValue::from_bytes(&[b"Bearer ".as_slice(), token].concat()).unwrap_or_else(|_| v.clone())
            }
            _ => v.clone(),
        };
        out.insert(header::AUTHORIZATION, value);
    }
    out
}

impl Endpoint {
    async fn connection<IO>(self, io: IO, peer: SocketAddr)
    where
        IO: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
    {
        let service = hyper::service::service_fn(move |req| {
            let endpoint = self.clone();
            async move { Ok::<_, Infallible>(endpoint.http(req, peer)) }
        });
        let conn = hyper::server::conn::http1::Builder::new().serve_connection(TokioIo::new(io), service);
        if let Err(e) = conn.with_upgrades().await {
            tracing::debug!(%peer, error = %e, "openpi endpoint: connection ended");
        }
    }

    fn http(&self, mut req: Request<Incoming>, peer: SocketAddr) -> Response<Full<Bytes>> {
        // openpi: an exact match on the path; "/healthz?x=1" is not the health route. Liveness
        // only, and open like gRPC health can be.
        if req.uri().path() == "/healthz" && req.uri().query().is_none() {
            return plain(StatusCode::OK, "OK\n");
        }
        if let Some(auth) = &self.auth
            && let Err(refusal) = auth.check(PREDICT_PATH, &bearer_headers(req.headers()))
        {
            ::metrics::counter!(crate::metrics::AUTH_REFUSED, "reason" => refusal.reason()).increment(1);
            let status = match refusal {
                security::auth::Refusal::Scope(_) => StatusCode::FORBIDDEN,
                _ => StatusCode::UNAUTHORIZED,
            };
            return plain(status, "authorization: send `Authorization: Api-Key <token>` with scope predict\n");
        }
        let upgrade = header_has(&req, header::CONNECTION, "upgrade") && header_has(&req, header::UPGRADE, "websocket");
        let key = req.headers().get(header::SEC_WEBSOCKET_KEY).cloned();
        let (true, Some(key)) = (upgrade, key) else {
            return plain(StatusCode::UPGRADE_REQUIRED, "Upgrade Required\n");
        };
        if req.headers().get(header::SEC_WEBSOCKET_VERSION).and_then(|v| v.to_str().ok()) != Some("13") {
            return plain(StatusCode::BAD_REQUEST, "Unsupported WebSocket version\n");
        }
        let endpoint = self.clone();
        let on_upgrade = hyper::upgrade::on(&mut req);
        tokio::spawn(async move {
            match on_upgrade.await {
                Ok(upgraded) => {
                    let config = WebSocketConfig::default()
                        .max_message_size(Some(endpoint.max_frame_bytes))
                        .max_frame_size(Some(endpoint.max_frame_bytes));
                    let ws = WebSocketStream::from_raw_socket(TokioIo::new(upgraded), Role::Server, Some(config)).await;
                    endpoint.session(ws, peer).await;
                }
                Err(e) => tracing::debug!(%peer, error = %e, "openpi endpoint: upgrade failed"),
            }
        });
        let mut resp = Response::new(Full::new(Bytes::new()));
        *resp.status_mut() = StatusCode::SWITCHING_PROTOCOLS;
        let headers = resp.headers_mut();
        headers.insert(header::CONNECTION, HeaderValue::from_static("Upgrade"));
        headers.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
        if let Ok(accept) = HeaderValue::from_str(&derive_accept_key(key.as_bytes())) {
            headers.insert(header::SEC_WEBSOCKET_ACCEPT, accept);
        }
        resp
    }

    /// One client: metadata first, then strict request/response until either side closes.
    async fn session<S>(&self, mut ws: WebSocketStream<S>, peer: SocketAddr)
    where
        S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
    {
        ::metrics::gauge!(crate::metrics::OPENPI_CONNECTIONS).increment(1.0);
        tracing::debug!(%peer, "openpi client connected");
        if ws.send(Message::binary(msgpack::encode(&Out::Map(vec![])))).await.is_err() {
            ::metrics::gauge!(crate::metrics::OPENPI_CONNECTIONS).decrement(1.0);
            return;
        }
        let mut prev_total_ms: Option<f64> = None;
        let mut pending: Option<Bytes> = None;
        'frames: loop {
            let frame = match pending.take() {
                Some(f) => f,
                None => {
                    let next = tokio::select! {
                        _ = self.shutdown.cancelled() => break,
                        next = ws.next() => next,
                    };
                    match next {
                        Some(Ok(Message::Binary(b))) => b,
                        Some(Ok(Message::Text(_))) => {
                            self.fail(&mut ws, "requests must be binary msgpack frames").await;
                            break;
                        }
                        Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                        Some(Ok(_)) => continue, // pings are answered by the stream itself
                    }
                }
            };
            let received = Instant::now();
            let infer = self.infer(&frame);
            tokio::pin!(infer);
            // Keep reading while the request runs: pongs go out, a close cancels the request.
            let result = loop {
                tokio::select! {
                    r = &mut infer => break r,
                    next = ws.next(), if pending.is_none() => match next {
                        Some(Ok(Message::Binary(b))) => pending = Some(b), // lockstep violation: answered in order
                        Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break 'frames,
                        Some(Ok(_)) => {}
                    },
                }
            };
            match result {
                Ok((chunk, inference_ms)) => {
                    let total_ms = received.elapsed().as_secs_f64() * 1e3;
                    let mut server_timing = vec![("infer_ms".to_string(), Out::F64(total_ms))];
                    if let Some(prev) = prev_total_ms {
                        server_timing.push(("prev_total_ms".to_string(), Out::F64(prev)));
                    }
                    let reply = Out::Map(vec![
                        ("actions".into(), Out::Array(chunk)),
                        ("policy_timing".into(), Out::Map(vec![("infer_ms".into(), Out::F64(inference_ms))])),
                        ("server_timing".into(), Out::Map(server_timing)),
                    ]);
                    if ws.send(Message::binary(msgpack::encode(&reply))).await.is_err() {
                        break;
                    }
                    prev_total_ms = Some(received.elapsed().as_secs_f64() * 1e3);
                }
                Err(message) => {
                    tracing::debug!(%peer, error = %message, "openpi request failed");
                    self.fail(&mut ws, &message).await;
                    break;
                }
            }
        }
        ::metrics::gauge!(crate::metrics::OPENPI_CONNECTIONS).decrement(1.0);
        tracing::debug!(%peer, "openpi client disconnected");
    }

    /// openpi's error path: the message as a text frame, then close 1011.
    async fn fail<S>(&self, ws: &mut WebSocketStream<S>, message: &str)
    where
        S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
    {
        let _ = ws.send(Message::text(message.to_string())).await;
        let close = CloseFrame { code: CloseCode::Error, reason: Utf8Bytes::from_static(ERROR_CLOSE_REASON) };
        let _ = ws.close(Some(close)).await;
    }

    /// One frame through the policy service: (actions, model milliseconds) or the error text.
    async fn infer(&self, frame: &[u8]) -> Result<(NdArray, f64), String> {
        let obj = msgpack::decode(frame).map_err(|e| format!("INVALID_ARGUMENT: {e}"))?;
        let observation = self.keys.observation(&obj).map_err(|e| format!("INVALID_ARGUMENT: {e}"))?;
        let request =
            pb::PredictRequest { model: self.model.clone(), observation: Some(observation), ..Default::default() };
        let response = self
            .api
            .predict(tonic::Request::new(request))
            .await
            .map_err(|s| format!("{}: {}", a4a_proto::code_name(s.code()), s.message()))?
            .into_inner();
        let chunk = response.chunk.ok_or("INTERNAL: the model returned no chunk")?;
        let inference_ms = response.timing.map_or(0.0, |t| t.inference_us as f64 / 1e3);
        Ok((NdArray::f32(vec![chunk.steps as usize, chunk.dim as usize], &chunk.values), inference_ms))
    }
}
