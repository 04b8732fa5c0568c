//! Client for the `a4a.v1` policy API, for robots, simulators and evaluators.
//!
//! ```no_run
//! # async fn run() -> Result<(), a4a_client::ClientError> {
//! use a4a_client::{Client, Observation};
//! let client = Client::connect("http://127.0.0.1:50051").await?;
//! let info = client.model_info("pi0_tiny").await?;
//! let obs = Observation::new()
//!     .rgb8("image", 224, 224, vec![0u8; 224 * 224 * 3])
//!     .state(vec![0.0; info.state_dim as usize])
//!     .instruction("pick up the cube");
//! let chunk = client.predict("pi0_tiny", obs).await?;
//! println!("{} steps of {} values", chunk.steps, chunk.dim);
//! # Ok(()) }
//! ```
//!
//! [`Session`] is a robot's control session: it owns the control clock, merges chunks by
//! absolute step and asks for real-time chunking; [`ActionQueue`] turns unary chunks into one
//! action per control tick; [`Client::predict_affordance`]
//! asks a stage-one model for point tracks and fitted rigid motions; [`blocking::Client`] wraps
//! everything for callers without an async runtime.
//!
//! A server with TLS and bearer tokens takes [`ConnectOptions`]:
//!
//! ```no_run
//! # async fn run() -> Result<(), a4a_client::ClientError> {
//! use a4a_client::{Client, ConnectOptions};
//! let options = ConnectOptions::new()
//!     .ca_certificate(std::fs::read("ca.pem").unwrap())
//!     .client_identity(std::fs::read("robot.pem").unwrap(), std::fs::read("robot.key").unwrap())
//!     .bearer_token(std::env::var("A4A_TOKEN").unwrap());
//! let client = Client::connect_with("https://policy.lab:50051", &options).await?;
//! # Ok(()) }
//! ```
//!
//! Several replicas, with retries of the idempotent unary calls ([`RetryPolicy`]) and
//! round-robin over the endpoints, leaving one out for a while after it answered UNAVAILABLE:
//!
//! ```no_run
//! # async fn run() -> Result<(), a4a_client::ClientError> {
//! use a4a_client::{Client, ConnectOptions, RetryPolicy};
//! let options = ConnectOptions::new().retry(RetryPolicy::new(4));
//! let client = Client::connect_many(["http://10.0.0.1:50051", "http://10.0.0.2:50051"], &options)?;
//! let models = client.list_models().await?;
//! # Ok(()) }
//! ```

use std::collections::VecDeque;
use std::future::Future;
use std::io::Cursor;
use std::sync::Arc;
use std::time::{Duration, Instant};

use a4a_proto::v1 as pb;
use a4a_proto::v1::policy_service_client::PolicyServiceClient;
use tonic::metadata::AsciiMetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

mod affordance;
pub mod blocking;
pub mod retry;
pub mod session;

pub use a4a_proto::v1::{ModelInfo, Timing};
pub use affordance::{Affordance, AffordanceOptions, PointQuery, PointTracks, RigidMotion};
pub use retry::RetryPolicy;
pub use session::{Session, SessionOptions};

/// Largest message the client sends or accepts (matches the server default).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// JPEG quality of [`Observation::jpeg_from`].
pub const DEFAULT_JPEG_QUALITY: u8 = 90;

