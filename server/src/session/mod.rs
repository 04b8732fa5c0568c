//! The `Session` stream (docs/sessions.md): one bidirectional stream per robot. The first
//! message opens the session; every later one is an observation. Each observation runs through
//! the model's ordinary queue and batcher (sessions batch with each other and with `Predict`),
//! with real-time chunking guidance per item, and is answered with a chunk stamped with the
//! absolute control step of its first action.
//!
//! Flow control: at most one job per session is in the model's queue or running. An
//! observation arriving while that job still waits in the queue withdraws it (the stale one is
//! answered `SUPERSEDED` and never runs); one arriving while it runs waits in a size-one
//! mailbox, where a newer one replaces it the same way. The per-session state itself is the
//! plain struct of [`state`].

pub mod state;

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use a4a_models::rtc::PrefixSchedule;
use a4a_models::{Output, Prepared, Request, Sampling, Stage};
use a4a_proto::v1 as pb;
use tokio::sync::{Semaphore, mpsc};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Status, Streaming};

use crate::api::{self, ModelLimits, RequestLimits, micros};
use crate::budget::PixelBudgets;
use crate::error::ServeError;
use crate::metrics;
use crate::registry::{Model, Registry};
use crate::worker::{Job, JobEvent, Reply};
use state::{Admission, Mode, Plan, SessionConfig, SessionState};

/// Messages buffered per session between its task and the transport.
const SESSION_BUFFER: usize = 16;
/// Default cap on open sessions per server.
pub const DEFAULT_MAX_SESSIONS: usize = 64;
/// Default time a session may stay silent before the server ends it.
pub const DEFAULT_IDLE_TIMEOUT: Duration = Duration::from_secs(30);

/// Server-wide session limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionLimits {
    /// Open sessions at once; one more is refused with `RESOURCE_EXHAUSTED`.
    pub max_sessions: usize,
    /// A session without a message for this long is ended with `DEADLINE_EXCEEDED`.
    pub idle_timeout: Duration,
}

impl Default for SessionLimits {
    fn default() -> Self {
        SessionLimits { max_sessions: DEFAULT_MAX_SESSIONS, idle_timeout: DEFAULT_IDLE_TIMEOUT }
    }
}

/// The stream type of `Session`.
pub type SessionStream = Pin<Box<dyn Stream<Item = Result<pb::SessionResponse, Status>> + Send>>;

/// Open-session bookkeeping shared by every connection.
#[derive(Debug, Default)]
pub struct Sessions {
    limits: SessionLimits,
    open: AtomicUsize,
    generation: AtomicU64,
}

impl Sessions {
    /// No session open yet.
    pub fn new(limits: SessionLimits) -> Self {
        Sessions { limits, open: AtomicUsize::new(0), generation: AtomicU64::new(0) }
    }

    /// Sessions open now.
    pub fn open(&self) -> usize {
        self.open.load(Ordering::SeqCst)
    }

    fn claim(self: &Arc<Self>, model: &str) -> Result<Slot, Status> {
        let max = self.limits.max_sessions;
        self.open
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < max).then_some(n + 1))
            .map_err(|n| Status::resource_exhausted(format!("{n} sessions are open, the server allows {max}")))?;
        ::metrics::gauge!(metrics::SESSIONS_OPEN, "model" => model.to_string()).increment(1.0);
        let generation = self.generation.fetch_add(1, Ordering::SeqCst) + 1;
        Ok(Slot { sessions: Arc::clone(self), model: model.to_string(), generation })
    }
}

/// An open session's place in the count; given back on drop (disconnect, error, shutdown).
struct Slot {
    sessions: Arc<Sessions>,
    model: String,
    generation: u64,
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.sessions.open.fetch_sub(1, Ordering::SeqCst);
        ::metrics::gauge!(metrics::SESSIONS_OPEN, "model" => self.model.clone()).decrement(1.0);
    }
}

