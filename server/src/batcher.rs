//! Batch formation (docs/architecture.md, "Batching"): a bounded FIFO of jobs per model, from
//! which the model thread takes batches of jobs with equal batch keys.
//!
//! Plain synchronous state, tested without async; `worker.rs` wraps it in a mutex and a
//! condition variable. Rules:
//! - capacity counts reserved slots (requests being preprocessed) and queued jobs, so a flood
//!   is refused before it costs preprocessing;
//! - the oldest job decides the batch: jobs with its key join in arrival order, up to
//!   `max_batch`; other keys wait for a later batch;
//! - a batch is released when it is full, when the oldest job has waited `max_delay`, or when
//!   the queue is closed (draining);
//! - jobs whose caller went away, or whose deadline passed, are dropped before a batch forms.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use a4a_models::BatchKey;

/// What the queue needs to know about a job.
pub trait Queued {
    /// Jobs with equal keys may share a forward pass.
    fn key(&self) -> &BatchKey;
    /// When the job entered the queue.
    fn enqueued(&self) -> Instant;
    /// When the caller stops waiting, if it said.
    fn deadline(&self) -> Option<Instant>;
    /// Whether nobody is waiting for the result any more.
    fn abandoned(&self) -> bool;
}

/// Batching limits of one model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchLimits {
    /// Largest batch formed.
    pub max_batch: usize,
    /// Longest the oldest job waits for company; zero batches only what is already queued.
    pub max_delay: Duration,
    /// Requests that may be admitted (preprocessing or queued) at once.
    pub queue_capacity: usize,
}

impl Default for BatchLimits {
    fn default() -> Self {
        BatchLimits { max_batch: 8, max_delay: Duration::ZERO, queue_capacity: 64 }
    }
}

/// Why a job left the queue without running.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// The caller went away (cancelled, disconnected).
    Abandoned,
    /// Its deadline passed.
    DeadlineExceeded,
}

impl DropReason {
    /// Stable name for metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            DropReason::Abandoned => "cancelled",
            DropReason::DeadlineExceeded => "deadline_exceeded",
        }
    }
}

/// Why a request was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// Capacity is used up.
    Full,
    /// The queue is closed (the server is draining).
    Closed,
}

/// What the model thread should do next.
#[derive(Debug)]
pub enum Next<J> {
    /// Run this batch (non-empty, equal keys, oldest first).
    Batch(Vec<J>),
    /// Jobs are waiting for company; ask again at this instant (or when a job arrives).
    WaitUntil(Instant),
    /// Nothing queued; wait for a job.
    Idle,
    /// Closed and empty: the model thread may exit.
    Finished,
}

/// The per-model queue.
#[derive(Debug)]
pub struct BatchQueue<J> {
    limits: BatchLimits,
    jobs: VecDeque<J>,
    reserved: usize,
    closed: bool,
}

impl<J: Queued> BatchQueue<J> {
    /// An empty, open queue.
    pub fn new(limits: BatchLimits) -> Self {
        BatchQueue { limits, jobs: VecDeque::new(), reserved: 0, closed: false }
    }

    /// The limits it was made with.
    pub fn limits(&self) -> BatchLimits {
        self.limits
    }

    /// Jobs queued now (not counting reservations).
    pub fn len(&self) -> usize {
        self.jobs.len()
    }

    /// Whether no job is queued.
    pub fn is_empty(&self) -> bool {
        self.jobs.is_empty()
    }

    /// Queued jobs whose caller still waits.
    pub fn live(&self) -> usize {
        self.jobs.iter().filter(|j| !j.abandoned()).count()
    }

    /// Admitted requests: reservations plus queued jobs.
    pub fn admitted(&self) -> usize {
        self.reserved + self.jobs.len()
    }

    /// Reserves a slot for a request about to be preprocessed.
    pub fn reserve(&mut self) -> Result<(), Refused> {
        if self.closed {
            return Err(Refused::Closed);
        }
        if self.admitted() >= self.limits.queue_capacity {
            return Err(Refused::Full);
        }
        self.reserved += 1;
        Ok(())
    }

    /// Gives back a reservation that will not become a job.
    pub fn release(&mut self) {
        self.reserved = self.reserved.saturating_sub(1);
    }

