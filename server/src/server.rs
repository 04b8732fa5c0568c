//! Assembles the gRPC server (policy service, admin service, health, reflection v1 + v1alpha),
//! runs it on a bound listener and shuts it down gracefully.
//!
//! Shutdown: stop admitting at once (new calls get UNAVAILABLE, health turns NOT_SERVING,
//! warm-ups stop), tell tonic to stop accepting and let in-flight calls finish until the drain
//! deadline; at the deadline abort the models (running forwards stop at their next step,
//! queued jobs are answered UNAVAILABLE) and cancel open streams. Everything after the
//! deadline is bounded by [`AFTER_DEADLINE`], so the process exits within the drain timeout
//! plus one second.

use std::net::SocketAddr;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use a4a_proto::v1::admin_service_server::AdminServiceServer;
use a4a_proto::v1::policy_service_server::PolicyServiceServer;
use tokio::sync::oneshot;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::WatchStream;
use tokio_util::sync::CancellationToken;
use tonic::server::NamedService;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::api::RequestLimits;
use crate::registry::{ModelSpec, Registry};
use crate::reload::{AdminApi, Reloader};
use crate::security::{self, AuthLayer, SecurityOptions};
use crate::service::PolicyApi;
use crate::session::SessionLimits;
use crate::worker::ModelState;

/// Grace period after the drain deadline for stopped calls and streams to send their status.
const CANCEL_GRACE: Duration = Duration::from_millis(400);
/// Longest the shutdown waits for model threads once they are aborted (a forward stops at its
/// next step; one stuck inside a single kernel is left behind).
const WORKER_JOIN_TIMEOUT: Duration = Duration::from_millis(300);
/// Upper bound on the shutdown's work after the drain deadline, leaving room within one second
/// for the runtime to stop.
pub const AFTER_DEADLINE: Duration = CANCEL_GRACE.saturating_add(WORKER_JOIN_TIMEOUT);

/// Server-wide settings.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Address to listen on (port 0 picks a free port; see [`RunningServer::local_addr`]).
    pub addr: SocketAddr,
    /// Request limits, the largest message included.
    pub limits: RequestLimits,
    /// Requests preprocessed at once (decoding, `Policy::prepare`), across all models.
    pub preprocess_threads: usize,
    /// How long a shutdown waits for in-flight requests.
    pub drain_timeout: Duration,
    /// HTTP/2 keep-alive ping interval, to notice dead robot links.
    pub http2_keepalive: Option<Duration>,
    /// TLS and bearer tokens (default: neither).
    pub security: SecurityOptions,
    /// The openpi-compatible WebSocket endpoint, when enabled.
    pub openpi: Option<crate::openpi::OpenpiOptions>,
    /// Limits on `Session` streams.
    pub sessions: SessionLimits,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            limits: RequestLimits::default(),
            preprocess_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            drain_timeout: Duration::from_secs(10),
            http2_keepalive: Some(Duration::from_secs(30)),
            security: SecurityOptions::default(),
            openpi: None,
            sessions: SessionLimits::default(),
        }
    }
}

