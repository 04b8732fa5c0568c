//! A robot's end of the `Session` stream: the handle owns the control clock.
//!
//! The robot loop calls [`Session::tick`] once per control period. Each tick pops the action of
//! the current absolute step (or reports a miss and holds), and when the schedule runs low it
//! captures an observation through the caller's closure and sends it with the step cursor, all
//! without waiting: the stream is serviced by a background task, and arriving chunks are merged
//! into the schedule by absolute step. The delay estimate is the number of steps that actually
//! passed between sending an observation and merging its chunk (exact and free of clock skew),
//! and it is sent with every observation as LeRobot's `delay`.
//!
//! [`Clock`] is the schedule and trigger logic on its own, synchronous and testable.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use a4a_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

use crate::{Client, ClientError, Observation, Result};

pub use a4a_proto::v1::{RtcOptions, SessionMode};

/// Delay samples the estimate looks back over.
pub const DELAY_WINDOW: usize = 16;
/// Observations buffered towards the server.
const SEND_BUFFER: usize = 4;

/// How to open a session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOptions {
    /// Model name.
    pub model: String,
    /// Chunking mode.
    pub mode: SessionMode,
    /// One control tick.
    pub control_period: Duration,
    /// Actions executed per chunk (s); 0 leaves the server's default.
    pub execution_steps: u32,
    /// Real-time chunking settings.
    pub rtc: Option<RtcOptions>,
    /// Sampler seed (observation `sequence` is sampled with seed + sequence).
    pub seed: Option<u64>,
    /// Extra steps of margin on top of the delay estimate when deciding to request.
    pub margin: usize,
}

impl SessionOptions {
    /// Options for `model` in `mode` at `control_period`, defaults elsewhere.
    pub fn new(model: impl Into<String>, mode: SessionMode, control_period: Duration) -> Self {
        SessionOptions {
            model: model.into(),
            mode,
            control_period,
            execution_steps: 0,
            rtc: None,
            seed: None,
            margin: 1,
        }
    }

    fn open(&self) -> pb::SessionOpen {
        pb::SessionOpen {
            model: self.model.clone(),
            mode: self.mode.into(),
            control_period_us: self.control_period.as_micros().min(u128::from(u32::MAX)) as u32,
            execution_steps: self.execution_steps,
            sampling: Some(pb::Sampling { seed: self.seed, noise: None, num_steps: 0 }),
            rtc: self.rtc,
            ensemble_coeff: 0.0,
            unnorm_key: String::new(),
        }
    }
}

/// What one tick did.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// The absolute step this tick stood for.
    pub step: u64,
    /// The action to execute; `None` is a miss (no action for this step: hold the last one).
    pub action: Option<Vec<f32>>,
    /// The chunk the action came from.
    pub chunk_id: u64,
    /// The observation sent this tick, if any: its sequence number.
    pub sent: Option<u64>,
}

/// One scheduled action.
#[derive(Debug, Clone, PartialEq)]
pub struct Scheduled {
    /// The action, robot units.
    pub action: Vec<f32>,
    /// The chunk it came from.
    pub chunk_id: u64,
}

#[derive(Debug, Clone, Copy)]
struct Outstanding {
    sequence: u64,
    cursor: u64,
    /// Give up waiting (reply lost) at this step.
    expires: u64,
}

/// The control clock: the executed step, the schedule by absolute step, the request trigger
/// and the delay estimate. No I/O.
#[derive(Debug)]
pub struct Clock {
    mode: SessionMode,
    chunk_size: usize,
    execution_steps: usize,
    margin: usize,
    step: u64,
    schedule: BTreeMap<u64, Scheduled>,
    next_sequence: u64,
    last_applied: Option<u64>,
    outstanding: Option<Outstanding>,
    delays: VecDeque<usize>,
    missed: u64,
}