/// What can go wrong talking to a server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The endpoint is not a valid URI.
    #[error("invalid endpoint {0:?}")]
    InvalidEndpoint(String),
    /// Connecting failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The server answered with an error status.
    #[error("{}: {}", a4a_proto::code_name(.0.code()), .0.message())]
    Status(#[from] tonic::Status),
    /// The server's answer is not what the API promises.
    #[error("invalid response: {0}")]
    InvalidResponse(String),
    /// The request cannot be built (checked before sending).
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    /// Encoding an image failed.
    #[error("image: {0}")]
    Image(#[from] image::ImageError),
    /// The blocking client could not start its runtime.
    #[error("runtime: {0}")]
    Runtime(std::io::Error),
}

impl ClientError {
    /// The gRPC status code, for errors the server sent.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            ClientError::Status(s) => Some(s.code()),
            _ => None,
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// An observation under construction: camera images, state, instruction.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    inner: pb::Observation,
}

impl Observation {
    /// An empty observation.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds camera `name` as raw RGB8 pixels, row-major height × width × 3.
    pub fn rgb8(mut self, name: impl Into<String>, width: u32, height: u32, data: impl Into<Vec<u8>>) -> Self {
        let image = pb::Image { data: data.into(), encoding: pb::ImageEncoding::Rgb8 as i32, width, height };
        self.inner.images.insert(name.into(), image);
        self
    }

    /// Adds camera `name` from an `image` crate RGB buffer (sent raw).
    pub fn image(self, name: impl Into<String>, image: &image::RgbImage) -> Self {
        let (w, h) = image.dimensions();
        self.rgb8(name, w, h, image.as_raw().clone())
    }

    /// Adds camera `name` from any `image` crate image (converted to RGB8, sent raw).
    pub fn dynamic_image(self, name: impl Into<String>, image: &image::DynamicImage) -> Self {
        self.image(name, &image.to_rgb8())
    }

    /// Adds camera `name` as JPEG file bytes.
    pub fn jpeg(self, name: impl Into<String>, bytes: impl Into<Vec<u8>>) -> Self {
        self.encoded(name, pb::ImageEncoding::Jpeg, bytes.into())
    }

    /// Adds camera `name` as PNG file bytes.
    pub fn png(self, name: impl Into<String>, bytes: impl Into<Vec<u8>>) -> Self {
        self.encoded(name, pb::ImageEncoding::Png, bytes.into())
    }

    /// Adds camera `name`, JPEG-compressed here at `quality` (1–100) to save bandwidth.
    pub fn jpeg_from(self, name: impl Into<String>, image: &image::RgbImage, quality: u8) -> Result<Self> {
        let mut out = Cursor::new(Vec::new());
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality).encode_image(image)?;
        Ok(self.jpeg(name, out.into_inner()))
    }

    fn encoded(mut self, name: impl Into<String>, encoding: pb::ImageEncoding, data: Vec<u8>) -> Self {
        let image = pb::Image { data, encoding: encoding as i32, width: 0, height: 0 };
        self.inner.images.insert(name.into(), image);
        self
    }

    /// Sets the proprioceptive state, robot units.
    pub fn state(mut self, state: impl Into<Vec<f32>>) -> Self {
        self.inner.state = state.into();
        self
    }

    /// Sets the instruction.
    pub fn instruction(mut self, text: impl Into<String>) -> Self {
        self.inner.instruction = text.into();
        self
    }

    /// Appends an earlier frame (oldest first), for models with an observation window.
    pub fn history_frame(mut self, frame: Observation) -> Self {
        self.inner.history.push(pb::Frame { images: frame.inner.images, state: frame.inner.state });
        self
    }

    /// The protobuf message.
    pub fn into_proto(self) -> pb::Observation {
        self.inner
    }

    /// The protobuf message, borrowed.
    pub fn as_proto(&self) -> &pb::Observation {
        &self.inner
    }
}

impl From<Observation> for pb::Observation {
    fn from(o: Observation) -> Self {
        o.inner
    }
}

/// Per-request options of `predict`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PredictOptions {
    /// Seed of the server's noise generator (reproducible chunks).
    pub seed: Option<u64>,
    /// Explicit noise `(shape, values)`; overrides `seed`.
    pub noise: Option<(Vec<u32>, Vec<f32>)>,
    /// Denoising steps; `None` uses the model default.
    pub num_steps: Option<u32>,
    /// Dataset statistics key for un-normalisation.
    pub unnorm_key: Option<String>,
    /// Deadline of the call (sent as `grpc-timeout`).
    pub timeout: Option<Duration>,
}

impl PredictOptions {
    /// Options with only a seed.
    pub fn seeded(seed: u64) -> Self {
        PredictOptions { seed: Some(seed), ..Default::default() }
    }

