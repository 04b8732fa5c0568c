//! `a4a.v1.PolicyService`: admission, preprocessing off the model thread, queueing, and the
//! responses with their timing breakdown.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use a4a_models::{Output, PointQuery, PolicyError, Prepared, Request, Stage};
use a4a_proto::v1 as pb;
use a4a_proto::v1::policy_service_server::PolicyService;
use tokio::sync::{Semaphore, mpsc, oneshot};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Code, Status};

use crate::api::{self, ModelLimits, RequestLimits, micros};
use crate::budget::PixelBudgets;
use crate::error::ServeError;
use crate::fit;
use crate::metrics;
use crate::registry::{Model, Registry};
use crate::session::{self, SessionLimits, Sessions};
use crate::worker::{Finished, Job, JobEvent, Reply, RunStats};

/// Messages buffered per stream between its task and the transport.
const STREAM_BUFFER: usize = 16;
/// How close to its deadline a dropped call counts as DEADLINE_EXCEEDED rather than CANCELLED.
const DEADLINE_SLACK: Duration = Duration::from_millis(20);
/// Metric label of requests for a model that does not exist (keeps label values bounded).
const UNKNOWN_MODEL_LABEL: &str = "unknown";

/// The stream type of `PredictStream`.
pub type PredictEventStream = Pin<Box<dyn Stream<Item = Result<pb::PredictStreamResponse, Status>> + Send>>;

/// The policy service, shared by every connection.
#[derive(Clone)]
pub struct PolicyApi {
    inner: Arc<Inner>,
    sessions: Arc<Sessions>,
}

struct Inner {
    registry: Arc<Registry>,
    limits: RequestLimits,
    pixels: Arc<PixelBudgets>,
    preprocess: Arc<Semaphore>,
    draining: CancellationToken,
    cancel_streams: CancellationToken,
}

impl PolicyApi {
    /// A service over `registry`. `draining` refuses new calls once cancelled;
    /// `cancel_streams` ends open streams (at the drain deadline).
    pub fn new(
        registry: Arc<Registry>,
        limits: RequestLimits,
        preprocess_threads: usize,
        draining: CancellationToken,
        cancel_streams: CancellationToken,
    ) -> Self {
        let preprocess = Arc::new(Semaphore::new(preprocess_threads.max(1)));
        let pixels = Arc::new(PixelBudgets::new(limits.max_pixels_per_second, limits.max_request_pixels));
        PolicyApi {
            inner: Arc::new(Inner { registry, limits, pixels, preprocess, draining, cancel_streams }),
            sessions: Arc::new(Sessions::new(SessionLimits::default())),
        }
    }

    /// The same service with other limits on `Session` streams.
    pub fn with_session_limits(mut self, limits: SessionLimits) -> Self {
        self.sessions = Arc::new(Sessions::new(limits));
        self
    }

    fn session_context(&self) -> session::Context {
        let inner = &self.inner;
        session::Context {
            registry: Arc::clone(&inner.registry),
            limits: inner.limits,
            pixels: Arc::clone(&inner.pixels),
            preprocess: Arc::clone(&inner.preprocess),
            draining: inner.draining.clone(),
            cancel: inner.cancel_streams.clone(),
        }
    }
}

/// Per-call bookkeeping: the metric labels and the receive time. Every call is counted in
/// `a4a_requests_total` exactly once: with its final code, or on drop (tonic drops a handler
/// whose caller left or whose `grpc-timeout` fired) as DEADLINE_EXCEEDED or CANCELLED.
struct Call {
    rpc: &'static str,
    model: Option<String>,
    received: Instant,
    deadline: Option<Instant>,
    recorded: bool,
}

impl Call {
    fn new<T>(rpc: &'static str, request: &tonic::Request<T>) -> Self {
        let received = Instant::now();
        let deadline = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(api::parse_grpc_timeout)
            .and_then(|d| received.checked_add(d));
        Call { rpc, model: None, received, deadline, recorded: false }
    }

