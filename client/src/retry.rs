//! Retries of idempotent unary calls, and the endpoint picker of a client with several servers.
//!
//! Retried: `Predict`, `PredictAffordance`, `GetModel`, `ListModels` (a policy server keeps no
//! state between them, so running one twice is harmless). Never retried: `PredictStream` and
//! `Session`, whose messages the caller may already have acted on. Retried codes: UNAVAILABLE
//! (the server is down, draining, or a proxy found no live replica; nginx's own 502 page reaches
//! tonic as INTERNAL unless the proxy maps it to `grpc-status: 14`, as the configuration of
//! `tests/scaleout.sh` does), a call whose connection broke before its answer (the replica
//! died mid-call; tonic reports it as UNKNOWN or INTERNAL with the transport error as its
//! source, unlike a status the server sent), and RESOURCE_EXHAUSTED only if asked for (an
//! overloaded replica; another may have room, but retrying also adds load).
//!
//! Backoff: before retry `n` (1-based) the client sleeps a uniformly random time in
//! `[0, min(max_backoff, initial_backoff × multiplier^(n-1))]` (gRPC's retry design, "full
//! jitter"), so that clients that failed together do not retry together. Attempts are bounded
//! by `max_attempts` and, across attempts and sleeps, by `deadline`, which also caps each
//! attempt's `grpc-timeout`.

use std::error::Error as _;
use std::hash::{BuildHasher, Hasher};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use tonic::Code;

/// Default attempts of [`RetryPolicy::new`], the first included.
pub const DEFAULT_MAX_ATTEMPTS: u32 = 4;
/// Default upper bound of the first backoff.
pub const DEFAULT_INITIAL_BACKOFF: Duration = Duration::from_millis(25);
/// Default largest backoff.
pub const DEFAULT_MAX_BACKOFF: Duration = Duration::from_secs(1);
/// Default backoff growth per retry.
pub const DEFAULT_BACKOFF_MULTIPLIER: f64 = 2.0;
/// Default bound on a call's attempts and sleeps together.
pub const DEFAULT_RETRY_DEADLINE: Duration = Duration::from_secs(10);
/// Default time an endpoint that answered UNAVAILABLE is left out of the rotation.
pub const DEFAULT_EJECTION: Duration = Duration::from_secs(5);

/// When and how often a client retries an idempotent unary call (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct RetryPolicy {
    /// Attempts at most, the first included; 1 means no retry.
    pub max_attempts: u32,
    /// Upper bound of the first backoff.
    pub initial_backoff: Duration,
    /// Largest backoff.
    pub max_backoff: Duration,
    /// Growth of the backoff bound per retry.
    pub multiplier: f64,
    /// Bound on all attempts and sleeps of one call, from its start; `None`: only
    /// `max_attempts` bounds them.
    pub deadline: Option<Duration>,
    /// Also retry RESOURCE_EXHAUSTED (an overloaded server).
    pub retry_resource_exhausted: bool,
}

impl Default for RetryPolicy {
    /// No retries (one attempt), as a client without a policy behaves.
    fn default() -> Self {
        RetryPolicy { max_attempts: 1, ..RetryPolicy::new(DEFAULT_MAX_ATTEMPTS) }
    }
}

impl RetryPolicy {
    /// `max_attempts` attempts (the first included) with the default backoff and deadline.
    pub fn new(max_attempts: u32) -> Self {
        RetryPolicy {
            max_attempts: max_attempts.max(1),
            initial_backoff: DEFAULT_INITIAL_BACKOFF,
            max_backoff: DEFAULT_MAX_BACKOFF,
            multiplier: DEFAULT_BACKOFF_MULTIPLIER,
            deadline: Some(DEFAULT_RETRY_DEADLINE),
            retry_resource_exhausted: false,
        }
    }

    /// The same policy, retrying RESOURCE_EXHAUSTED too.
    pub fn with_resource_exhausted(mut self) -> Self {
        self.retry_resource_exhausted = true;
        self
    }

    /// The same policy with another overall deadline.
    pub fn with_deadline(mut self, deadline: Option<Duration>) -> Self {
        self.deadline = deadline;
        self
    }

    /// The backoff before retry `retry` (1-based), given `unit`, a uniform sample of `[0, 1)`.
    pub fn backoff(&self, retry: u32, unit: f64) -> Duration {
        let exponent = i32::try_from(retry.saturating_sub(1)).unwrap_or(i32::MAX);
        let growth = if self.multiplier.is_finite() && self.multiplier >= 1.0 { self.multiplier } else { 1.0 };
        let bound_s = (self.initial_backoff.as_secs_f64() * growth.powi(exponent)).min(self.max_backoff.as_secs_f64());
        let bound_s = if bound_s.is_finite() { bound_s.max(0.0) } else { self.max_backoff.as_secs_f64() };
        Duration::from_secs_f64(bound_s * unit.clamp(0.0, 1.0))
    }

    /// What a failed attempt means for the call.
    pub fn classify(&self, status: &tonic::Status) -> Failure {
        match status.code() {
            Code::Unavailable => Failure::Unavailable,
            // A status made on this side from a transport error carries that error; one the
            // server sent carries none.
            Code::Unknown | Code::Internal if status.source().is_some() => Failure::ConnectionLost,
            Code::ResourceExhausted if self.retry_resource_exhausted => Failure::Overloaded,
            _ => Failure::Final,
        }
    }
}

/// How an attempt failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// UNAVAILABLE: retried elsewhere; the endpoint is ejected.
    Unavailable,
    /// The connection broke before the answer: retried elsewhere; the endpoint is ejected.
    ConnectionLost,
    /// RESOURCE_EXHAUSTED with a policy that retries it: retried; the endpoint stays.
    Overloaded,
    /// Anything else: the call fails with it.
    Final,
}