    /// The `PredictRequest` for `model` and `observation`.
    pub fn request(&self, model: &str, observation: Observation) -> pb::PredictRequest {
        let sampling =
            (self.seed.is_some() || self.noise.is_some() || self.num_steps.is_some()).then(|| pb::Sampling {
                seed: self.seed,
                noise: self.noise.clone().map(|(shape, values)| pb::Tensor { shape, values }),
                num_steps: self.num_steps.unwrap_or(0),
            });
        pb::PredictRequest {
            model: model.to_string(),
            observation: Some(observation.into_proto()),
            sampling,
            unnorm_key: self.unnorm_key.clone().unwrap_or_default(),
        }
    }

    fn wrap<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        if let Some(t) = self.timeout {
            request.set_timeout(t);
        }
        request
    }
}

/// An action chunk in robot units.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// Number of actions.
    pub steps: usize,
    /// Values per action.
    pub dim: usize,
    /// `steps * dim` values, row-major.
    pub values: Vec<f32>,
    /// Token ids, `steps * dim` (token models only; empty otherwise).
    pub tokens: Vec<i64>,
}

impl ActionChunk {
    /// Checks the wire chunk's shape.
    pub fn from_proto(c: pb::ActionChunk) -> Result<Self> {
        let (steps, dim) = (c.steps as usize, c.dim as usize);
        if c.values.len() != steps * dim {
            return Err(ClientError::InvalidResponse(format!("chunk of {steps}x{dim} has {} values", c.values.len())));
        }
        Ok(ActionChunk { steps, dim, values: c.values, tokens: c.tokens })
    }

    /// Action `i`; panics if `i >= steps`, like slice indexing.
    pub fn step(&self, i: usize) -> &[f32] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }

    /// The actions in order.
    pub fn iter_steps(&self) -> impl Iterator<Item = &[f32]> {
        self.values.chunks_exact(self.dim.max(1))
    }
}

/// A chunk with the server's timing breakdown.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// The actions.
    pub chunk: ActionChunk,
    /// Where the time went, measured by the server.
    pub timing: Timing,
}

/// One event of a `predict_stream`.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamEvent {
    /// A finished action.
    Step {
        /// Index in the chunk.
        index: usize,
        /// The action, robot units.
        action: Vec<f32>,
        /// Token ids (token models).
        tokens: Vec<i64>,
        /// Since the server received the request.
        elapsed: Duration,
    },
    /// Autoregressive progress.
    Progress {
        /// Step being decoded.
        step: usize,
        /// Dimension decoded.
        dim: usize,
        /// Its token id.
        token: i64,
        /// Its value.
        value: f32,
    },
    /// The stream is complete.
    Done(Timing),
}

/// A `PredictStream` call in progress.
pub struct PredictStream {
    inner: tonic::Streaming<pb::PredictStreamResponse>,
    done: Option<Timing>,
    finished: bool,
}

impl PredictStream {
    /// The next event; `None` after [`StreamEvent::Done`].
    pub async fn next(&mut self) -> Result<Option<StreamEvent>> {
        if let Some(timing) = self.done.take() {
            self.finished = true;
            return Ok(Some(StreamEvent::Done(timing)));
        }
        if self.finished {
            return Ok(None);
        }
        let Some(msg) = self.inner.message().await? else {
            return Err(ClientError::InvalidResponse("the stream ended without timing".into()));
        };
        self.done = msg.timing;
        let elapsed = Duration::from_micros(msg.elapsed_us);
        use pb::predict_stream_response::Event;
        Ok(Some(match msg.event {
            Some(Event::Step(s)) => {
                StreamEvent::Step { index: s.index as usize, action: s.action, tokens: s.tokens, elapsed }
            }
            Some(Event::Progress(p)) => {
                StreamEvent::Progress { step: p.step as usize, dim: p.dim as usize, token: p.token, value: p.value }
            }
            None => match self.done.take() {
                Some(timing) => {
                    self.finished = true;
                    StreamEvent::Done(timing)
                }
                None => return Err(ClientError::InvalidResponse("a stream message without an event".into())),
            },
        }))
    }