    /// Turns a reservation into a queued job. Pushing onto a closed queue is allowed: the
    /// request was admitted before the drain began, and draining finishes admitted work.
    pub fn push_reserved(&mut self, job: J) {
        self.release();
        self.jobs.push_back(job);
    }

    /// Takes the first queued job `pred` selects out of the queue, if it has not joined a
    /// batch yet (a session replacing a stale observation).
    pub fn withdraw(&mut self, pred: impl FnMut(&J) -> bool) -> Option<J> {
        let i = self.jobs.iter().position(pred)?;
        self.jobs.remove(i)
    }

    /// Refuses new reservations; queued jobs still run, without waiting for `max_delay`.
    pub fn close(&mut self) {
        self.closed = true;
    }

    /// Whether [`BatchQueue::close`] was called.
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// Removes the jobs nobody waits for (caller gone or deadline passed) and returns them.
    pub fn prune(&mut self, now: Instant) -> Vec<(J, DropReason)> {
        let mut dropped = Vec::new();
        let mut kept = VecDeque::with_capacity(self.jobs.len());
        for job in self.jobs.drain(..) {
            if job.deadline().is_some_and(|d| d <= now) {
                dropped.push((job, DropReason::DeadlineExceeded));
            } else if job.abandoned() {
                dropped.push((job, DropReason::Abandoned));
            } else {
                kept.push_back(job);
            }
        }
        self.jobs = kept;
        dropped
    }

    /// The next batch, or how long to wait for one. Call [`BatchQueue::prune`] first.
    pub fn next(&mut self, now: Instant) -> Next<J> {
        let Some(head) = self.jobs.front() else {
            return if self.closed && self.reserved == 0 { Next::Finished } else { Next::Idle };
        };
        let key = head.key().clone();
        let release_at = head.enqueued() + self.limits.max_delay;
        let max_batch = self.limits.max_batch.max(1);
        let same_key = self.jobs.iter().filter(|j| j.key() == &key).take(max_batch).count();
        if same_key < max_batch && now < release_at && !self.closed {
            return Next::WaitUntil(release_at);
        }
        let mut batch = Vec::with_capacity(same_key);
        let mut rest = VecDeque::with_capacity(self.jobs.len() - same_key);
        for job in self.jobs.drain(..) {
            if batch.len() < max_batch && job.key() == &key {
                batch.push(job);
            } else {
                rest.push_back(job);
            }
        }
        self.jobs = rest;
        Next::Batch(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug)]
    struct J {
        id: u32,
        key: BatchKey,
        enqueued: Instant,
        deadline: Option<Instant>,
        gone: bool,
    }

    impl Queued for J {
        fn key(&self) -> &BatchKey {
            &self.key
        }
        fn enqueued(&self) -> Instant {
            self.enqueued
        }
        fn deadline(&self) -> Option<Instant> {
            self.deadline
        }
        fn abandoned(&self) -> bool {
            self.gone
        }
    }

    fn job(id: u32, key: u64, at: Instant) -> J {
        J { id, key: BatchKey(vec![key]), enqueued: at, deadline: None, gone: false }
    }

    fn limits(max_batch: usize, delay_ms: u64, cap: usize) -> BatchLimits {
        BatchLimits { max_batch, max_delay: Duration::from_millis(delay_ms), queue_capacity: cap }
    }

    fn push(q: &mut BatchQueue<J>, j: J) {
        q.reserve().expect("capacity");
        q.push_reserved(j);
    }

    fn ids(next: Next<J>) -> Vec<u32> {
        match next {
            Next::Batch(b) => b.into_iter().map(|j| j.id).collect(),
            other => panic!("expected a batch, got {other:?}"),
        }
    }