impl Clock {
    /// A clock at step 0 for chunks of `chunk_size`, `execution_steps` executed per chunk.
    pub fn new(mode: SessionMode, chunk_size: usize, execution_steps: usize, margin: usize) -> Self {
        Clock {
            mode,
            chunk_size,
            execution_steps: execution_steps.clamp(1, chunk_size.max(1)),
            margin,
            step: 0,
            schedule: BTreeMap::new(),
            next_sequence: 1,
            last_applied: None,
            outstanding: None,
            delays: VecDeque::new(),
            missed: 0,
        }
    }

    /// The next step to execute (the cursor).
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Ticks that found no action.
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// The delay estimate in steps: the largest recent measured one.
    pub fn delay(&self) -> Option<usize> {
        self.delays.iter().copied().max()
    }

    /// Scheduled actions from the current step on.
    pub fn remaining(&self) -> usize {
        self.schedule.range(self.step..).count()
    }

    /// Whether an observation should be sent now: nothing outstanding (or its reply is
    /// overdue) and the schedule will run out before a new chunk can arrive.
    pub fn should_request(&self) -> bool {
        if self.outstanding.is_some_and(|o| self.step < o.expires) {
            return false;
        }
        let d = self.delay().unwrap_or(0);
        let refill = (self.chunk_size - self.execution_steps).max(d + 1 + self.margin);
        self.remaining() <= refill
    }

    /// Records an observation sent at the current step; returns its sequence and cursor.
    pub fn request_sent(&mut self) -> (u64, u64) {
        let sequence = self.next_sequence;
        self.next_sequence += 1;
        let patience = 2 * self.delay().unwrap_or(self.chunk_size) + self.chunk_size;
        self.outstanding = Some(Outstanding { sequence, cursor: self.step, expires: self.step + patience as u64 });
        (sequence, self.step)
    }

    /// Pops the action of the current step and advances the clock; `None` is a miss.
    pub fn pop(&mut self) -> (u64, Option<Scheduled>) {
        let step = self.step;
        let got = self.schedule.remove(&step);
        // Steps before the cursor can never run; drop what a late chunk left there.
        self.schedule = self.schedule.split_off(&step);
        if got.is_none() {
            self.missed += 1;
        }
        self.step += 1;
        (step, got)
    }

    /// A notice for `sequence`: that observation will bring no chunk.
    pub fn notice(&mut self, sequence: u64) {
        if self.outstanding.is_some_and(|o| o.sequence == sequence) {
            self.outstanding = None;
        }
    }

    /// Merges a chunk: stale or duplicated chunks (`sequence` not newer than the last merged)
    /// are dropped; CHUNK appends after what is scheduled, the other modes replace every step
    /// from the current one on. Returns whether it was merged.
    pub fn merge(&mut self, chunk: &pb::SessionChunk, values: &[f32], dim: usize) -> bool {
        if self.last_applied.is_some_and(|last| chunk.sequence <= last) || dim == 0 {
            return false;
        }
        self.last_applied = Some(chunk.sequence);
        if let Some(o) = self.outstanding.filter(|o| o.sequence == chunk.sequence) {
            self.outstanding = None;
            let measured = self.step.saturating_sub(o.cursor) as usize;
            if self.delays.len() == DELAY_WINDOW {
                self.delays.pop_front();
            }
            self.delays.push_back(measured.min(self.chunk_size));
        }
        let start = chunk.start_step;
        let append_after = match self.mode {
            SessionMode::Chunk | SessionMode::Unspecified => self.schedule.keys().next_back().map(|&s| s + 1),
            _ => None,
        };
        let from = append_after.unwrap_or(self.step).max(self.step);
        if append_after.is_none() {
            self.schedule = self.schedule.split_off(&self.step);
            self.schedule.retain(|&s, _| s < from);
        }
        for (j, action) in values.chunks(dim).enumerate() {
            let s = start + j as u64;
            if s >= from {
                self.schedule.insert(s, Scheduled { action: action.to_vec(), chunk_id: chunk.chunk_id });
            }
        }
        true
    }
}

struct Shared {
    clock: Clock,
    /// Chunks as merged, for callers that audit what ran: (chunk id, start step, values).
    chunks: Vec<(u64, u64, Vec<f32>)>,
    error: Option<ClientError>,
    dim: usize,
}