/// What a session needs from the service.
#[derive(Clone)]
pub struct Context {
    /// The models.
    pub registry: Arc<Registry>,
    /// Network-facing limits.
    pub limits: RequestLimits,
    /// The decoded-pixel budgets shared with the unary calls.
    pub pixels: Arc<PixelBudgets>,
    /// The preprocessing permits shared with the unary calls.
    pub preprocess: Arc<Semaphore>,
    /// Cancelled when the server starts draining.
    pub draining: CancellationToken,
    /// Cancelled at the drain deadline: open sessions end.
    pub cancel: CancellationToken,
}

/// Opens a session from the stream's first message and spawns its task.
pub async fn serve(
    sessions: Arc<Sessions>,
    ctx: Context,
    mut inbound: Streaming<pb::SessionRequest>,
) -> Result<SessionStream, Status> {
    if ctx.draining.is_cancelled() {
        return Err(ServeError::Unavailable("the server is shutting down".into()).into());
    }
    let first = tokio::time::timeout(sessions.limits.idle_timeout, inbound.message())
        .await
        .map_err(|_| Status::deadline_exceeded("no SessionOpen before the idle timeout"))??;
    let open = match first.and_then(|m| m.msg) {
        Some(pb::session_request::Msg::Open(open)) => open,
        _ => return Err(ServeError::invalid("open", "the first message of a session must open it").into()),
    };
    let model = ctx.registry.get(&open.model)?;
    model.expect_stage(Stage::Action, "Session")?;
    model.expect_serving()?;
    let settings = Settings::from_open(&open, &model, &ModelLimits::new(model.policy.as_ref(), &ctx.limits))?;
    let slot = sessions.claim(&model.name)?;
    let opened = settings.opened(&model, slot.generation, sessions.limits.idle_timeout);
    let (out, rx) = mpsc::channel(SESSION_BUFFER);
    // The buffer is empty: this cannot fail.
    let _ = out.try_send(Ok(pb::SessionResponse { msg: Some(pb::session_response::Msg::Opened(opened)) }));
    tracing::debug!(model = %model.name, generation = slot.generation, mode = settings.cfg.mode.as_str(), "session opened");
    let task = SessionTask {
        state: SessionState::new(settings.cfg.clone()),
        settings,
        model,
        ctx,
        out,
        idle_timeout: sessions.limits.idle_timeout,
        slot,
        in_flight: None,
        mailbox: None,
    };
    tokio::spawn(task.run(inbound));
    Ok(Box::pin(ReceiverStream::new(rx)))
}

/// The session's fixed settings and the per-request parts of its `SessionOpen`.
#[derive(Debug, Clone)]
struct Settings {
    cfg: SessionConfig,
    seed: Option<u64>,
    num_steps: Option<usize>,
    unnorm_key: Option<String>,
    supported: Vec<Mode>,
}

fn mode_from_pb(m: i32) -> Result<Mode, ServeError> {
    match pb::SessionMode::try_from(m) {
        Ok(pb::SessionMode::Unspecified | pb::SessionMode::Chunk) => Ok(Mode::Chunk),
        Ok(pb::SessionMode::Rtc) => Ok(Mode::Rtc),
        Ok(pb::SessionMode::Ensemble) => Ok(Mode::Ensemble),
        Ok(pb::SessionMode::Aligned) => Ok(Mode::Aligned),
        Err(_) => Err(ServeError::invalid("open.mode", format!("unknown mode {m}"))),
    }
}

fn mode_to_pb(m: Mode) -> pb::SessionMode {
    match m {
        Mode::Chunk => pb::SessionMode::Chunk,
        Mode::Rtc => pb::SessionMode::Rtc,
        Mode::Ensemble => pb::SessionMode::Ensemble,
        Mode::Aligned => pb::SessionMode::Aligned,
    }
}

fn schedule_from_pb(s: i32) -> Result<PrefixSchedule, ServeError> {
    match pb::PrefixSchedule::try_from(s) {
        Ok(pb::PrefixSchedule::Unspecified | pb::PrefixSchedule::Linear) => Ok(PrefixSchedule::Linear),
        Ok(pb::PrefixSchedule::Zeros) => Ok(PrefixSchedule::Zeros),
        Ok(pb::PrefixSchedule::Ones) => Ok(PrefixSchedule::Ones),
        Ok(pb::PrefixSchedule::Exp) => Ok(PrefixSchedule::Exp),
        Err(_) => Err(ServeError::invalid("open.rtc.schedule", format!("unknown schedule {s}"))),
    }
}