    fn record(&mut self, code: Code) {
        if std::mem::replace(&mut self.recorded, true) {
            return;
        }
        let model = self.model.clone().unwrap_or_else(|| UNKNOWN_MODEL_LABEL.into());
        ::metrics::counter!(metrics::REQUESTS, "model" => model.clone(), "rpc" => self.rpc, "code" => a4a_proto::code_name(code))
            .increment(1);
        ::metrics::histogram!(metrics::REQUEST_DURATION, "model" => model, "rpc" => self.rpc)
            .record(self.received.elapsed().as_secs_f64());
    }

    fn finish<T>(mut self, result: Result<T, ServeError>) -> Result<T, Status> {
        match result {
            Ok(v) => {
                self.record(Code::Ok);
                Ok(v)
            }
            Err(e) => {
                self.record(e.code());
                if e.code() != Code::Internal {
                    tracing::debug!(rpc = self.rpc, model = ?self.model, error = %e, "request refused");
                }
                Err(e.into())
            }
        }
    }
}

impl Drop for Call {
    fn drop(&mut self) {
        if !self.recorded {
            // tonic's transport times the same `grpc-timeout` from a moment before the
            // handler started, so it may drop the call just short of `deadline`.
            let expired = self.deadline.is_some_and(|d| d <= Instant::now() + DEADLINE_SLACK);
            self.record(if expired { Code::DeadlineExceeded } else { Code::Cancelled });
        }
    }
}

/// A job admitted and preprocessed, ready to queue.
struct Admitted {
    model: Arc<Model>,
    prepared: Prepared,
    preprocess: Duration,
    points: Option<PointQuery>,
    reservation: crate::worker::Reservation,
}

impl Inner {
    /// The request limits of `model`.
    fn limits(&self, model: &Model) -> ModelLimits {
        ModelLimits::new(model.policy.as_ref(), &self.limits).with_budget(&model.name, self.pixels.of(&model.name))
    }

    /// `model`'s description with its request limits.
    fn info(&self, model: &Model) -> pb::ModelInfo {
        pb::ModelInfo { limits: Some(self.limits(model).to_pb()), ..model.info.clone() }
    }

    fn model(&self, call: &mut Call, name: &str) -> Result<Arc<Model>, ServeError> {
        if self.draining.is_cancelled() {
            return Err(ServeError::Unavailable("the server is shutting down".into()));
        }
        let model = self.registry.get(name)?;
        call.model = Some(model.name.clone());
        Ok(model)
    }

    /// Reserves a queue slot, then converts, validates and prepares the request on the
    /// blocking pool (at most `preprocess_threads` at once).
    async fn admit<F>(&self, model: Arc<Model>, build: F) -> Result<Admitted, ServeError>
    where
        F: FnOnce() -> Result<Request, ServeError> + Send + 'static,
    {
        model.expect_serving()?;
        let reservation = model.queue.reserve()?;
        let _permit = self
            .preprocess
            .acquire()
            .await
            .map_err(|_| ServeError::Unavailable("the server is shutting down".into()))?;
        let policy = Arc::clone(&model.policy);
        let work = move || -> Result<(Prepared, Option<PointQuery>, Duration), ServeError> {
            let t0 = Instant::now();
            let request = build()?;
            policy.spec().validate(&request)?;
            let prepared = policy.prepare(&request)?;
            Ok((prepared, request.points, t0.elapsed()))
        };
        let (prepared, points, preprocess) = tokio::task::spawn_blocking(work)
            .await
            .map_err(|e| ServeError::Internal(format!("preprocessing failed: {e}")))??;
        metrics::observe(metrics::PREPROCESS_DURATION, &model.name, preprocess);
        Ok(Admitted { model, prepared, preprocess, points, reservation })
    }

    /// Queues a unary job and waits for it, honouring the caller's deadline.
    async fn run_unary(&self, call: &Call, admitted: Admitted) -> Result<(Finished, JobContext), ServeError> {
        let (tx, rx) = oneshot::channel();
        let Admitted { model, prepared, preprocess, points, reservation } = admitted;
        reservation.submit(Job {
            prepared,
            received: call.received,
            enqueued: Instant::now(),
            deadline: call.deadline,
            reply: Reply::Unary(tx),
        });
        let waited = match call.deadline {
            Some(deadline) => tokio::time::timeout_at(deadline.into(), rx)
                .await
                .map_err(|_| ServeError::DeadlineExceeded { waited_ms: call.received.elapsed().as_millis() as u64 })?,
            None => rx.await,
        };
        let finished = waited.map_err(|_| ServeError::Unavailable("the model thread stopped".into()))??;
        Ok((finished, JobContext { model, preprocess, points }))
    }
}

