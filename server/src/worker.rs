//! The model thread: one OS thread per loaded model owns the forward passes. It warms the
//! model up, then takes batches from the model's [`ModelQueue`] and answers each job through
//! its reply channel. Candle never runs on a tokio thread.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use a4a_models::{
    BatchKey, Event, EventSink, Image, Instruction, NoEvents, Observation, Output, PointQuery, Policy, PolicyError,
    Prepared, Request, Sampling,
};
use candle_core::Device;
use tokio::sync::{mpsc, oneshot, watch};

use crate::batcher::{BatchLimits, BatchQueue, DropReason, Next, Queued, Refused};
use crate::error::ServeError;
use crate::metrics;

/// Seed of the warm-up request, so that warm-up is reproducible.
const WARMUP_SEED: u64 = 0;
/// Instruction of the warm-up request, for models that need one.
const WARMUP_INSTRUCTION: &str = "warm up";
/// What callers hear when the drain deadline cuts their request short.
const SHUTDOWN_REASON: &str = "the server is shutting down and its drain deadline has passed";

/// Where a model is in its life.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelState {
    /// Loaded; the warm-up forward has not finished.
    WarmingUp,
    /// Warmed up and serving.
    Ready,
    /// The warm-up forward failed; requests are refused with this reason.
    Failed(String),
    /// The model thread has exited.
    Stopped,
}

/// The result of a job that ran.
#[derive(Debug)]
pub struct Finished {
    /// The model output.
    pub output: Output,
    /// How it ran.
    pub stats: RunStats,
}

/// How a job ran, for its `Timing`.
#[derive(Debug, Clone, Copy)]
pub struct RunStats {
    /// From enqueueing to the start of the batch.
    pub queue: Duration,
    /// The batch's forward pass.
    pub inference: Duration,
    /// Jobs in the batch.
    pub batch_size: usize,
    /// Steps already delivered through [`JobEvent::Step`] (streams only), counted from 0.
    pub steps_sent: usize,
}

/// What a streaming job hears from the model thread.
#[derive(Debug)]
pub enum JobEvent {
    /// An action step is final.
    Step {
        /// Index in the chunk.
        index: usize,
        /// The action, robot units.
        action: Vec<f32>,
        /// Its token ids (token models).
        tokens: Option<Vec<i64>>,
        /// When the model produced it.
        at: Instant,
    },
    /// Autoregressive progress.
    Token {
        /// Step being decoded.
        step: usize,
        /// Dimension just decoded.
        dim: usize,
        /// Its token id.
        token: i64,
        /// Its value, robot units.
        value: f32,
        /// When the model produced it.
        at: Instant,
    },
    /// The job is over.
    Done(Result<Finished, ServeError>),
}

/// How the model thread answers a job.
#[derive(Debug)]
pub enum Reply {
    /// One result (Predict, PredictAffordance).
    Unary(oneshot::Sender<Result<Finished, ServeError>>),
    /// Events as they happen, then the result (PredictStream).
    Stream(mpsc::UnboundedSender<JobEvent>),
}

impl Reply {
    fn is_closed(&self) -> bool {
        match self {
            Reply::Unary(tx) => tx.is_closed(),
            Reply::Stream(tx) => tx.is_closed(),
        }
    }

    fn finish(self, result: Result<Finished, ServeError>) {
        // A send fails only when the caller has gone away, which needs no answer.
        match self {
            Reply::Unary(tx) => {
                let _ = tx.send(result);
            }
            Reply::Stream(tx) => {
                let _ = tx.send(JobEvent::Done(result));
            }
        }
    }
}

/// One admitted, preprocessed request.
#[derive(Debug)]
pub struct Job {
    /// The family's preprocessed input.
    pub prepared: Prepared,
    /// When the server received the request.
    pub received: Instant,
    /// When the job entered the queue.
    pub enqueued: Instant,
    /// When the caller stops waiting (`grpc-timeout`).
    pub deadline: Option<Instant>,
    /// Where the result goes.
    pub reply: Reply,
}

impl Queued for Job {
    fn key(&self) -> &BatchKey {
        self.prepared.batch_key()
    }
    fn enqueued(&self) -> Instant {
        self.enqueued
    }
    fn deadline(&self) -> Option<Instant> {
        self.deadline
    }
    fn abandoned(&self) -> bool {
        self.reply.is_closed()
    }
}