/// An open session (async). Ticking never waits for the network.
pub struct Session {
    shared: Arc<Mutex<Shared>>,
    tx: mpsc::Sender<pb::SessionRequest>,
    opened: pb::SessionOpened,
    reader: tokio::task::JoinHandle<()>,
}

impl Session {
    /// Opens a session on `client` and starts servicing it in the background.
    pub async fn open(client: &Client, options: SessionOptions) -> Result<Self> {
        let (tx, rx) = mpsc::channel(SEND_BUFFER);
        let open = pb::SessionRequest { msg: Some(pb::session_request::Msg::Open(options.open())) };
        tx.send(open).await.map_err(|_| ClientError::InvalidRequest("session closed".into()))?;
        let mut responses = client.raw().session(ReceiverStream::new(rx)).await?.into_inner();
        let opened = match responses.next().await {
            Some(Ok(pb::SessionResponse { msg: Some(pb::session_response::Msg::Opened(o)) })) => o,
            Some(Ok(other)) => {
                return Err(ClientError::InvalidResponse(format!("expected SessionOpened, got {other:?}")));
            }
            Some(Err(status)) => return Err(status.into()),
            None => return Err(ClientError::InvalidResponse("the session ended before it opened".into())),
        };
        let clock =
            Clock::new(options.mode, opened.chunk_size as usize, opened.execution_steps as usize, options.margin);
        let shared =
            Arc::new(Mutex::new(Shared { clock, chunks: Vec::new(), error: None, dim: opened.action_dim as usize }));
        let reader = tokio::spawn(read(responses, Arc::clone(&shared)));
        Ok(Session { shared, tx, opened, reader })
    }

