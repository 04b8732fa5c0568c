//! What the server keeps per session, as a plain synchronous struct (tested without async):
//! sequence and cursor checks, the last chunks, the delay estimate, Octo's observation history,
//! and the per-mode work on a finished chunk (real-time chunking prefix, temporal ensembling).
//!
//! Chunks are cached as they were returned (robot units); a real-time chunking prefix is handed
//! to the policy as [`ActionSpace::Robot`] and the policy maps it back into the sampler's space
//! with the checkpoint's own statistics, the exact inverse of the postprocessing it ran.

use std::collections::VecDeque;
use std::time::Duration;

use a4a_models::rtc::{DEFAULT_MAX_GUIDANCE_WEIGHT, PrefixSchedule};
use a4a_models::{ActionSpace, Frame, Guidance, Observation};

use crate::error::ServeError;

/// Turnaround samples the delay estimate looks back over.
pub const DELAY_WINDOW: usize = 16;
/// Chunks kept for prefixes (RTC) and at least this many for ensembling.
pub const MIN_CACHED_CHUNKS: usize = 4;
/// Upper bound of the cache, whatever the ensembling overlap asks.
pub const MAX_CACHED_CHUNKS: usize = 64;
/// ACT's temporal ensembling coefficient.
pub const DEFAULT_ENSEMBLE_COEFF: f32 = 0.01;

/// The session modes (see `SessionMode` in the proto).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Independent chunks, appended by the client.
    Chunk,
    /// Real-time chunking: guided toward the chunk being executed.
    Rtc,
    /// Temporal ensembling of every cached prediction of a step.
    Ensemble,
    /// Step-aligned replacement by the client.
    Aligned,
}

impl Mode {
    /// Stable name, used in messages and docs.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Chunk => "CHUNK",
            Mode::Rtc => "RTC",
            Mode::Ensemble => "ENSEMBLE",
            Mode::Aligned => "ALIGNED",
        }
    }
}

/// Real-time chunking settings after defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtcSettings {
    /// Weight fall-off.
    pub schedule: PrefixSchedule,
    /// β.
    pub max_guidance_weight: f32,
    /// End of the guided region from the chunk's start.
    pub guided_horizon: usize,
    /// Largest delay used.
    pub max_delay: usize,
}

/// A session's fixed settings, after defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    /// The mode.
    pub mode: Mode,
    /// Actions per chunk (H).
    pub chunk_size: usize,
    /// Values per action.
    pub action_dim: usize,
    /// Actions executed per chunk (s).
    pub execution_steps: usize,
    /// One control step.
    pub control_period: Duration,
    /// RTC settings.
    pub rtc: RtcSettings,
    /// Temporal ensembling coefficient m.
    pub ensemble_coeff: f32,
    /// Earlier frames the model reads (Octo's window minus one).
    pub history_frames: usize,
}

impl SessionConfig {
    /// Defaults of the optional settings, for a model of `chunk_size` actions of `action_dim`.
    pub fn new(mode: Mode, chunk_size: usize, action_dim: usize, control_period: Duration) -> Self {
        let execution_steps = match mode {
            Mode::Chunk => chunk_size,
            _ => chunk_size.div_ceil(2),
        }
        .max(1);
        SessionConfig {
            mode,
            chunk_size,
            action_dim,
            execution_steps,
            control_period,
            rtc: RtcSettings {
                schedule: PrefixSchedule::Linear,
                max_guidance_weight: DEFAULT_MAX_GUIDANCE_WEIGHT,
                guided_horizon: chunk_size - execution_steps.min(chunk_size),
                max_delay: chunk_size / 2,
            },
            ensemble_coeff: DEFAULT_ENSEMBLE_COEFF,
            history_frames: 0,
        }
    }

    fn cache_len(&self) -> usize {
        let overlap = self.chunk_size.div_ceil(self.execution_steps.max(1)) + 1;
        overlap.clamp(MIN_CACHED_CHUNKS, MAX_CACHED_CHUNKS)
    }
}

/// A chunk the session returned.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedChunk {
    /// Its id (SessionChunk.chunk_id).
    pub id: u64,
    /// Absolute step of its first action.
    pub start_step: u64,
    /// `chunk_size × action_dim` values, robot units, as returned by the model.
    pub values: Vec<f32>,
}