/// A model's queue, shared by the request handlers (producers) and the model thread.
#[derive(Debug)]
pub struct ModelQueue {
    model: String,
    state: Mutex<BatchQueue<Job>>,
    changed: Condvar,
    /// Set at the drain deadline: running forwards stop, queued jobs are refused.
    aborted: AtomicBool,
    /// Set when a hot reload replaced this version: its model thread no longer speaks for the
    /// model's readiness.
    retired: AtomicBool,
}

impl ModelQueue {
    /// An open queue for `model`.
    pub fn new(model: impl Into<String>, limits: BatchLimits) -> Arc<Self> {
        Arc::new(ModelQueue {
            model: model.into(),
            state: Mutex::new(BatchQueue::new(limits)),
            changed: Condvar::new(),
            aborted: AtomicBool::new(false),
            retired: AtomicBool::new(false),
        })
    }

    /// The batching limits.
    pub fn limits(&self) -> BatchLimits {
        self.lock().limits()
    }

    /// Admitted requests not yet in a batch.
    pub fn depth(&self) -> usize {
        self.lock().admitted()
    }

    /// Queued jobs whose caller still waits (the rest are dropped before the next batch).
    pub fn live(&self) -> usize {
        self.lock().live()
    }

    // The state has no invariant a panic could break half-way, so a poisoned lock is usable.
    fn lock(&self) -> MutexGuard<'_, BatchQueue<Job>> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn record_depth(&self, q: &BatchQueue<Job>) {
        ::metrics::gauge!(metrics::QUEUE_DEPTH, "model" => self.model.clone()).set(q.admitted() as f64);
    }

    /// Admits one request, before it is preprocessed.
    pub fn reserve(self: &Arc<Self>) -> Result<Reservation, ServeError> {
        let mut q = self.lock();
        match q.reserve() {
            Ok(()) => {
                self.record_depth(&q);
                Ok(Reservation { queue: Some(Arc::clone(self)) })
            }
            Err(Refused::Full) => {
                Err(ServeError::Overloaded { model: self.model.clone(), capacity: q.limits().queue_capacity })
            }
            Err(Refused::Closed) => Err(ServeError::Unavailable("the server is shutting down".into())),
        }
    }

    /// Takes a queued job back before it joins a batch; `None` when `pred` matches no queued
    /// job (it runs or ran already).
    pub fn withdraw(&self, pred: impl FnMut(&Job) -> bool) -> Option<Job> {
        let mut q = self.lock();
        let job = q.withdraw(pred);
        if job.is_some() {
            self.record_depth(&q);
        }
        job
    }

    /// Stops admitting; the model thread runs what is queued, then exits.
    pub fn close(&self) {
        self.lock().close();
        self.changed.notify_all();
    }

    /// Stops at once (the drain deadline): closes the queue, answers what is queued with
    /// UNAVAILABLE, and makes the running forward (or warm-up) stop at its next check.
    pub fn abort(&self) {
        self.aborted.store(true, Ordering::SeqCst);
        self.close();
    }

    /// Marks this version as replaced by a hot reload (it keeps serving its holders).
    pub fn retire(&self) {
        self.retired.store(true, Ordering::SeqCst);
    }

    /// Whether [`ModelQueue::retire`] was called.
    pub fn is_retired(&self) -> bool {
        self.retired.load(Ordering::SeqCst)
    }

    /// Whether [`ModelQueue::abort`] was called.
    pub fn is_aborted(&self) -> bool {
        self.aborted.load(Ordering::SeqCst)
    }

    fn is_closed(&self) -> bool {
        self.lock().is_closed()
    }

    /// Blocks until a batch is ready; `None` once the queue is closed and empty, or aborted.
    fn next_batch(&self) -> Option<Vec<Job>> {
        let mut q = self.lock();
        loop {
            let now = Instant::now();
            if self.is_aborted() {
                // A closed queue hands out every queued job without waiting.
                q.prune(now);
                while let Next::Batch(batch) = q.next(now) {
                    for job in batch {
                        job.reply.finish(Err(ServeError::Unavailable(SHUTDOWN_REASON.into())));
                    }
                }
                self.record_depth(&q);
                return None;
            }
            for (job, reason) in q.prune(now) {
                ::metrics::counter!(metrics::JOBS_DROPPED, "model" => self.model.clone(), "reason" => reason.as_str())
                    .increment(1);
                if reason == DropReason::DeadlineExceeded {
                    let waited_ms = now.duration_since(job.received).as_millis() as u64;
                    job.reply.finish(Err(ServeError::DeadlineExceeded { waited_ms }));
                }
            }
            match q.next(now) {
                Next::Batch(batch) => {
                    self.record_depth(&q);
                    return Some(batch);
                }
                Next::WaitUntil(at) => {
                    let wait = at.saturating_duration_since(now);
                    q = self.changed.wait_timeout(q, wait).unwrap_or_else(PoisonError::into_inner).0;
                }
                Next::Idle => q = self.changed.wait(q).unwrap_or_else(PoisonError::into_inner),
                Next::Finished => return None,
            }
        }
    }
}