fn schedule_to_pb(s: PrefixSchedule) -> pb::PrefixSchedule {
    match s {
        PrefixSchedule::Zeros => pb::PrefixSchedule::Zeros,
        PrefixSchedule::Ones => pb::PrefixSchedule::Ones,
        PrefixSchedule::Linear => pb::PrefixSchedule::Linear,
        PrefixSchedule::Exp => pb::PrefixSchedule::Exp,
    }
}

/// The modes a model can do: every action model chunks, ensembles and replaces step-aligned;
/// real-time chunking needs an iterative sampler that takes guidance (π0, π0.5).
pub fn supported_modes(model: &Model) -> Vec<Mode> {
    let mut modes = vec![Mode::Chunk];
    if model.policy.spec().supports_guidance() {
        modes.push(Mode::Rtc);
    }
    modes.extend([Mode::Ensemble, Mode::Aligned]);
    modes
}

impl Settings {
    fn from_open(open: &pb::SessionOpen, model: &Model, limits: &ModelLimits) -> Result<Self, ServeError> {
        let spec = model.policy.spec();
        let mode = mode_from_pb(open.mode)?;
        let supported = supported_modes(model);
        if !supported.contains(&mode) {
            let names: Vec<&str> = supported.iter().map(|m| m.as_str()).collect();
            return Err(ServeError::Unsupported(format!(
                "open.mode: {} is not available for model {:?} ({}); it can do {names:?}",
                mode.as_str(),
                model.name,
                spec.family
            )));
        }
        if open.control_period_us == 0 {
            return Err(ServeError::invalid("open.control_period_us", "required (the robot's control period)"));
        }
        let h = spec.chunk_size;
        if h == 0 {
            return Err(ServeError::Unsupported(format!("model {:?} returns no action chunks", model.name)));
        }
        let mut cfg =
            SessionConfig::new(mode, h, spec.action_dim, Duration::from_micros(open.control_period_us.into()));
        cfg.history_frames = spec.history_frames;
        if open.execution_steps > 0 {
            let s = open.execution_steps as usize;
            if s > h {
                return Err(ServeError::invalid("open.execution_steps", format!("{s} exceeds the chunk size {h}")));
            }
            cfg.execution_steps = s;
            cfg.rtc.guided_horizon = h - s;
        }
        if let Some(rtc) = &open.rtc {
            cfg.rtc.schedule = schedule_from_pb(rtc.schedule)?;
            if rtc.max_guidance_weight != 0.0 {
                if !(rtc.max_guidance_weight.is_finite() && rtc.max_guidance_weight > 0.0) {
                    return Err(ServeError::invalid(
                        "open.rtc.max_guidance_weight",
                        format!("{} is not a positive number", rtc.max_guidance_weight),
                    ));
                }
                cfg.rtc.max_guidance_weight = rtc.max_guidance_weight;
            }
            if rtc.guided_horizon > 0 {
                cfg.rtc.guided_horizon = (rtc.guided_horizon as usize).min(h);
            }
            if rtc.max_delay > 0 {
                cfg.rtc.max_delay = (rtc.max_delay as usize).min(h);
            }
        }
        if open.ensemble_coeff != 0.0 {
            if !(open.ensemble_coeff.is_finite() && open.ensemble_coeff >= 0.0) {
                return Err(ServeError::invalid(
                    "open.ensemble_coeff",
                    format!("{} is not a non-negative number", open.ensemble_coeff),
                ));
            }
            cfg.ensemble_coeff = open.ensemble_coeff;
        }
        let sampling = api::sampling(open.sampling.clone(), "open.sampling", limits)?;
        if sampling.noise.is_some() {
            return Err(ServeError::invalid("open.sampling.noise", "explicit noise is not accepted in a session"));
        }
        let unnorm_key = (!open.unnorm_key.is_empty()).then(|| open.unnorm_key.clone());
        Ok(Settings { cfg, seed: sampling.seed, num_steps: sampling.num_steps, unnorm_key, supported })
    }