    /// Reads the whole stream into one chunk (steps in index order).
    pub async fn collect(mut self) -> Result<Prediction> {
        let mut steps: Vec<(usize, Vec<f32>, Vec<i64>)> = Vec::new();
        loop {
            match self.next().await? {
                Some(StreamEvent::Step { index, action, tokens, .. }) => steps.push((index, action, tokens)),
                Some(StreamEvent::Progress { .. }) => {}
                Some(StreamEvent::Done(timing)) => {
                    steps.sort_by_key(|s| s.0);
                    if steps.iter().enumerate().any(|(i, s)| s.0 != i) {
                        return Err(ClientError::InvalidResponse("streamed step indices are not 0..n".into()));
                    }
                    let dim = steps.first().map_or(0, |s| s.1.len());
                    if steps.iter().any(|s| s.1.len() != dim) {
                        return Err(ClientError::InvalidResponse("streamed steps differ in length".into()));
                    }
                    let chunk = ActionChunk {
                        steps: steps.len(),
                        dim,
                        values: steps.iter().flat_map(|s| s.1.iter().copied()).collect(),
                        tokens: steps.iter().flat_map(|s| s.2.iter().copied()).collect(),
                    };
                    return Ok(Prediction { chunk, timing });
                }
                None => return Err(ClientError::InvalidResponse("the stream ended without timing".into())),
            }
        }
    }
}

/// How to reach a server that has TLS, mutual TLS or bearer tokens (docs/operations.md,
/// "Security"). Any TLS setting makes a bare `host:port` endpoint mean `https://`.
#[derive(Clone, Default)]
pub struct ConnectOptions {
    ca_pem: Option<Vec<u8>>,
    identity: Option<(Vec<u8>, Vec<u8>)>,
    domain: Option<String>,
    token: Option<String>,
    retry: RetryPolicy,
    ejection: Option<Duration>,
}

impl std::fmt::Debug for ConnectOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ConnectOptions")
            .field("ca_certificate", &self.ca_pem.is_some())
            .field("client_identity", &self.identity.is_some())
            .field("domain_name", &self.domain)
            .field("bearer_token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("retry", &self.retry)
            .field("ejection", &self.ejection)
            .finish()
    }
}

impl ConnectOptions {
    /// No TLS, no token (what [`Client::connect`] uses).
    pub fn new() -> Self {
        Self::default()
    }

    /// The CA certificate(s), PEM, that the server's certificate must chain to. Needed for
    /// every `https://` endpoint: this crate carries no system trust store.
    pub fn ca_certificate(mut self, pem: impl Into<Vec<u8>>) -> Self {
        self.ca_pem = Some(pem.into());
        self
    }

    /// This client's certificate chain and private key, PEM, for servers with mutual TLS.
    pub fn client_identity(mut self, cert_pem: impl Into<Vec<u8>>, key_pem: impl Into<Vec<u8>>) -> Self {
        self.identity = Some((cert_pem.into(), key_pem.into()));
        self
    }

    /// The name the server's certificate must carry, when it differs from the endpoint's host
    /// (e.g. connecting by IP address).
    pub fn domain_name(mut self, name: impl Into<String>) -> Self {
        self.domain = Some(name.into());
        self
    }

    /// Sends `authorization: Bearer <token>` with every call.
    pub fn bearer_token(mut self, token: impl Into<String>) -> Self {
        self.token = Some(token.into());
        self
    }

    /// Retries idempotent unary calls by `policy` (default: no retries).
    pub fn retry(mut self, policy: RetryPolicy) -> Self {
        self.retry = policy;
        self
    }

    /// How long an endpoint that answered UNAVAILABLE (or lost its connection) stays out of the
    /// rotation of a client with several endpoints (default 5 s).
    pub fn ejection(mut self, cool_down: Duration) -> Self {
        self.ejection = Some(cool_down);
        self
    }

    fn uses_tls(&self) -> bool {
        self.ca_pem.is_some() || self.identity.is_some() || self.domain.is_some()
    }