/// An admitted request's slot in the queue; given back if dropped before [`Reservation::submit`].
#[derive(Debug)]
pub struct Reservation {
    queue: Option<Arc<ModelQueue>>,
}

impl Reservation {
    /// Queues the job in the reserved slot and wakes the model thread.
    pub fn submit(mut self, job: Job) {
        if let Some(queue) = self.queue.take() {
            if queue.is_aborted() {
                // The model thread has stopped taking jobs; answer now rather than never.
                queue.release_one();
                job.reply.finish(Err(ServeError::Unavailable(SHUTDOWN_REASON.into())));
                return;
            }
            let mut q = queue.lock();
            q.push_reserved(job);
            queue.record_depth(&q);
            drop(q);
            queue.changed.notify_one();
        }
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        if let Some(queue) = self.queue.take() {
            queue.release_one();
        }
    }
}

impl ModelQueue {
    fn release_one(&self) {
        let mut q = self.lock();
        q.release();
        self.record_depth(&q);
        drop(q);
        // A draining model thread may be waiting for this reservation to resolve.
        self.changed.notify_one();
    }
}

/// What a model thread needs.
pub struct Worker {
    /// Model name (thread name, logs, metric labels).
    pub name: String,
    /// The model.
    pub policy: Arc<dyn Policy>,
    /// Its device; every forward runs inside `device.with_context`.
    pub device: Device,
    /// Its queue.
    pub queue: Arc<ModelQueue>,
    /// Where the thread publishes the model's state.
    pub state: watch::Sender<ModelState>,
}

impl Worker {
    /// Starts the model thread.
    pub fn spawn(self) -> std::io::Result<JoinHandle<()>> {
        std::thread::Builder::new().name(format!("model-{}", self.name)).spawn(move || self.run())
    }

    fn run(self) {
        match self.warm_up() {
            Ok(took) => {
                tracing::info!(model = %self.name, ms = took.as_secs_f64() * 1e3, "warm-up forward done; serving");
                ::metrics::gauge!(metrics::WARMUP_DURATION, "model" => self.name.clone()).set(took.as_secs_f64());
                ::metrics::gauge!(metrics::MODEL_READY, "model" => self.name.clone()).set(1.0);
                self.state.send_replace(ModelState::Ready);
            }
            Err(_) if self.queue.is_closed() => {
                tracing::info!(model = %self.name, "warm-up stopped: the server is shutting down");
                self.state.send_replace(ModelState::Failed("the server shut down during warm-up".into()));
            }
            Err(e) => {
                tracing::error!(model = %self.name, error = %e, "warm-up forward failed; the model will not serve");
                self.state.send_replace(ModelState::Failed(format!("warm-up forward failed: {e}")));
            }
        }
        while let Some(batch) = self.queue.next_batch() {
            self.run_batch(batch);
        }
        if !self.queue.is_retired() {
            ::metrics::gauge!(metrics::MODEL_READY, "model" => self.name.clone()).set(0.0);
        }
        self.state.send_replace(ModelState::Stopped);
        tracing::info!(model = %self.name, "model thread stopped");
    }

    fn warm_up(&self) -> Result<Duration, ServeError> {
        let request = warmup_request(self.policy.as_ref());
        let t0 = Instant::now();
        let prepared = self.policy.prepare(&request)?;
        // Nobody waits for a warm-up: it stops as soon as the drain begins.
        let queue = Arc::clone(&self.queue);
        let stop: a4a_models::StopCondition = Arc::new(move || queue.is_aborted() || queue.is_closed());
        let outputs = self.forward(&[&prepared], &mut NoEvents, stop)?;
        if outputs.len() != 1 {
            return Err(ServeError::Internal(format!("{} outputs for a batch of 1", outputs.len())));
        }
        if let Some(what) = outputs.first().and_then(non_finite) {
            return Err(ServeError::Internal(format!("the warm-up request gave {what}")));
        }
        Ok(t0.elapsed())
    }