    /// What the server said at open.
    pub fn opened(&self) -> &pb::SessionOpened {
        &self.opened
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        // Plain data; a panic elsewhere leaves it consistent.
        self.shared.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// One control tick: sends an observation from `observe` when the schedule runs low (the
    /// observation is taken before this tick's action executes, so its cursor is this step),
    /// then pops this step's action. Never waits; fails once the stream has failed.
    pub fn tick(&self, observe: impl FnOnce() -> Observation) -> Result<Tick> {
        let mut shared = self.lock();
        if let Some(e) = shared.error.take() {
            return Err(e);
        }
        let mut sent = None;
        if shared.clock.should_request() && self.tx.capacity() > 0 {
            let delay = shared.clock.delay();
            let (sequence, cursor) = shared.clock.request_sent();
            let msg = pb::SessionObservation {
                sequence,
                cursor,
                observation: Some(observe().into_proto()),
                delay: delay.map(|d| d as u32),
                chunk_id: 0,
                continuation: None,
            };
            let req = pb::SessionRequest { msg: Some(pb::session_request::Msg::Observation(msg)) };
            if self.tx.try_send(req).is_ok() {
                sent = Some(sequence);
            } else {
                shared.clock.notice(sequence);
            }
        }
        let (step, got) = shared.clock.pop();
        Ok(match got {
            Some(s) => Tick { step, action: Some(s.action), chunk_id: s.chunk_id, sent },
            None => Tick { step, action: None, chunk_id: 0, sent },
        })
    }

    /// Ticks that found no action so far.
    pub fn missed(&self) -> u64 {
        self.lock().clock.missed()
    }

    /// The current delay estimate, steps.
    pub fn delay(&self) -> Option<usize> {
        self.lock().clock.delay()
    }

    /// Every chunk merged so far: (chunk id, start step, values row-major).
    pub fn merged_chunks(&self) -> Vec<(u64, u64, Vec<f32>)> {
        self.lock().chunks.clone()
    }

    /// Closes the session (the server frees it at once).
    pub fn close(self) {
        self.reader.abort();
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

async fn read(mut responses: tonic::Streaming<pb::SessionResponse>, shared: Arc<Mutex<Shared>>) {
    loop {
        let msg = responses.next().await;
        let mut s = shared.lock().unwrap_or_else(PoisonError::into_inner);
        match msg {
            Some(Ok(pb::SessionResponse { msg: Some(pb::session_response::Msg::Chunk(c)) })) => {
                let (values, dim) = match &c.chunk {
                    Some(a) => (a.values.clone(), a.dim as usize),
                    None => (Vec::new(), 0),
                };
                if dim != s.dim || values.len() % dim.max(1) != 0 {
                    s.error =
                        Some(ClientError::InvalidResponse(format!("chunk of dim {dim}, the session has {}", s.dim)));
                    return;
                }
                if s.clock.merge(&c, &values, dim) {
                    s.chunks.push((c.chunk_id, c.start_step, values));
                }
            }
            Some(Ok(pb::SessionResponse { msg: Some(pb::session_response::Msg::Notice(n)) })) => {
                s.clock.notice(n.sequence);
            }
            Some(Ok(_)) => {}
            Some(Err(status)) => {
                s.error = Some(status.into());
                return;
            }
            None => {
                s.error = Some(ClientError::InvalidResponse("the server ended the session".into()));
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(sequence: u64, id: u64, start: u64, base: f32, steps: usize) -> (pb::SessionChunk, Vec<f32>) {
        let c = pb::SessionChunk { sequence, chunk_id: id, start_step: start, ..Default::default() };
        (c, (0..steps).map(|j| base + j as f32).collect())
    }

    #[test]
    fn replace_merges_by_absolute_step_and_measures_the_delay() {
        let mut clock = Clock::new(SessionMode::Rtc, 8, 4, 1);
        assert!(clock.should_request());
        let (seq, cursor) = clock.request_sent();
        assert_eq!((seq, cursor), (1, 0));
        assert!(!clock.should_request(), "one observation outstanding");
        for _ in 0..3 {
            assert!(clock.pop().1.is_none());
        }
        assert_eq!(clock.missed(), 3);
        let (c, v) = chunk(1, 1, 0, 0.0, 8);
        assert!(clock.merge(&c, &v, 1));
        assert_eq!(clock.delay(), Some(3));
        let (step, got) = clock.pop();
        assert_eq!((step, got.map(|s| s.action[0])), (3, Some(3.0)), "steps already past are skipped");
        // Not yet low: 4 remain of refill max(8 - 4, 3 + 1 + 1) = 5 → request.
        assert!(clock.should_request());
        let (seq, cursor) = clock.request_sent();
        assert_eq!((seq, cursor), (2, 4));
        clock.pop();
        clock.pop();
        let (c, v) = chunk(2, 2, 4, 100.0, 8);
        assert!(clock.merge(&c, &v, 1));
        assert_eq!(clock.pop().1.map(|s| (s.action[0], s.chunk_id)), Some((102.0, 2)));
        // A duplicate or older chunk never overwrites a fresher one.
        let (c, v) = chunk(1, 1, 0, 0.0, 8);
        assert!(!clock.merge(&c, &v, 1));
        assert_eq!(clock.pop().1.map(|s| s.action[0]), Some(103.0));
    }

    #[test]
    fn chunk_mode_appends_after_the_schedule() {
        let mut clock = Clock::new(SessionMode::Chunk, 4, 4, 0);
        clock.request_sent();
        let (c, v) = chunk(1, 1, 0, 0.0, 4);
        clock.merge(&c, &v, 1);
        clock.pop();
        clock.request_sent();
        let (c, v) = chunk(2, 2, 1, 10.0, 4);
        clock.merge(&c, &v, 1);
        let got: Vec<f32> = (0..4).filter_map(|_| clock.pop().1.map(|s| s.action[0])).collect();
        assert_eq!(got, vec![1.0, 2.0, 3.0, 13.0]);
    }

    #[test]
    fn a_lost_reply_is_re_requested_after_its_patience() {
        let mut clock = Clock::new(SessionMode::Rtc, 4, 2, 0);
        clock.request_sent();
        let mut ticks = 0;
        while !clock.should_request() {
            clock.pop();
            ticks += 1;
        }
        assert_eq!(ticks, 2 * 4 + 4);
        clock.notice(99);
        let (seq, _) = clock.request_sent();
        clock.notice(seq);
        assert!(clock.should_request(), "a notice for the outstanding sequence frees the trigger");
    }
}