    fn tls_config(&self) -> Result<ClientTlsConfig> {
        let ca = self.ca_pem.as_ref().ok_or_else(|| {
            ClientError::InvalidRequest(
                "an https:// endpoint needs ConnectOptions::ca_certificate (no system trust store is built in)".into(),
            )
        })?;
        let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        if let Some((cert, key)) = &self.identity {
            config = config.identity(Identity::from_pem(cert, key));
        }
        if let Some(domain) = &self.domain {
            config = config.domain_name(domain.clone());
        }
        Ok(config)
    }
}

/// Per-call credentials: adds the bearer token, if any, to every request's metadata.
#[derive(Clone, Default)]
pub struct Credentials {
    authorization: Option<AsciiMetadataValue>,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.authorization.is_some() { "Credentials(bearer <redacted>)" } else { "Credentials(none)" })
    }
}

impl Credentials {
    /// Sends `authorization: Bearer <token>`; the token must be a valid header value.
    pub fn bearer(token: &str) -> Result<Self> {
        let mut value: AsciiMetadataValue = format!("Bearer {}", token.trim())
            .parse()
            .map_err(|_| ClientError::InvalidRequest("bearer token: not a valid header value".into()))?;
        // Kept out of HTTP/2 header compression tables (and their side channels).
        value.set_sensitive(true);
        Ok(Credentials { authorization: Some(value) })
    }
}