    fn opened(&self, model: &Model, generation: u64, idle_timeout: Duration) -> pb::SessionOpened {
        let rtc = &self.cfg.rtc;
        pb::SessionOpened {
            session_id: format!("{}-{generation}", model.name),
            generation,
            model: model.name.clone(),
            mode: mode_to_pb(self.cfg.mode).into(),
            chunk_size: self.cfg.chunk_size as u32,
            action_dim: self.cfg.action_dim as u32,
            execution_steps: self.cfg.execution_steps as u32,
            rtc: Some(pb::RtcOptions {
                schedule: schedule_to_pb(rtc.schedule).into(),
                max_guidance_weight: rtc.max_guidance_weight,
                guided_horizon: rtc.guided_horizon as u32,
                max_delay: rtc.max_delay as u32,
            }),
            supported_modes: self.supported.iter().map(|&m| mode_to_pb(m).into()).collect(),
            idle_timeout_ms: idle_timeout.as_millis() as u64,
        }
    }
}

/// An accepted observation, not yet queued.
struct Pending {
    sequence: u64,
    cursor: u64,
    observation: pb::SessionObservation,
    received: Instant,
}

/// The session's job in the model's queue or running.
struct InFlight {
    sequence: u64,
    cursor: u64,
    plan: Plan,
    received: Instant,
    preprocess: Duration,
    /// Identifies the job in the queue (its `Reply::Stream` channel); weak, so that the
    /// channel closes when the model thread drops the job.
    reply: mpsc::WeakUnboundedSender<JobEvent>,
    events: mpsc::UnboundedReceiver<JobEvent>,
}

struct SessionTask {
    state: SessionState,
    settings: Settings,
    model: Arc<Model>,
    ctx: Context,
    out: mpsc::Sender<Result<pb::SessionResponse, Status>>,
    idle_timeout: Duration,
    slot: Slot,
    in_flight: Option<InFlight>,
    mailbox: Option<Pending>,
}

/// What woke the session task.
enum Wake {
    Message(Result<Option<pb::SessionRequest>, Status>),
    Event(Option<JobEvent>),
    Idle,
    Gone,
    Shutdown,
}

impl SessionTask {
    async fn run(mut self, mut inbound: Streaming<pb::SessionRequest>) {
        let mut idle_at = tokio::time::Instant::now() + self.idle_timeout;
        loop {
            let wake = {
                let in_flight = &mut self.in_flight;
                let events = async {
                    match in_flight.as_mut() {
                        Some(f) => f.events.recv().await,
                        None => std::future::pending().await,
                    }
                };
                tokio::select! {
                    m = inbound.message() => Wake::Message(m),
                    e = events => Wake::Event(e),
                    _ = tokio::time::sleep_until(idle_at) => Wake::Idle,
                    _ = self.out.closed() => Wake::Gone,
                    _ = self.ctx.cancel.cancelled() => Wake::Shutdown,
                }
            };
            let result = match wake {
                Wake::Message(Ok(Some(msg))) => {
                    idle_at = tokio::time::Instant::now() + self.idle_timeout;
                    self.on_message(msg).await
                }
                // The client closed its side or the connection broke: free the session now.
                Wake::Message(Ok(None)) | Wake::Message(Err(_)) | Wake::Gone => break,
                Wake::Event(Some(JobEvent::Done(result))) => self.on_done(result).await,
                Wake::Event(Some(_)) => Ok(()),
                Wake::Event(None) => Err(ServeError::Unavailable("the model thread stopped".into())),
                Wake::Idle => Err(ServeError::DeadlineExceeded { waited_ms: self.idle_timeout.as_millis() as u64 }),
                Wake::Shutdown => Err(ServeError::Unavailable("the server is shutting down".into())),
            };
            if let Err(e) = result {
                tracing::debug!(model = %self.model.name, generation = self.slot.generation, error = %e, "session ended");
                let _ = self.out.send(Err(e.into())).await;
                break;
            }
        }
        // Dropping the in-flight receiver marks a queued job abandoned; the slot is given back.
        if let Some(f) = self.in_flight.take() {
            self.model.queue.withdraw(|job| is_reply(job, &f.reply));
        }
    }