impl Failure {
    /// Whether another attempt may help.
    pub fn retryable(self) -> bool {
        self != Failure::Final
    }

    /// Whether the endpoint should leave the rotation for a while.
    pub fn ejects(self) -> bool {
        matches!(self, Failure::Unavailable | Failure::ConnectionLost)
    }
}

/// A uniform sample of `[0, 1)` for jitter, without a random-number crate: std's randomly keyed
/// hasher over a counter.
pub(crate) fn unit_sample() -> f64 {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    (h.finish() >> 11) as f64 / (1u64 << 53) as f64
}

/// Round-robin over endpoints, skipping those ejected (they answered UNAVAILABLE or lost their
/// connection) until their cool-down ends. When every endpoint is ejected it picks the one whose
/// cool-down ends first, so that ejection alone never fails a call.
#[derive(Debug)]
pub struct Picker {
    next: AtomicUsize,
    ejected_until: Mutex<Vec<Option<Instant>>>,
    cool_down: Duration,
}

impl Picker {
    /// A picker over `n` endpoints (at least one).
    pub fn new(n: usize, cool_down: Duration) -> Self {
        Picker { next: AtomicUsize::new(0), ejected_until: Mutex::new(vec![None; n.max(1)]), cool_down }
    }

    fn slots(&self) -> std::sync::MutexGuard<'_, Vec<Option<Instant>>> {
        self.ejected_until.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The endpoint of the next attempt.
    pub fn pick(&self, now: Instant) -> usize {
        let slots = self.slots();
        let n = slots.len();
        let start = self.next.fetch_add(1, Ordering::Relaxed);
        (0..n)
            .map(|k| (start + k) % n)
            .find(|&i| slots[i].is_none_or(|until| until <= now))
            .or_else(|| (0..n).min_by_key(|&i| slots[i]))
            .unwrap_or(0)
    }

    /// Leaves endpoint `i` out of the rotation for the cool-down.
    pub fn eject(&self, i: usize, now: Instant) {
        if let Some(slot) = self.slots().get_mut(i) {
            *slot = Some(now + self.cool_down);
        }
    }

    /// Endpoint `i` answered: it is back in the rotation.
    pub fn restore(&self, i: usize) {
        if let Some(slot) = self.slots().get_mut(i) {
            *slot = None;
        }
    }

    /// Endpoints ejected at `now`.
    pub fn ejected(&self, now: Instant) -> usize {
        self.slots().iter().filter(|s| s.is_some_and(|until| until > now)).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_grows_is_capped_and_jittered() {
        let p = RetryPolicy::new(10);
        assert_eq!(p.backoff(1, 0.0), Duration::ZERO);
        assert_eq!(p.backoff(1, 1.0), DEFAULT_INITIAL_BACKOFF);
        assert_eq!(p.backoff(3, 1.0), DEFAULT_INITIAL_BACKOFF * 4);
        assert_eq!(p.backoff(30, 1.0), DEFAULT_MAX_BACKOFF);
        assert_eq!(p.backoff(u32::MAX, 1.0), DEFAULT_MAX_BACKOFF);
        let half = p.backoff(2, 0.5);
        assert_eq!(half, DEFAULT_INITIAL_BACKOFF);
        let weird = RetryPolicy { multiplier: f64::NAN, ..p };
        assert_eq!(weird.backoff(5, 1.0), DEFAULT_INITIAL_BACKOFF);
    }

    #[test]
    fn samples_are_in_the_unit_interval_and_vary() {
        let samples: Vec<f64> = (0..64).map(|_| unit_sample()).collect();
        assert!(samples.iter().all(|s| (0.0..1.0).contains(s)));
        assert!(samples.windows(2).any(|w| w[0] != w[1]));
    }

    #[test]
    fn codes_are_classified() {
        let p = RetryPolicy::new(3);
        assert_eq!(p.classify(&tonic::Status::unavailable("down")), Failure::Unavailable);
        assert_eq!(p.classify(&tonic::Status::resource_exhausted("full")), Failure::Final);
        assert_eq!(p.with_resource_exhausted().classify(&tonic::Status::resource_exhausted("")), Failure::Overloaded);
        assert_eq!(RetryPolicy::new(3).classify(&tonic::Status::internal("model error")), Failure::Final);
        assert_eq!(RetryPolicy::new(3).classify(&tonic::Status::invalid_argument("state")), Failure::Final);
        let broken = tonic::Status::from_error(Box::new(std::io::Error::other("connection reset")));
        assert_eq!(broken.code(), Code::Unknown);
        assert_eq!(RetryPolicy::new(3).classify(&broken), Failure::ConnectionLost);
        assert!(!Failure::Overloaded.ejects() && Failure::Overloaded.retryable());
    }

    #[test]
    fn picker_rotates_skips_ejected_and_falls_back() {
        let t0 = Instant::now();
        let p = Picker::new(3, Duration::from_secs(10));
        assert_eq!((0..6).map(|_| p.pick(t0)).collect::<Vec<_>>(), [0, 1, 2, 0, 1, 2]);
        p.eject(1, t0);
        assert_eq!(p.ejected(t0), 1);
        assert!((0..6).map(|_| p.pick(t0)).all(|i| i != 1));
        // After the cool-down it is back.
        let later = t0 + Duration::from_secs(11);
        assert!((0..3).map(|_| p.pick(later)).any(|i| i == 1));
        // All ejected: the one whose cool-down ends first.
        p.eject(0, t0 + Duration::from_secs(2));
        p.eject(1, t0);
        p.eject(2, t0 + Duration::from_secs(1));
        assert_eq!(p.pick(t0), 1);
        p.restore(2);
        assert_eq!(p.pick(t0), 2);
        p.eject(7, t0);
    }
}