impl tonic::service::Interceptor for Credentials {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.authorization {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The service under every call: the channel, with [`Credentials`] added to each request.
pub type Transport = InterceptedService<Channel, Credentials>;

/// A unary call's outcome with what it took: used by load generators and by callers that
/// want to see the retries.
#[derive(Debug)]
pub struct Attempted<T> {
    /// The answer, or the last attempt's error.
    pub result: Result<T>,
    /// Attempts made (1 when the first one answered).
    pub attempts: u32,
    /// The codes of the attempts that failed and were retried, in order.
    pub retried: Vec<tonic::Code>,
}

/// The endpoints of a client and the picker between them.
struct Pool {
    endpoints: Vec<(String, PolicyServiceClient<Transport>)>,
    picker: retry::Picker,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool").field("endpoints", &self.endpoints.iter().map(|e| &e.0).collect::<Vec<_>>()).finish()
    }
}

fn stub(channel: Channel, credentials: Credentials) -> PolicyServiceClient<Transport> {
    PolicyServiceClient::with_interceptor(channel, credentials)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// A connection to one a4a server, or to several replicas (round-robin with ejection; see
/// [`retry`]). Cheap to clone; clones share the HTTP/2 connections.
#[derive(Debug, Clone)]
pub struct Client {
    pool: Arc<Pool>,
    retry: RetryPolicy,
}

impl Client {
    /// Connects to `endpoint` (`http://host:port`; a bare `host:port` means plain HTTP/2).
    pub async fn connect(endpoint: impl Into<String>) -> Result<Self> {
        Self::connect_with(endpoint, &ConnectOptions::default()).await
    }

    /// Connects to `endpoint` with TLS and/or a bearer token (`https://host:port` for TLS;
    /// a bare `host:port` means `https://` when `options` has TLS settings).
    pub async fn connect_with(endpoint: impl Into<String>, options: &ConnectOptions) -> Result<Self> {
        let (uri, endpoint) = Self::endpoint(endpoint.into(), options)?;
        let channel = endpoint.connect().await?;
        Self::from_channels(vec![(uri, channel)], options)
    }

    /// A client over several replicas of one deployment, each `http(s)://host:port`: calls go
    /// round-robin, an endpoint that answers UNAVAILABLE sits out its cool-down
    /// ([`ConnectOptions::ejection`]), and with [`ConnectOptions::retry`] a failed idempotent
    /// call is retried on the next endpoint. Connections are made on first use, so a replica
    /// that is down now does not fail this call.
    pub fn connect_many<I, S>(endpoints: I, options: &ConnectOptions) -> Result<Self>
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        let mut channels = Vec::new();
        for e in endpoints {
            let (uri, endpoint) = Self::endpoint(e.into(), options)?;
            channels.push((uri, endpoint.connect_lazy()));
        }
        if channels.is_empty() {
            return Err(ClientError::InvalidEndpoint("no endpoint given".into()));
        }
        Self::from_channels(channels, options)
    }

    fn endpoint(mut uri: String, options: &ConnectOptions) -> Result<(String, Endpoint)> {
        if !uri.contains("://") {
            let scheme = if options.uses_tls() { "https" } else { "http" };
            uri = format!("{scheme}://{uri}");
        }
        let mut endpoint = Endpoint::from_shared(uri.clone()).map_err(|_| ClientError::InvalidEndpoint(uri.clone()))?;
        match endpoint.uri().scheme_str() {
            Some("https") => endpoint = endpoint.tls_config(options.tls_config()?)?,
            _ if options.uses_tls() => {
                return Err(ClientError::InvalidEndpoint(format!("{uri}: TLS settings need an https:// endpoint")));
            }
            _ => {}
        }
        Ok((uri, endpoint.tcp_nodelay(true)))
    }

    fn from_channels(channels: Vec<(String, Channel)>, options: &ConnectOptions) -> Result<Self> {
        let credentials = options.token.as_deref().map(Credentials::bearer).transpose()?.unwrap_or_default();
        let picker = retry::Picker::new(channels.len(), options.ejection.unwrap_or(retry::DEFAULT_EJECTION));
        let endpoints = channels.into_iter().map(|(uri, c)| (uri, stub(c, credentials.clone()))).collect();
        Ok(Client { pool: Arc::new(Pool { endpoints, picker }), retry: options.retry.clone() })
    }

    /// A client over an existing channel (custom TLS, load balancing), without a token.
    pub fn from_channel(channel: Channel) -> Self {
        Self::with_credentials(channel, Credentials::default())
    }

    /// A client over an existing channel that sends `credentials` with every call.
    pub fn with_credentials(channel: Channel, credentials: Credentials) -> Self {
        let pool = Pool {
            endpoints: vec![(String::new(), stub(channel, credentials))],
            picker: retry::Picker::new(1, retry::DEFAULT_EJECTION),
        };
        Client { pool: Arc::new(pool), retry: RetryPolicy::default() }
    }

    /// The same client with another retry policy.
    pub fn with_retry(mut self, policy: RetryPolicy) -> Self {
        self.retry = policy;
        self
    }

    /// The retry policy.
    pub fn retry_policy(&self) -> &RetryPolicy {
        &self.retry
    }

    /// The endpoints, in order (empty strings for clients made from a channel).
    pub fn endpoints(&self) -> Vec<String> {
        self.pool.endpoints.iter().map(|e| e.0.clone()).collect()
    }

    /// The generated stub of the next endpoint, for calls this wrapper does not cover (these
    /// are not retried).
    pub fn raw(&self) -> PolicyServiceClient<Transport> {
        let i = self.pool.picker.pick(Instant::now());
        self.pool.endpoints[i].1.clone()
    }

    /// Runs an idempotent unary call by the retry policy; `timeout` is each attempt's
    /// `grpc-timeout`, capped by what is left of the policy's deadline.
    pub async fn call_idempotent<M, R, F, Fut>(&self, message: M, timeout: Option<Duration>, call: F) -> Attempted<R>
    where
        M: Clone,
        F: Fn(PolicyServiceClient<Transport>, tonic::Request<M>) -> Fut,
        Fut: Future<Output = Result<tonic::Response<R>, tonic::Status>>,
    {
        let policy = &self.retry;
        let started = Instant::now();
        let deadline = policy.deadline.and_then(|d| started.checked_add(d));
        let mut retried = Vec::new();
        let mut attempt = 1;
        loop {
            let now = Instant::now();
            let i = self.pool.picker.pick(now);
            let mut request = tonic::Request::new(message.clone());
            let left = deadline.map(|d| d.saturating_duration_since(now));
            if let Some(t) = [timeout, left].into_iter().flatten().min() {
                request.set_timeout(t);
            }
            let status = match call(self.pool.endpoints[i].1.clone(), request).await {
                Ok(response) => {
                    self.pool.picker.restore(i);
                    return Attempted { result: Ok(response.into_inner()), attempts: attempt, retried };
                }
                Err(status) => status,
            };
            let failure = policy.classify(&status);
            if failure.ejects() && self.pool.endpoints.len() > 1 {
                self.pool.picker.eject(i, Instant::now());
            }
            let pause = policy.backoff(attempt, retry::unit_sample());
            let out_of_time = deadline.is_some_and(|d| Instant::now() + pause >= d);
            if !failure.retryable() || attempt >= policy.max_attempts || out_of_time {
                return Attempted { result: Err(status.into()), attempts: attempt, retried };
            }
            retried.push(status.code());
            tokio::time::sleep(pause).await;
            attempt += 1;
        }
    }

    /// The served models.
    pub async fn list_models(&self) -> Result<Vec<ModelInfo>> {
        let call = |mut stub: PolicyServiceClient<Transport>, r: tonic::Request<pb::ListModelsRequest>| async move {
            stub.list_models(r).await
        };
        Ok(self.call_idempotent(pb::ListModelsRequest {}, None, call).await.result?.models)
    }

    /// One model's description.
    pub async fn model_info(&self, name: &str) -> Result<ModelInfo> {
        let call = |mut stub: PolicyServiceClient<Transport>, r: tonic::Request<pb::GetModelRequest>| async move {
            stub.get_model(r).await
        };
        self.call_idempotent(pb::GetModelRequest { name: name.to_string() }, None, call).await.result
    }

    /// One action chunk for `observation`.
    pub async fn predict(&self, model: &str, observation: Observation) -> Result<ActionChunk> {
        Ok(self.predict_with(model, observation, &PredictOptions::default()).await?.chunk)
    }

    /// One action chunk with its timing, with per-request options.
    pub async fn predict_with(
        &self,
        model: &str,
        observation: Observation,
        options: &PredictOptions,
    ) -> Result<Prediction> {
        let response = self.predict_request(options.request(model, observation), options.timeout).await.result?;
        let chunk = response.chunk.ok_or_else(|| ClientError::InvalidResponse("no chunk".into()))?;
        let timing = response.timing.ok_or_else(|| ClientError::InvalidResponse("no timing".into()))?;
        Ok(Prediction { chunk: ActionChunk::from_proto(chunk)?, timing })
    }

    /// `Predict` with a hand-built wire request, retried by the policy, with its attempts.
    pub async fn predict_request(
        &self,
        request: pb::PredictRequest,
        timeout: Option<Duration>,
    ) -> Attempted<pb::PredictResponse> {
        let call = |mut stub: PolicyServiceClient<Transport>, r: tonic::Request<pb::PredictRequest>| async move {
            stub.predict(r).await
        };
        self.call_idempotent(request, timeout, call).await
    }

    /// The chunk step by step, as the server produces it. Never retried: the caller may act
    /// on a step before the stream fails.
    pub async fn predict_stream(
        &self,
        model: &str,
        observation: Observation,
        options: &PredictOptions,
    ) -> Result<PredictStream> {
        let request = options.wrap(options.request(model, observation));
        let inner = self.raw().predict_stream(request).await?.into_inner();
        Ok(PredictStream { inner, done: None, finished: false })
    }

    /// `PredictAffordance` with a hand-built wire request (see
    /// [`Client::predict_affordance`] for the typed call), retried by the policy.
    pub async fn predict_affordance_raw(&self, request: pb::AffordanceRequest) -> Result<pb::AffordanceResponse> {
        let call = |mut stub: PolicyServiceClient<Transport>, r: tonic::Request<pb::AffordanceRequest>| async move {
            stub.predict_affordance(r).await
        };
        self.call_idempotent(request, None, call).await.result
    }
}

/// The control tick at which an observation was taken (see [`ActionQueue::request_sent`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick(u64);

/// Hands out one action per control tick from the latest chunk and says when to ask for the
/// next one, so that a fixed-rate loop never waits on the network.
///
/// Call [`ActionQueue::pop`] exactly once per control tick. When [`ActionQueue::should_request`]
/// says so, take an observation, call [`ActionQueue::request_sent`], and hand its [`Tick`] to
/// [`ActionQueue::receive`] with the answer: the steps that elapsed while the request was in
/// flight are skipped, the rest replace the queue.
#[derive(Debug, Clone)]
pub struct ActionQueue {
    queue: VecDeque<Vec<f32>>,
    refill_at: usize,
    tick: u64,
    in_flight: bool,
}

impl ActionQueue {
    /// A queue that asks for a new chunk once `refill_at` or fewer actions remain.
    pub fn new(refill_at: usize) -> Self {
        ActionQueue { queue: VecDeque::new(), refill_at, tick: 0, in_flight: false }
    }