    fn forward(
        &self,
        batch: &[&Prepared],
        events: &mut (dyn EventSink + Send),
        stop: a4a_models::StopCondition,
    ) -> Result<Vec<Output>, ServeError> {
        let policy = self.policy.as_ref();
        // `with_context` runs the forward on candle's pool thread, where the stop must be.
        let run = AssertUnwindSafe(|| {
            self.device.with_context(move || a4a_models::with_stop(stop, || policy.forward(batch, events)))
        });
        match std::panic::catch_unwind(run) {
            Ok(result) => Ok(result?),
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                Err(ServeError::Internal(format!("the model panicked: {what}")))
            }
        }
    }

    fn run_batch(&self, jobs: Vec<Job>) {
        let started = Instant::now();
        let batch_size = jobs.len();
        ::metrics::histogram!(metrics::BATCH_SIZE, "model" => self.name.clone()).record(batch_size as f64);
        for job in &jobs {
            metrics::observe(metrics::QUEUE_DURATION, &self.name, started.duration_since(job.enqueued));
        }
        // The stop condition shares the jobs with the router for the length of the forward.
        let jobs = Arc::new(jobs);
        let stop: a4a_models::StopCondition = {
            let (jobs, queue) = (Arc::clone(&jobs), Arc::clone(&self.queue));
            Arc::new(move || batch_should_stop(&jobs, &queue))
        };
        let prepared: Vec<&Prepared> = jobs.iter().map(|j| &j.prepared).collect();
        let mut router = EventRouter {
            model: &self.name,
            jobs: &jobs,
            sent: vec![0; batch_size],
            poisoned: vec![false; batch_size],
        };
        let result = self.forward(&prepared, &mut router, stop);
        let (sent, poisoned) = (router.sent, router.poisoned);
        drop(prepared);
        let inference = started.elapsed();
        metrics::observe(metrics::INFERENCE_DURATION, &self.name, inference);
        let Ok(jobs) = Arc::try_unwrap(jobs) else {
            // Unreachable: `with_stop` dropped the only other handle. The callers hear that
            // the model thread dropped their jobs.
            tracing::error!(model = %self.name, "a batch's jobs are still shared after its forward");
            return;
        };
        match result {
            Err(e)
                if matches!(e, ServeError::Policy(PolicyError::Cancelled)) || batch_should_stop(&jobs, &self.queue) =>
            {
                tracing::info!(model = %self.name, batch_size, "forward stopped: its callers left, their deadlines passed, or the drain deadline did");
                ::metrics::counter!(metrics::FORWARDS_STOPPED, "model" => self.name.clone()).increment(1);
                let now = Instant::now();
                for job in jobs {
                    let error = if self.queue.is_aborted() {
                        ServeError::Unavailable(SHUTDOWN_REASON.into())
                    } else if job.deadline.is_some_and(|d| d <= now) {
                        ServeError::DeadlineExceeded { waited_ms: now.duration_since(job.received).as_millis() as u64 }
                    } else {
                        ServeError::Policy(PolicyError::Cancelled)
                    };
                    job.reply.finish(Err(error));
                }
            }
            Ok(outputs) if outputs.len() == batch_size => {
                for (((job, output), steps_sent), poisoned) in jobs.into_iter().zip(outputs).zip(sent).zip(poisoned) {
                    if let Some(what) = non_finite(&output).or(poisoned.then_some("non-finite streamed values")) {
                        job.reply.finish(Err(self.non_finite_error(what)));
                        continue;
                    }
                    let queue = started.duration_since(job.enqueued);
                    let stats = RunStats { queue, inference, batch_size, steps_sent };
                    job.reply.finish(Ok(Finished { output, stats }));
                }
            }
            Ok(outputs) => {
                let msg = format!("the model returned {} outputs for a batch of {batch_size}", outputs.len());
                tracing::error!(model = %self.name, "{msg}");
                for job in jobs {
                    job.reply.finish(Err(ServeError::Internal(msg.clone())));
                }
            }
            Err(e) => {
                tracing::warn!(model = %self.name, batch_size, error = %e, "batch failed");
                for job in jobs {
                    job.reply.finish(Err(duplicate(&e)));
                }
            }
        }
    }
}

impl Worker {
    /// Logs and counts a non-finite output; its caller gets INTERNAL instead of the values.
    fn non_finite_error(&self, what: &str) -> ServeError {
        tracing::error!(model = %self.name, what, "the model produced non-finite values; answering INTERNAL");
        ::metrics::counter!(metrics::NONFINITE_OUTPUTS, "model" => self.name.clone()).increment(1);
        ServeError::Internal(format!("model {:?} produced non-finite values ({what})", self.name))
    }
}