    async fn send(&self, msg: pb::session_response::Msg) -> Result<(), ServeError> {
        // A closed stream is noticed by the loop (`out.closed()`).
        let _ = self.out.send(Ok(pb::SessionResponse { msg: Some(msg) })).await;
        Ok(())
    }

    async fn notice(&self, sequence: u64, kind: pb::session_notice::Kind, detail: String) -> Result<(), ServeError> {
        if kind == pb::session_notice::Kind::Superseded {
            ::metrics::counter!(metrics::SESSION_SUPERSEDED, "model" => self.model.name.clone()).increment(1);
        }
        let notice = pb::SessionNotice { sequence, kind: kind.into(), detail };
        self.send(pb::session_response::Msg::Notice(notice)).await
    }

    async fn on_message(&mut self, msg: pb::SessionRequest) -> Result<(), ServeError> {
        let obs = match msg.msg {
            Some(pb::session_request::Msg::Observation(o)) => o,
            Some(pb::session_request::Msg::Open(_)) => {
                return Err(ServeError::invalid("open", "the session is already open; open a new stream"));
            }
            None => return Err(ServeError::invalid("msg", "empty message")),
        };
        let (sequence, cursor) = (obs.sequence, obs.cursor);
        match self.state.admit(sequence, cursor)? {
            Admission::Duplicate => {
                let detail = format!("sequence {sequence} was already accepted");
                return self.notice(sequence, pb::session_notice::Kind::Duplicate, detail).await;
            }
            Admission::OutOfOrder => {
                let detail = format!("sequence {sequence} is older than an accepted observation");
                return self.notice(sequence, pb::session_notice::Kind::OutOfOrder, detail).await;
            }
            Admission::Accept => {}
        }
        let pending = Pending { sequence, cursor, observation: obs, received: Instant::now() };
        if let Some(f) = &self.in_flight {
            // Still waiting in the queue: withdraw it, it never runs.
            if self.model.queue.withdraw(|job| is_reply(job, &f.reply)).is_some() {
                let stale = f.sequence;
                self.in_flight = None;
                let detail = format!("replaced by sequence {sequence} before it ran");
                self.notice(stale, pb::session_notice::Kind::Superseded, detail).await?;
            } else {
                if let Some(old) = self.mailbox.replace(pending) {
                    let detail = format!("replaced by sequence {sequence} while an earlier observation ran");
                    self.notice(old.sequence, pb::session_notice::Kind::Superseded, detail).await?;
                }
                return Ok(());
            }
        }
        self.submit(pending).await
    }

    /// Builds, prepares (on the blocking pool) and queues one observation.
    async fn submit(&mut self, p: Pending) -> Result<(), ServeError> {
        let model = Arc::clone(&self.model);
        model.expect_serving()?;
        let reservation = model.queue.reserve()?;
        let obs = p.observation;
        let continuation = match obs.continuation {
            Some(t) if !(t.shape.is_empty() && t.values.is_empty()) => {
                Some(continuation(t, self.state.config().action_dim)?)
            }
            _ => None,
        };
        let plan = self.state.plan(p.cursor, obs.chunk_id, obs.delay.map(|d| d as usize), continuation)?;
        let limits = ModelLimits::new(model.policy.as_ref(), &self.ctx.limits)
            .with_budget(&model.name, self.ctx.pixels.of(&model.name));
        let mut observation = api::observation(obs.observation, model.policy.spec(), &limits)?;
        self.state.fill_history(&mut observation);
        let request = Request {
            observation,
            points: None,
            sampling: Sampling {
                seed: self.settings.seed.map(|s| s.wrapping_add(p.sequence)),
                noise: None,
                num_steps: self.settings.num_steps,
            },
            unnorm_key: self.settings.unnorm_key.clone(),
            guidance: plan.guidance.clone(),
        };
        let _permit = self
            .ctx
            .preprocess
            .acquire()
            .await
            .map_err(|_| ServeError::Unavailable("the server is shutting down".into()))?;
        let policy = Arc::clone(&model.policy);
        let work = move || -> Result<(Prepared, Duration), ServeError> {
            let t0 = Instant::now();
            policy.spec().validate(&request)?;
            let prepared = policy.prepare(&request)?;
            Ok((prepared, t0.elapsed()))
        };
        let (prepared, preprocess) = tokio::task::spawn_blocking(work)
            .await
            .map_err(|e| ServeError::Internal(format!("preprocessing failed: {e}")))??;
        metrics::observe(metrics::PREPROCESS_DURATION, &model.name, preprocess);
        let (tx, rx) = mpsc::unbounded_channel();
        reservation.submit(Job {
            prepared,
            received: p.received,
            enqueued: Instant::now(),
            deadline: None,
            reply: Reply::Stream(tx.clone()),
        });
        self.in_flight = Some(InFlight {
            sequence: p.sequence,
            cursor: p.cursor,
            plan,
            received: p.received,
            preprocess,
            reply: tx.downgrade(),
            events: rx,
        });
        Ok(())
    }