/// Why the server did not start or stop cleanly.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Binding the address failed.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
    /// Starting the models failed.
    #[error(transparent)]
    Models(#[from] crate::error::ServeError),
    /// Reflection could not be built from the descriptor sets.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The openpi endpoint did not start.
    #[error(transparent)]
    Openpi(#[from] crate::openpi::OpenpiError),
}

/// The health service name of the model service as a whole.
pub const POLICY_SERVICE_NAME: &str = <PolicyServiceServer<PolicyApi> as NamedService>::NAME;

/// A server that is accepting requests.
pub struct RunningServer {
    local_addr: SocketAddr,
    openpi_addr: Option<SocketAddr>,
    registry: Arc<Registry>,
    reloader: Arc<Reloader>,
    draining: CancellationToken,
    cancel_streams: CancellationToken,
    stop_accepting: Option<oneshot::Sender<()>>,
    serve: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    health_task: tokio::task::JoinHandle<()>,
    workers: Vec<JoinHandle<()>>,
    drain_timeout: Duration,
}

/// Starts the model threads (each warms its model up) and serves on `options.addr`.
pub async fn start(models: Vec<ModelSpec>, options: ServerOptions) -> Result<RunningServer, ServerError> {
    let listener = tokio::net::TcpListener::bind(options.addr)
        .await
        .map_err(|source| ServerError::Bind { addr: options.addr, source })?;
    let local_addr = listener.local_addr().map_err(|source| ServerError::Bind { addr: options.addr, source })?;
    let security = &options.security;
    security::warn_if_exposed("grpc", local_addr, security.tls.is_some(), Some(security.auth.is_some()));
    // Before the model threads start, so that a TLS error leaves nothing running.
    let mut builder = tonic::transport::Server::builder().http2_keepalive_interval(options.http2_keepalive);
    if let Some(tls) = &security.tls {
        builder = builder.tls_config(tls.grpc())?;
    }
    let (registry, workers) = Registry::start(models)?;
    let registry = Arc::new(registry);
    let draining = CancellationToken::new();
    let cancel_streams = CancellationToken::new();
    let reloader = Arc::new(Reloader::new(Arc::clone(&registry), draining.clone()));

    let (health, health_service) = tonic_health::server::health_reporter();
    set_all(&health, &registry, ServingStatus::NotServing).await;
    let health_task = tokio::spawn(track_health(health, Arc::clone(&registry), draining.clone()));

    let reflection = |b: tonic_reflection::server::Builder<'static>| {
        b.register_encoded_file_descriptor_set(a4a_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection(tonic_reflection::server::Builder::configure()).build_v1()?;
    let reflection_v1alpha = reflection(tonic_reflection::server::Builder::configure()).build_v1alpha()?;

    let api = PolicyApi::new(
        Arc::clone(&registry),
        options.limits,
        options.preprocess_threads,
        draining.clone(),
        cancel_streams.clone(),
    )
    .with_session_limits(options.sessions);
    let openpi_addr = match &options.openpi {
        Some(openpi) => {
            let bound =
                crate::openpi::bind(openpi, api.clone(), &registry, &options.security, draining.clone()).await?;
            let addr = bound.local_addr().map_err(|source| ServerError::Bind { addr: openpi.addr, source })?;
            tokio::spawn(bound.serve());
            Some(addr)
        }
        None => None,
    };
    let policy_service = PolicyServiceServer::new(api)
        .max_decoding_message_size(options.limits.max_message_bytes)
        .max_encoding_message_size(options.limits.max_message_bytes);

    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    let router = builder
        .layer(AuthLayer::new(security.auth.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(policy_service)
        .add_service(AdminServiceServer::new(AdminApi::new(Arc::clone(&reloader))));
    let serve = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async {
        let _ = stop_rx.await;
    }));
    tracing::info!(addr = %local_addr, tls = security.tls.is_some(), tokens = security.auth.is_some(), models = ?registry.names(), "listening");
    Ok(RunningServer {
        local_addr,
        openpi_addr,
        registry,
        reloader,
        draining,
        cancel_streams,
        stop_accepting: Some(stop_tx),
        serve,
        health_task,
        workers,
        drain_timeout: options.drain_timeout,
    })
}

async fn set_all(health: &HealthReporter, registry: &Registry, status: ServingStatus) {
    health.set_service_status("", status).await;
    health.set_service_status(POLICY_SERVICE_NAME, status).await;
    for m in registry.models() {
        health.set_service_status(&m.name, status).await;
    }
}

/// Keeps `grpc.health.v1` in step with the models: each model's name is SERVING once its
/// current version has warmed up; `""` and the policy service are SERVING when every model is;
/// all turn NOT_SERVING when the drain begins. A hot reload switches only to a warmed-up version,
/// so a reload does not flap health.
async fn track_health(health: HealthReporter, registry: Arc<Registry>, draining: CancellationToken) {
    let mut switches = registry.subscribe_switches();
    loop {
        // The current versions' states; rebuilt after every switch (the first value of each
        // stream is the state now).
        switches.mark_unchanged();
        let mut changes = tokio_stream::StreamMap::new();
        for (i, m) in registry.models().iter().enumerate() {
            changes.insert(i, WatchStream::new(m.state.clone()));
        }
        loop {
            tokio::select! {
                _ = draining.cancelled() => {
                    set_all(&health, &registry, ServingStatus::NotServing).await;
                    return;
                }
                switched = switches.changed() => {
                    if switched.is_err() {
                        return;
                    }
                    break;
                }
                change = changes.next() => {
                    if change.is_none() {
                        return;
                    }
                    let models = registry.models();
                    let mut all_ready = !models.is_empty();
                    for m in &models {
                        let ready = *m.state.borrow() == ModelState::Ready;
                        all_ready &= ready;
                        let status = if ready { ServingStatus::Serving } else { ServingStatus::NotServing };
                        health.set_service_status(&m.name, status).await;
                    }
                    let overall = if all_ready { ServingStatus::Serving } else { ServingStatus::NotServing };
                    health.set_service_status("", overall).await;
                    health.set_service_status(POLICY_SERVICE_NAME, overall).await;
                }
            }
        }
    }
}

impl RunningServer {
    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The bound address of the openpi endpoint, when enabled.
    pub fn openpi_addr(&self) -> Option<SocketAddr> {
        self.openpi_addr
    }

    /// The model registry.
    pub fn registry(&self) -> &Arc<Registry> {
        &self.registry
    }

    /// Hot reloads of this server's models; it reloads from checkpoint directories once given a
    /// loader ([`Reloader::set_loader`]).
    pub fn reloader(&self) -> &Arc<Reloader> {
        &self.reloader
    }

    /// Serves until `signal` resolves or the transport fails, then shuts down.
    pub async fn run_until<F: std::future::Future<Output = ()>>(mut self, signal: F) -> Result<(), ServerError> {
        tokio::select! {
            _ = signal => {}
            result = &mut self.serve => {
                tracing::error!("the transport stopped on its own");
                self.stop_models().await;
                return match result {
                    Ok(r) => r.map_err(ServerError::from),
                    Err(e) => Err(ServerError::Models(crate::error::ServeError::Internal(e.to_string()))),
                };
            }
        }
        self.shutdown().await
    }

    /// Drains and stops: see the module docs.
    pub async fn shutdown(mut self) -> Result<(), ServerError> {
        tracing::info!(drain_timeout_s = self.drain_timeout.as_secs_f64(), "draining");
        self.draining.cancel();
        for queue in self.registry.all_queues() {
            queue.close();
        }
        if let Some(stop) = self.stop_accepting.take() {
            let _ = stop.send(());
        }
        let mut result = Ok(());
        match tokio::time::timeout(self.drain_timeout, &mut self.serve).await {
            Ok(Ok(r)) => result = r.map_err(ServerError::from),
            Ok(Err(e)) => tracing::error!(error = %e, "the transport task failed"),
            Err(_) => {
                tracing::warn!("drain deadline passed; stopping running forwards and cancelling open streams");
                for queue in self.registry.all_queues() {
                    queue.abort();
                }
                self.cancel_streams.cancel();
                if tokio::time::timeout(CANCEL_GRACE, &mut self.serve).await.is_err() {
                    tracing::warn!("connections still open after the grace period; closing them");
                    self.serve.abort();
                }
            }
        }
        self.health_task.abort();
        self.stop_models().await;
        tracing::info!("stopped");
        result
    }

    /// Aborts every model (no caller is left once the transport has stopped) and waits briefly
    /// for their threads.
    async fn stop_models(&mut self) {
        for queue in self.registry.all_queues() {
            queue.abort();
        }
        let mut workers = std::mem::take(&mut self.workers);
        workers.extend(self.registry.take_threads());
        let join = tokio::task::spawn_blocking(move || {
            for w in workers {
                let _ = w.join();
            }
        });
        if tokio::time::timeout(WORKER_JOIN_TIMEOUT, join).await.is_err() {
            tracing::warn!("model threads still busy; leaving them");
        }
    }
}