/// What to do with an observation, decided from its sequence number alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Newer than every accepted one: run it (or keep it in the mailbox).
    Accept,
    /// Equal to the last accepted sequence.
    Duplicate,
    /// Below the last accepted sequence.
    OutOfOrder,
}

/// The guidance of one observation and what the chunk reports about it.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Guidance for the policy; `None` for a cold start or a mode without guidance.
    pub guidance: Option<Guidance>,
    /// Delay used (capped at the guided horizon, as the weights cap it).
    pub delay: usize,
    /// Continuation rows used.
    pub continuation_steps: usize,
    /// Guided horizon used (clamped to the continuation).
    pub guided_horizon: usize,
}

/// Per-session state.
#[derive(Debug)]
pub struct SessionState {
    cfg: SessionConfig,
    last_sequence: Option<u64>,
    last_cursor: u64,
    next_chunk_id: u64,
    chunks: VecDeque<CachedChunk>,
    turnaround_steps: VecDeque<usize>,
    history: VecDeque<Frame>,
}

impl SessionState {
    /// A fresh session.
    pub fn new(cfg: SessionConfig) -> Self {
        SessionState {
            cfg,
            last_sequence: None,
            last_cursor: 0,
            next_chunk_id: 1,
            chunks: VecDeque::new(),
            turnaround_steps: VecDeque::new(),
            history: VecDeque::new(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &SessionConfig {
        &self.cfg
    }

    /// Checks an observation's sequence and cursor; a cursor below the last accepted one is an
    /// error (the robot's clock never runs backwards), a stale sequence is not.
    pub fn admit(&mut self, sequence: u64, cursor: u64) -> Result<Admission, ServeError> {
        match self.last_sequence {
            Some(last) if sequence == last => return Ok(Admission::Duplicate),
            Some(last) if sequence < last => return Ok(Admission::OutOfOrder),
            _ => {}
        }
        if cursor < self.last_cursor {
            return Err(ServeError::invalid(
                "observation.cursor",
                format!("{cursor} is below the cursor {} of an earlier observation", self.last_cursor),
            ));
        }
        self.last_sequence = Some(sequence);
        self.last_cursor = cursor;
        Ok(Admission::Accept)
    }

    /// The delay estimate in control steps: the largest recent turnaround (erring high, as a
    /// too-short delay leaves executed actions unpinned), capped at the RTC maximum.
    pub fn delay_estimate(&self) -> usize {
        self.turnaround_steps.iter().copied().max().unwrap_or(0).min(self.cfg.rtc.max_delay)
    }

    /// Records the turnaround of one observation (receipt to chunk sent); returns it in steps.
    pub fn record_turnaround(&mut self, turnaround: Duration) -> usize {
        let period = self.cfg.control_period.as_secs_f64();
        let steps = if period > 0.0 { (turnaround.as_secs_f64() / period).ceil() as usize } else { 0 };
        if self.turnaround_steps.len() == DELAY_WINDOW {
            self.turnaround_steps.pop_front();
        }
        self.turnaround_steps.push_back(steps);
        steps
    }

    /// The real-time chunking inputs for an observation at `cursor`: the continuation the
    /// client sent, else chunk `chunk_id` (0: the last one) from `cursor` on.
    pub fn plan(
        &self,
        cursor: u64,
        chunk_id: u64,
        client_delay: Option<usize>,
        continuation: Option<(Vec<f32>, usize)>,
    ) -> Result<Plan, ServeError> {
        let cold = Plan { guidance: None, delay: 0, continuation_steps: 0, guided_horizon: 0 };
        if self.cfg.mode != Mode::Rtc {
            return Ok(cold);
        }
        let (h, dim) = (self.cfg.chunk_size, self.cfg.action_dim);
        let (prefix, rows) = match continuation {
            Some((values, rows)) => {
                if rows == 0 || rows > h || values.len() != rows * dim {
                    return Err(ServeError::invalid(
                        "observation.continuation",
                        format!("{} values; expected 1..={h} rows of {dim}", values.len()),
                    ));
                }
                (values, rows)
            }
            None => {
                let chunk =
                    if chunk_id == 0 { self.chunks.back() } else { self.chunks.iter().find(|c| c.id == chunk_id) };
                let Some(chunk) = chunk else {
                    if chunk_id != 0 {
                        return Err(ServeError::invalid(
                            "observation.chunk_id",
                            format!("chunk {chunk_id} is not among the last {} chunks", self.chunks.len()),
                        ));
                    }
                    return Ok(cold);
                };
                let Some(offset) = cursor.checked_sub(chunk.start_step).map(|o| o as usize).filter(|&o| o < h) else {
                    // The robot is past the chunk's end (or before it): nothing to continue.
                    return Ok(cold);
                };
                (chunk.values[offset * dim..].to_vec(), h - offset)
            }
        };
        let guided_horizon = self.cfg.rtc.guided_horizon.min(rows);
        let delay = client_delay.unwrap_or_else(|| self.delay_estimate()).min(self.cfg.rtc.max_delay);
        let guidance = Guidance {
            prefix,
            rows,
            space: ActionSpace::Robot,
            delay,
            horizon: self.cfg.rtc.guided_horizon,
            schedule: self.cfg.rtc.schedule,
            max_guidance_weight: self.cfg.rtc.max_guidance_weight,
        };
        Ok(Plan {
            guidance: Some(guidance),
            delay: delay.min(guided_horizon),
            continuation_steps: rows,
            guided_horizon,
        })
    }

    /// Gives an observation without history the session's earlier frames (models with an
    /// observation window), then remembers its current frame.
    pub fn fill_history(&mut self, obs: &mut Observation) {
        let n = self.cfg.history_frames;
        if n == 0 {
            return;
        }
        if obs.history.is_empty() {
            obs.history = self.history.iter().cloned().collect();
        }
        if self.history.len() == n {
            self.history.pop_front();
        }
        self.history.push_back(Frame { images: obs.images.clone(), state: obs.state.clone() });
    }

    /// Stores a finished chunk for `start_step` and returns it with its id; in ENSEMBLE mode the
    /// returned values are the ensemble over every cached prediction of each step.
    pub fn record_chunk(&mut self, start_step: u64, values: Vec<f32>) -> CachedChunk {
        let id = self.next_chunk_id;
        self.next_chunk_id += 1;
        if self.chunks.len() == self.cfg.cache_len() {
            self.chunks.pop_front();
        }
        self.chunks.push_back(CachedChunk { id, start_step, values });
        let mut out = self.chunks.back().cloned().unwrap_or(CachedChunk { id, start_step, values: Vec::new() });
        if self.cfg.mode == Mode::Ensemble {
            out.values = self.ensemble(start_step);
        }
        out
    }

    /// ACT temporal ensembling for the steps `start_step..start_step + H`: every cached chunk
    /// that predicted a step contributes with weight `exp(-m·i)`, `i = 0` the oldest.
    fn ensemble(&self, start_step: u64) -> Vec<f32> {
        let (h, dim) = (self.cfg.chunk_size, self.cfg.action_dim);
        let mut out = vec![0.0f32; h * dim];
        for j in 0..h {
            let step = start_step + j as u64;
            let mut total = 0.0f32;
            let mut acc = vec![0.0f32; dim];
            let covering = self.chunks.iter().filter(|c| step >= c.start_step && step < c.start_step + h as u64);
            for (i, c) in covering.enumerate() {
                let w = (-self.cfg.ensemble_coeff * i as f32).exp();
                let k = (step - c.start_step) as usize;
                for (a, v) in acc.iter_mut().zip(&c.values[k * dim..(k + 1) * dim]) {
                    *a += w * v;
                }
                total += w;
            }
            for (o, a) in out[j * dim..(j + 1) * dim].iter_mut().zip(acc) {
                *o = a / total;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(mode: Mode) -> SessionState {
        SessionState::new(SessionConfig::new(mode, 8, 2, Duration::from_millis(20)))
    }

    fn chunk(base: f32) -> Vec<f32> {
        (0..16).map(|i| base + i as f32).collect()
    }

    #[test]
    fn sequences_are_deduplicated_and_cursors_never_go_back() {
        let mut s = state(Mode::Rtc);
        assert_eq!(s.admit(5, 10).unwrap(), Admission::Accept);
        assert_eq!(s.admit(5, 12).unwrap(), Admission::Duplicate);
        assert_eq!(s.admit(3, 12).unwrap(), Admission::OutOfOrder);
        assert_eq!(s.admit(6, 10).unwrap(), Admission::Accept, "the same cursor twice is fine");
        let err = s.admit(7, 9).unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(err.to_string().contains("observation.cursor"), "{err}");
        // A refused observation changes nothing.
        assert_eq!(s.admit(7, 10).unwrap(), Admission::Accept);
    }

    #[test]
    fn delay_estimate_is_the_recent_maximum_in_steps() {
        let mut s = state(Mode::Rtc);
        assert_eq!(s.delay_estimate(), 0);
        assert_eq!(s.record_turnaround(Duration::from_millis(45)), 3);
        s.record_turnaround(Duration::from_millis(10));
        assert_eq!(s.delay_estimate(), 3);
        s.record_turnaround(Duration::from_secs(5));
        assert_eq!(s.delay_estimate(), 4, "capped at half the chunk");
        for _ in 0..DELAY_WINDOW {
            s.record_turnaround(Duration::from_millis(20));
        }
        assert_eq!(s.delay_estimate(), 1, "old samples leave the window");
    }

    #[test]
    fn rtc_prefix_is_the_last_chunk_from_the_cursor_on() {
        let mut s = state(Mode::Rtc);
        let cold = s.plan(0, 0, None, None).unwrap();
        assert!(cold.guidance.is_none());
        let first = s.record_chunk(100, chunk(0.0));
        s.record_turnaround(Duration::from_millis(50));
        let plan = s.plan(103, 0, None, None).unwrap();
        let g = plan.guidance.unwrap();
        assert_eq!(g.rows, 5);
        assert_eq!(g.prefix, chunk(0.0)[6..].to_vec());
        assert_eq!(g.delay, 3);
        assert_eq!((plan.delay, plan.continuation_steps, plan.guided_horizon), (3, 5, 4));
        // The client's delay wins; an explicit chunk id selects that chunk.
        let second = s.record_chunk(104, chunk(50.0));
        let g = s.plan(105, first.id, Some(1), None).unwrap().guidance.unwrap();
        assert_eq!((g.rows, g.delay, g.prefix[0]), (3, 1, 10.0));
        let g = s.plan(105, second.id, None, None).unwrap().guidance.unwrap();
        assert_eq!(g.prefix[0], 52.0);
        assert!(s.plan(105, 99, None, None).is_err());
        // Past the chunk's end: cold.
        assert!(s.plan(112, 0, None, None).unwrap().guidance.is_none());
        // A continuation by value replaces the cache.
        let g = s.plan(106, 0, None, Some((vec![1.0; 4], 2))).unwrap().guidance.unwrap();
        assert_eq!(g.prefix, vec![1.0; 4]);
        assert!(s.plan(106, 0, None, Some((vec![1.0; 3], 2))).is_err());
        // Other modes never guide.
        let mut c = state(Mode::Chunk);
        c.record_chunk(0, chunk(0.0));
        assert!(c.plan(1, 0, None, None).unwrap().guidance.is_none());
    }

    #[test]
    fn ensemble_weights_older_predictions_more() {
        let mut s = state(Mode::Ensemble);
        let a = s.record_chunk(0, vec![0.0; 16]);
        assert_eq!(a.values, vec![0.0; 16]);
        let b = s.record_chunk(4, vec![1.0; 16]);
        let m = DEFAULT_ENSEMBLE_COEFF;
        let w1 = (-m).exp();
        let mixed = w1 / (1.0 + w1);
        // Steps 4..8 have both predictions, 8..12 only the new one.
        for j in 0..4 {
            assert!((b.values[j * 2] - mixed).abs() < 1e-6);
        }
        for j in 4..8 {
            assert_eq!(b.values[j * 2], 1.0);
        }
        assert!(mixed < 0.5, "the older prediction weighs more");
    }

    #[test]
    fn history_is_filled_from_earlier_frames() {
        let mut cfg = SessionConfig::new(Mode::Chunk, 4, 1, Duration::from_millis(20));
        cfg.history_frames = 1;
        let mut s = SessionState::new(cfg);
        let obs = |v: f32| Observation { state: Some(vec![v]), ..Default::default() };
        let mut o1 = obs(1.0);
        s.fill_history(&mut o1);
        assert!(o1.history.is_empty());
        let mut o2 = obs(2.0);
        s.fill_history(&mut o2);
        assert_eq!(o2.history.len(), 1);
        assert_eq!(o2.history[0].state, Some(vec![1.0]));
        let mut o3 = obs(3.0);
        s.fill_history(&mut o3);
        assert_eq!(o3.history[0].state, Some(vec![2.0]));
    }
}