    #[test]
    fn natural_batching_takes_everything_queued_up_to_max_batch() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(3, 0, 10));
        for i in 0..5 {
            push(&mut q, job(i, 1, t));
        }
        assert_eq!(ids(q.next(t)), vec![0, 1, 2]);
        assert_eq!(ids(q.next(t)), vec![3, 4]);
        assert!(matches!(q.next(t), Next::Idle));
    }

    #[test]
    fn a_withdrawn_job_frees_its_slot_and_never_joins_a_batch() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(8, 0, 2));
        push(&mut q, job(0, 1, t));
        push(&mut q, job(1, 1, t));
        assert_eq!(q.reserve(), Err(Refused::Full));
        assert_eq!(q.withdraw(|j| j.id == 0).map(|j| j.id), Some(0));
        assert!(q.withdraw(|j| j.id == 0).is_none());
        push(&mut q, job(2, 1, t));
        assert_eq!(ids(q.next(t)), vec![1, 2]);
        assert!(q.withdraw(|j| j.id == 1).is_none(), "a job in a batch cannot be withdrawn");
    }

    #[test]
    fn max_delay_waits_for_company_from_the_oldest_job() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(4, 10, 10));
        push(&mut q, job(0, 1, t));
        match q.next(t + Duration::from_millis(3)) {
            Next::WaitUntil(at) => assert_eq!(at, t + Duration::from_millis(10)),
            other => panic!("{other:?}"),
        }
        push(&mut q, job(1, 1, t + Duration::from_millis(5)));
        assert!(matches!(q.next(t + Duration::from_millis(6)), Next::WaitUntil(_)));
        assert_eq!(ids(q.next(t + Duration::from_millis(10))), vec![0, 1]);
    }

    #[test]
    fn a_full_batch_does_not_wait() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(2, 1000, 10));
        push(&mut q, job(0, 1, t));
        push(&mut q, job(1, 1, t));
        assert_eq!(ids(q.next(t)), vec![0, 1]);
    }

    #[test]
    fn the_oldest_job_picks_the_key_and_others_keep_their_order() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(8, 0, 10));
        push(&mut q, job(0, 7, t));
        push(&mut q, job(1, 9, t));
        push(&mut q, job(2, 7, t));
        push(&mut q, job(3, 9, t));
        push(&mut q, job(4, 5, t));
        assert_eq!(ids(q.next(t)), vec![0, 2]);
        assert_eq!(ids(q.next(t)), vec![1, 3]);
        assert_eq!(ids(q.next(t)), vec![4]);
    }

    #[test]
    fn capacity_counts_reservations_and_queued_jobs() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(8, 0, 2));
        q.reserve().expect("first");
        push(&mut q, job(0, 1, t));
        assert_eq!(q.admitted(), 2);
        assert_eq!(q.reserve(), Err(Refused::Full));
        q.release();
        assert_eq!(q.reserve(), Ok(()));
        assert_eq!(ids(q.next(t)), vec![0]);
        assert_eq!(q.reserve(), Ok(()), "a batch taken frees its slots");
    }

    #[test]
    fn abandoned_and_expired_jobs_are_dropped_before_batching() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(8, 0, 10));
        push(&mut q, job(0, 1, t));
        push(&mut q, J { gone: true, ..job(1, 1, t) });
        push(&mut q, J { deadline: Some(t + Duration::from_millis(5)), ..job(2, 1, t) });
        push(&mut q, J { deadline: Some(t + Duration::from_millis(50)), ..job(3, 1, t) });
        let dropped: Vec<(u32, DropReason)> =
            q.prune(t + Duration::from_millis(10)).into_iter().map(|(j, r)| (j.id, r)).collect();
        assert_eq!(dropped, vec![(1, DropReason::Abandoned), (2, DropReason::DeadlineExceeded)]);
        assert_eq!(ids(q.next(t)), vec![0, 3]);
    }

    #[test]
    fn closing_refuses_new_work_but_releases_queued_jobs_at_once() {
        let t = Instant::now();
        let mut q = BatchQueue::new(limits(8, 1000, 10));
        push(&mut q, job(0, 1, t));
        q.reserve().expect("admitted before the drain");
        q.close();
        assert_eq!(q.reserve(), Err(Refused::Closed));
        assert_eq!(ids(q.next(t)), vec![0]);
        assert!(matches!(q.next(t), Next::Idle), "a reservation is still being preprocessed");
        q.push_reserved(job(1, 1, t));
        assert_eq!(ids(q.next(t)), vec![1]);
        assert!(matches!(q.next(t), Next::Finished));
    }
}