    /// The action for this tick, if any, and advances the tick.
    pub fn pop(&mut self) -> Option<Vec<f32>> {
        self.tick += 1;
        self.queue.pop_front()
    }

    /// Actions left.
    pub fn len(&self) -> usize {
        self.queue.len()
    }

    /// Whether no action is left.
    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    /// Whether to send the next observation now.
    pub fn should_request(&self) -> bool {
        !self.in_flight && self.queue.len() <= self.refill_at
    }

    /// Marks a request as sent; its observation was taken at the returned tick.
    pub fn request_sent(&mut self) -> Tick {
        self.in_flight = true;
        Tick(self.tick)
    }

    /// Marks a request as failed, so that the next tick asks again.
    pub fn request_failed(&mut self) {
        self.in_flight = false;
    }

    /// Takes the chunk answering the observation of tick `at`.
    pub fn receive(&mut self, chunk: &ActionChunk, at: Tick) {
        self.in_flight = false;
        let elapsed = usize::try_from(self.tick.saturating_sub(at.0)).unwrap_or(usize::MAX);
        self.queue = chunk.iter_steps().skip(elapsed).map(<[f32]>::to_vec).collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(steps: usize) -> ActionChunk {
        ActionChunk { steps, dim: 2, values: (0..steps * 2).map(|v| v as f32).collect(), tokens: vec![] }
    }

    #[test]
    fn queue_skips_steps_that_elapsed_in_flight() {
        let mut q = ActionQueue::new(2);
        assert!(q.should_request());
        let t = q.request_sent();
        assert!(!q.should_request(), "one request at a time");
        assert_eq!(q.pop(), None);
        assert_eq!(q.pop(), None);
        q.receive(&chunk(5), t);
        assert_eq!(q.len(), 3);
        assert_eq!(q.pop(), Some(vec![4.0, 5.0]));
        assert!(q.should_request());
        let t = q.request_sent();
        q.receive(&chunk(5), t);
        assert_eq!(q.pop(), Some(vec![0.0, 1.0]));
        assert_eq!(q.len(), 4);
        assert!(!q.should_request());
    }

    #[test]
    fn request_builds_sampling_only_when_needed() {
        let r = PredictOptions::default().request("m", Observation::new().state(vec![1.0]));
        assert!(r.sampling.is_none());
        let r = PredictOptions::seeded(4).request("m", Observation::new());
        assert_eq!(r.sampling.and_then(|s| s.seed), Some(4));
    }

    #[test]
    fn chunk_shape_is_checked() {
        let bad = pb::ActionChunk { steps: 2, dim: 3, values: vec![0.0; 5], tokens: vec![] };
        assert!(ActionChunk::from_proto(bad).is_err());
        let c = ActionChunk::from_proto(pb::ActionChunk {
            steps: 2,
            dim: 2,
            values: vec![1.0, 2.0, 3.0, 4.0],
            tokens: vec![],
        })
        .expect("valid");
        assert_eq!(c.step(1), &[3.0, 4.0]);
        assert_eq!(c.iter_steps().count(), 2);
    }
}