/// Whether a running batch should stop: the drain deadline has passed, or no caller of the
/// batch still waits (each left or saw its deadline pass).
fn batch_should_stop(jobs: &[Job], queue: &ModelQueue) -> bool {
    if queue.is_aborted() {
        return true;
    }
    let now = Instant::now();
    jobs.iter().all(|j| j.reply.is_closed() || j.deadline.is_some_and(|d| d <= now))
}

/// Describes the first NaN or infinity of an output, if any.
fn non_finite(output: &Output) -> Option<&'static str> {
    let (values, what): (&[f32], &'static str) = match output {
        Output::Actions(chunk) => (&chunk.values, "action chunk"),
        Output::Tracks(tracks) => (&tracks.xyz, "point tracks"),
    };
    values.iter().any(|v| !v.is_finite()).then_some(what)
}

/// One copy of a batch's error per job (errors are not `Clone`: candle errors carry sources).
fn duplicate(e: &ServeError) -> ServeError {
    match e {
        ServeError::Policy(PolicyError::InvalidInput { field, reason }) => ServeError::invalid(field, reason),
        ServeError::Policy(PolicyError::WrongStage { stage, reason }) => {
            ServeError::Policy(PolicyError::WrongStage { stage: *stage, reason: reason.clone() })
        }
        other if other.code() == tonic::Code::Internal => ServeError::Internal(other.to_string()),
        other => ServeError::Unavailable(other.to_string()),
    }
}

/// Sends each batch item's events to that job's stream as they happen.
struct EventRouter<'a> {
    model: &'a str,
    jobs: &'a [Job],
    sent: Vec<usize>,
    /// Items that emitted a non-finite value: nothing more of theirs is streamed, and their
    /// result becomes INTERNAL.
    poisoned: Vec<bool>,
}

impl EventSink for EventRouter<'_> {
    fn emit(&mut self, event: Event) {
        let at = Instant::now();
        let item = match &event {
            Event::Step { item, .. } | Event::Token { item, .. } => *item,
        };
        let Some(Job { reply: Reply::Stream(tx), .. }) = self.jobs.get(item) else { return };
        let finite = match &event {
            Event::Step { action, .. } => action.iter().all(|v| v.is_finite()),
            Event::Token { value, .. } => value.is_finite(),
        };
        if !finite && !self.poisoned[item] {
            tracing::warn!(model = %self.model, item, "a streamed value is not finite; the stream stops");
        }
        if !finite || self.poisoned[item] {
            self.poisoned[item] = true;
            return;
        }
        let ev = match event {
            Event::Step { index, action, tokens, .. } => {
                self.sent[item] = self.sent[item].max(index + 1);
                JobEvent::Step { index, action, tokens, at }
            }
            Event::Token { step, dim, token, value, .. } => JobEvent::Token { step, dim, token, value, at },
        };
        let _ = tx.send(ev);
    }
}

/// A request every model accepts: blank images at each camera's working size, zero state,
/// an instruction when needed, zero query points, a fixed seed, a dataset key when required.
pub fn warmup_request(policy: &dyn Policy) -> Request {
    let spec = policy.spec();
    let images = spec
        .cameras
        .iter()
        .map(|c| {
            let pixels = a4a_models::Pixels::Rgb8(vec![0; c.height * c.width * 3]);
            (c.name.clone(), Image { height: c.height, width: c.width, pixels })
        })
        .collect();
    let instruction =
        if spec.needs_instruction { Instruction::Text(WARMUP_INSTRUCTION.into()) } else { Instruction::None };
    let points = spec.affordance.as_ref().map(|a| PointQuery {
        num_points: a.num_points,
        frames: a.context_frames,
        xyz: vec![0.0; a.num_points * a.context_frames * 3],
        valid: vec![true; a.num_points],
        horizon: a.horizon,
    });
    let sampling = Sampling { seed: Some(WARMUP_SEED), ..Default::default() };
    Request {
        observation: Observation {
            images,
            state: spec.state_dim.map(|d| vec![0.0; d]),
            instruction,
            history: Vec::new(),
        },
        points,
        sampling,
        // A model with several datasets and no default (OpenVLA's base checkpoint) needs a key.
        unnorm_key: if spec.default_unnorm_key.is_none() { spec.unnorm_keys.first().cloned() } else { None },
        guidance: None,
    }
}