/// What the handler keeps of an admitted job while it runs.
struct JobContext {
    model: Arc<Model>,
    preprocess: Duration,
    points: Option<PointQuery>,
}

fn timing(call: &Call, preprocess: Duration, f: &RunStats, postprocess: Duration) -> pb::Timing {
    pb::Timing {
        queue_us: micros(f.queue),
        preprocess_us: micros(preprocess),
        inference_us: micros(f.inference),
        postprocess_us: micros(postprocess),
        total_us: micros(call.received.elapsed()),
        batch_size: f.batch_size as u32,
    }
}

fn actions(output: Output) -> Result<a4a_models::ActionChunk, ServeError> {
    match output {
        Output::Actions(chunk) => Ok(chunk),
        Output::Tracks(_) => Err(ServeError::Internal("an action model returned point tracks".into())),
    }
}

#[tonic::async_trait]
impl PolicyService for PolicyApi {
    async fn list_models(
        &self,
        request: tonic::Request<pb::ListModelsRequest>,
    ) -> Result<tonic::Response<pb::ListModelsResponse>, Status> {
        let call = Call::new("ListModels", &request);
        let models = self.inner.registry.models().iter().map(|m| self.inner.info(m)).collect();
        call.finish(Ok(tonic::Response::new(pb::ListModelsResponse { models })))
    }

    async fn get_model(
        &self,
        request: tonic::Request<pb::GetModelRequest>,
    ) -> Result<tonic::Response<pb::ModelInfo>, Status> {
        let mut call = Call::new("GetModel", &request);
        let result = self.inner.registry.get(&request.get_ref().name).map(|m| {
            call.model = Some(m.name.clone());
            tonic::Response::new(self.inner.info(&m))
        });
        call.finish(result)
    }

    async fn predict(
        &self,
        request: tonic::Request<pb::PredictRequest>,
    ) -> Result<tonic::Response<pb::PredictResponse>, Status> {
        let mut call = Call::new("Predict", &request);
        let result = self.predict_inner(&mut call, request.into_inner()).await;
        call.finish(result.map(tonic::Response::new))
    }

    type PredictStreamStream = PredictEventStream;

    async fn predict_stream(
        &self,
        request: tonic::Request<pb::PredictRequest>,
    ) -> Result<tonic::Response<Self::PredictStreamStream>, Status> {
        let mut call = Call::new("PredictStream", &request);
        match self.predict_stream_inner(&mut call, request.into_inner()).await {
            Ok((admitted, events)) => {
                let (out_tx, out_rx) = mpsc::channel(STREAM_BUFFER);
                let chunk_size = admitted.model.policy.spec().chunk_size;
                let relay = StreamRelay {
                    call,
                    preprocess: admitted.preprocess,
                    chunk_size,
                    out: out_tx,
                    cancel: self.inner.cancel_streams.clone(),
                };
                tokio::spawn(relay.run(events));
                Ok(tonic::Response::new(Box::pin(ReceiverStream::new(out_rx))))
            }
            Err(e) => call.finish(Err(e)),
        }
    }

    async fn predict_affordance(
        &self,
        request: tonic::Request<pb::AffordanceRequest>,
    ) -> Result<tonic::Response<pb::AffordanceResponse>, Status> {
        let mut call = Call::new("PredictAffordance", &request);
        let result = self.predict_affordance_inner(&mut call, request.into_inner()).await;
        call.finish(result.map(tonic::Response::new))
    }

    type SessionStream = session::SessionStream;

    async fn session(
        &self,
        request: tonic::Request<tonic::Streaming<pb::SessionRequest>>,
    ) -> Result<tonic::Response<Self::SessionStream>, Status> {
        let mut call = Call::new("Session", &request);
        let result = session::serve(Arc::clone(&self.sessions), self.session_context(), request.into_inner()).await;
        // Recorded at open: the stream's own end is the session's business.
        call.record(result.as_ref().map_or_else(|s| s.code(), |_| Code::Ok));
        result.map(tonic::Response::new)
    }
}