    async fn on_done(&mut self, result: Result<crate::worker::Finished, ServeError>) -> Result<(), ServeError> {
        let Some(f) = self.in_flight.take() else { return Ok(()) };
        let finished = result?;
        let t0 = Instant::now();
        let chunk = match finished.output {
            Output::Actions(c) => c,
            Output::Tracks(_) => return Err(ServeError::Internal("an action model returned point tracks".into())),
        };
        let (steps, dim) = (chunk.steps, chunk.dim);
        if steps != self.state.config().chunk_size || dim != self.state.config().action_dim {
            return Err(ServeError::Internal(format!("the model returned a {steps}x{dim} chunk")));
        }
        let cached = self.state.record_chunk(f.cursor, chunk.values);
        let turnaround = f.received.elapsed();
        let measured = self.state.record_turnaround(turnaround);
        ::metrics::histogram!(metrics::SESSION_DELAY_STEPS, "model" => self.model.name.clone()).record(measured as f64);
        let postprocess = t0.elapsed();
        let stats = finished.stats;
        let timing = pb::Timing {
            queue_us: micros(stats.queue),
            preprocess_us: micros(f.preprocess),
            inference_us: micros(stats.inference),
            postprocess_us: micros(postprocess),
            total_us: micros(f.received.elapsed()),
            batch_size: stats.batch_size as u32,
        };
        let msg = pb::SessionChunk {
            sequence: f.sequence,
            generation: self.slot.generation,
            chunk_id: cached.id,
            start_step: cached.start_step,
            chunk: Some(pb::ActionChunk {
                steps: steps as u32,
                dim: dim as u32,
                values: cached.values,
                tokens: chunk.tokens.unwrap_or_default(),
            }),
            execution_steps: self.state.config().execution_steps as u32,
            delay: f.plan.delay as u32,
            continuation_steps: f.plan.continuation_steps as u32,
            guided_horizon: f.plan.guided_horizon as u32,
            mode: mode_to_pb(self.state.config().mode).into(),
            timing: Some(timing),
            delay_estimate: self.state.delay_estimate() as u32,
        };
        self.send(pb::session_response::Msg::Chunk(msg)).await?;
        match self.mailbox.take() {
            Some(next) => self.submit(next).await,
            None => Ok(()),
        }
    }
}

fn is_reply(job: &Job, reply: &mpsc::WeakUnboundedSender<JobEvent>) -> bool {
    let Some(mine) = reply.upgrade() else { return false };
    matches!(&job.reply, Reply::Stream(tx) if tx.same_channel(&mine))
}

/// A continuation tensor `[rows, action_dim]` as rows of values.
fn continuation(t: pb::Tensor, action_dim: usize) -> Result<(Vec<f32>, usize), ServeError> {
    let field = "observation.continuation";
    let rows = match t.shape.as_slice() {
        [rows, dim] if *dim as usize == action_dim => *rows as usize,
        shape => {
            return Err(ServeError::invalid(
                format!("{field}.shape"),
                format!("{shape:?}, expected [rows, {action_dim}]"),
            ));
        }
    };
    if t.values.len() != rows * action_dim {
        return Err(ServeError::invalid(
            format!("{field}.values"),
            format!("{} values for shape [{rows}, {action_dim}]", t.values.len()),
        ));
    }
    a4a_models::policy::check_finite(&t.values, &format!("{field}.values"))?;
    Ok((t.values, rows))
}
