//! The decoded-pixel budget per model and second: a token bucket charged with a request's summed
//! image sizes, read from the JPEG/PNG headers, before anything is decoded.
//!
//! The per-request bound (`--max-request-pixels`) caps what one request costs; this caps what a
//! stream of large requests to one model costs the preprocessing pool per second, so that a
//! client sending 4096² frames as fast as it can is refused (RESOURCE_EXHAUSTED, "retry in …")
//! after a second's worth, instead of holding the shared preprocessing slots that every other
//! model's requests need. The bucket holds one second of the rate, and at least one largest
//! request, so any single admissible request passes a full bucket.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::error::ServeError;

/// One model's bucket.
#[derive(Debug)]
pub struct PixelBudget {
    rate: u64,
    burst: u64,
    state: Mutex<Bucket>,
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

impl PixelBudget {
    /// A full bucket refilled at `rate` pixels per second, holding `max(rate, largest_request)`.
    pub fn new(rate: u64, largest_request: u64) -> Self {
        let burst = rate.max(largest_request).max(1);
        PixelBudget { rate: rate.max(1), burst, state: Mutex::new(Bucket { tokens: burst as f64, at: Instant::now() }) }
    }

    /// Pixels per second.
    pub fn rate(&self) -> u64 {
        self.rate
    }

    /// Takes `pixels` at `now`, or says how long until they would be there (nothing is taken).
    pub fn take_at(&self, pixels: u64, now: Instant) -> Result<(), Duration> {
        let mut b = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let elapsed = now.saturating_duration_since(b.at).as_secs_f64();
        b.tokens = (b.tokens + elapsed * self.rate as f64).min(self.burst as f64);
        b.at = now.max(b.at);
        let want = pixels.min(self.burst) as f64;
        if b.tokens >= want {
            b.tokens -= want;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((want - b.tokens) / self.rate as f64))
        }
    }

    /// Takes `pixels` now, or RESOURCE_EXHAUSTED naming `field`, the model and when to retry.
    pub fn take(&self, pixels: u64, model: &str, field: &str) -> Result<(), ServeError> {
        self.take_at(pixels, Instant::now()).map_err(|wait| ServeError::RateLimited {
            field: field.to_string(),
            message: format!(
                "model {model:?} decodes at most {} pixels per second (--max-pixels-per-second) and that budget \
                 is spent; retry in {} ms",
                self.rate,
                wait.as_millis().max(1)
            ),
        })
    }
}

/// The buckets of every model, made on first use.
#[derive(Debug)]
pub struct PixelBudgets {
    rate: u64,
    largest_request: u64,
    models: Mutex<HashMap<String, Arc<PixelBudget>>>,
}

impl PixelBudgets {
    /// Buckets of `rate` pixels per second holding at least `largest_request`.
    pub fn new(rate: u64, largest_request: u64) -> Self {
        PixelBudgets { rate, largest_request, models: Mutex::new(HashMap::new()) }
    }

    /// `model`'s bucket.
    pub fn of(&self, model: &str) -> Arc<PixelBudget> {
        let mut models = self.models.lock().unwrap_or_else(|e| e.into_inner());
        Arc::clone(
            models
                .entry(model.to_string())
                .or_insert_with(|| Arc::new(PixelBudget::new(self.rate, self.largest_request))),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_bucket_admits_one_second_then_refills_at_the_rate() {
        let b = PixelBudget::new(1000, 10);
        let t0 = Instant::now();
        assert!(b.take_at(600, t0).is_ok());
        assert!(b.take_at(400, t0).is_ok());
        let wait = b.take_at(100, t0).unwrap_err();
        assert_eq!(wait, Duration::from_millis(100));
        // A refusal takes nothing: after 0.1 s the same 100 pixels pass.
        assert!(b.take_at(100, t0 + Duration::from_millis(100)).is_ok());
        // The bucket never holds more than its burst.
        assert!(b.take_at(1000, t0 + Duration::from_secs(60)).is_ok());
        assert!(b.take_at(1, t0 + Duration::from_secs(60)).is_err());
    }

    #[test]
    fn the_largest_admissible_request_always_fits_a_full_bucket() {
        let b = PixelBudget::new(10, 5000);
        assert!(b.take_at(5000, Instant::now()).is_ok());
        let e = b.take(1, "m", "observation.images").unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.to_string().contains("retry in"), "{e}");
    }

    #[test]
    fn models_have_their_own_buckets() {
        let all = PixelBudgets::new(100, 100);
        assert!(all.of("a").take_at(100, Instant::now()).is_ok());
        assert!(all.of("a").take_at(100, Instant::now()).is_err());
        assert!(all.of("b").take_at(100, Instant::now()).is_ok());
    }
}