impl PolicyApi {
    async fn predict_inner(&self, call: &mut Call, req: pb::PredictRequest) -> Result<pb::PredictResponse, ServeError> {
        let inner = &self.inner;
        let model = inner.model(call, &req.model)?;
        model.expect_stage(Stage::Action, "Predict")?;
        let limits = inner.limits(&model);
        let policy = Arc::clone(&model.policy);
        let admitted = inner.admit(model, move || api::action_request(req, policy.spec(), &limits)).await?;
        let (finished, done) = inner.run_unary(call, admitted).await?;
        let t0 = Instant::now();
        let chunk = api::chunk_to_pb(actions(finished.output)?);
        let postprocess = t0.elapsed();
        metrics::observe(metrics::POSTPROCESS_DURATION, &done.model.name, postprocess);
        Ok(pb::PredictResponse {
            model: done.model.name.clone(),
            chunk: Some(chunk),
            timing: Some(timing(call, done.preprocess, &finished.stats, postprocess)),
        })
    }

    async fn predict_stream_inner(
        &self,
        call: &mut Call,
        req: pb::PredictRequest,
    ) -> Result<(JobContext, mpsc::UnboundedReceiver<JobEvent>), ServeError> {
        let inner = &self.inner;
        let model = inner.model(call, &req.model)?;
        model.expect_stage(Stage::Action, "PredictStream")?;
        let limits = inner.limits(&model);
        let policy = Arc::clone(&model.policy);
        let Admitted { model, prepared, preprocess, points, reservation } =
            inner.admit(model, move || api::action_request(req, policy.spec(), &limits)).await?;
        let (tx, rx) = mpsc::unbounded_channel();
        reservation.submit(Job {
            prepared,
            received: call.received,
            enqueued: Instant::now(),
            deadline: call.deadline,
            reply: Reply::Stream(tx),
        });
        Ok((JobContext { model, preprocess, points }, rx))
    }

    async fn predict_affordance_inner(
        &self,
        call: &mut Call,
        req: pb::AffordanceRequest,
    ) -> Result<pb::AffordanceResponse, ServeError> {
        let inner = &self.inner;
        let model = inner.model(call, &req.model)?;
        model.expect_stage(Stage::Affordance, "PredictAffordance")?;
        let fit_options = if req.fit_rigid_motion {
            let options = req.fit.unwrap_or_default();
            fit::check_options(&options)?;
            Some(options)
        } else {
            None
        };
        let limits = inner.limits(&model);
        let policy = Arc::clone(&model.policy);
        let build = move || api::affordance_request(req, policy.spec(), &limits);
        let admitted = inner.admit(model, build).await?;
        let (finished, done) = inner.run_unary(call, admitted).await?;
        let t0 = Instant::now();
        let tracks = match finished.output {
            Output::Tracks(t) => t,
            Output::Actions(_) => return Err(ServeError::Internal("an affordance model returned actions".into())),
        };
        let motions = match (&fit_options, &done.points) {
            (Some(options), Some(query)) => fit::rigid_motions(query, &tracks, options)?,
            _ => Vec::new(),
        };
        let tracks = api::tracks_to_pb(tracks);
        let postprocess = t0.elapsed();
        metrics::observe(metrics::POSTPROCESS_DURATION, &done.model.name, postprocess);
        Ok(pb::AffordanceResponse {
            model: done.model.name.clone(),
            tracks: Some(tracks),
            motions,
            timing: Some(timing(call, done.preprocess, &finished.stats, postprocess)),
        })
    }
}

/// Relays one streaming job's events to its gRPC stream; ends on the result, on the caller's
/// deadline, when the caller goes away, or when the server cancels streams.
struct StreamRelay {
    call: Call,
    preprocess: Duration,
    chunk_size: usize,
    out: mpsc::Sender<Result<pb::PredictStreamResponse, Status>>,
    cancel: CancellationToken,
}

impl StreamRelay {
    fn message(&self, event: pb::predict_stream_response::Event, at: Instant) -> pb::PredictStreamResponse {
        pb::PredictStreamResponse {
            event: Some(event),
            elapsed_us: micros(at.duration_since(self.call.received)),
            timing: None,
        }
    }

    async fn run(mut self, mut events: mpsc::UnboundedReceiver<JobEvent>) {
        let deadline = self.call.deadline;
        let sleep = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d.into()).await,
                None => std::future::pending().await,
            }
        };
        tokio::pin!(sleep);
        // The last step is held back so that it can carry the request's timing.
        let mut held: Option<pb::PredictStreamResponse> = None;
        let outcome: Result<(), ServeError> = loop {
            tokio::select! {
                event = events.recv() => match event {
                    Some(JobEvent::Step { index, action, tokens, at }) => {
                        let step = pb::ActionStep { index: index as u32, action, tokens: tokens.unwrap_or_default() };
                        let msg = self.message(pb::predict_stream_response::Event::Step(step), at);
                        if index + 1 >= self.chunk_size {
                            held = Some(msg);
                        } else if self.out.send(Ok(msg)).await.is_err() {
                            return;
                        }
                    }
                    Some(JobEvent::Token { step, dim, token, value, at }) => {
                        let progress = pb::TokenProgress { step: step as u32, dim: dim as u32, token, value };
                        let msg = self.message(pb::predict_stream_response::Event::Progress(progress), at);
                        if self.out.send(Ok(msg)).await.is_err() {
                            return;
                        }
                    }
                    Some(JobEvent::Done(Ok(finished))) => break self.finish(finished, held.take()).await,
                    Some(JobEvent::Done(Err(e))) => break Err(e),
                    None => break Err(ServeError::Unavailable("the model thread stopped".into())),
                },
                _ = &mut sleep => {
                    break Err(ServeError::DeadlineExceeded { waited_ms: self.call.received.elapsed().as_millis() as u64 });
                }
                _ = self.out.closed() => {
                    // The caller went away; dropping `events` marks the job abandoned.
                    self.call.record(Code::Cancelled);
                    return;
                }
                _ = self.cancel.cancelled() => {
                    break Err(ServeError::Unavailable("the server is shutting down".into()));
                }
            }
        };
        match outcome {
            Ok(()) => self.call.record(Code::Ok),
            Err(e) => {
                self.call.record(e.code());
                let _ = self.out.send(Err(e.into())).await;
            }
        }
    }

    /// Sends the steps the model did not stream itself, the last one carrying the timing.
    async fn finish(&self, finished: Finished, held: Option<pb::PredictStreamResponse>) -> Result<(), ServeError> {
        let t0 = Instant::now();
        let chunk = match &finished.output {
            Output::Actions(c) => c,
            Output::Tracks(_) => return Err(ServeError::Internal("an action model returned point tracks".into())),
        };
        let now = Instant::now();
        let mut pending: Vec<pb::PredictStreamResponse> = held.into_iter().collect();
        for index in finished.stats.steps_sent..chunk.steps {
            let span = index * chunk.dim..(index + 1) * chunk.dim;
            let action = chunk.values.get(span.clone()).ok_or_else(|| {
                ServeError::Internal(format!(
                    "action chunk has {} values for {} steps",
                    chunk.values.len(),
                    chunk.steps
                ))
            })?;
            let tokens = chunk.tokens.as_ref().and_then(|t| t.get(span)).map(<[i64]>::to_vec);
            let step =
                pb::ActionStep { index: index as u32, action: action.to_vec(), tokens: tokens.unwrap_or_default() };
            pending.push(self.message(pb::predict_stream_response::Event::Step(step), now));
        }
        if pending.is_empty() {
            pending.push(pb::PredictStreamResponse {
                event: None,
                elapsed_us: micros(now.duration_since(self.call.received)),
                timing: None,
            });
        }
        let postprocess = t0.elapsed();
        if let Some(model) = &self.call.model {
            metrics::observe(metrics::POSTPROCESS_DURATION, model, postprocess);
        }
        let n = pending.len();
        for (i, mut msg) in pending.into_iter().enumerate() {
            if i + 1 == n {
                msg.timing = Some(timing(&self.call, self.preprocess, &finished.stats, postprocess));
            }
            if self.out.send(Ok(msg)).await.is_err() {
                return Err(ServeError::Policy(PolicyError::Cancelled));
            }
        }
        Ok(())
    }
}
