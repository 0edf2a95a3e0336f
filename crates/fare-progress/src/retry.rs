//! Retry timing: exponential backoff with jitter, Retry-After parsing, and an injectable
//! [`Sleeper`] so that tests can check the waits without waiting.

use std::fmt;
use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use async_trait::async_trait;

/// Something that waits. The backend sleeps through this between retries.
#[async_trait]
pub trait Sleeper: Send + Sync + fmt::Debug {
    /// Wait for `d`.
    async fn sleep(&self, d: Duration);
}

/// Real waiting on the tokio timer.
#[derive(Debug, Default, Clone, Copy)]
pub struct TokioSleeper;

#[async_trait]
impl Sleeper for TokioSleeper {
    async fn sleep(&self, d: Duration) {
        tokio::time::sleep(d).await;
    }
}

/// Records every requested wait and returns at once (tests, dry runs).
#[derive(Debug, Default)]
pub struct RecordingSleeper {
    waits: Mutex<Vec<Duration>>,
}

impl RecordingSleeper {
    /// An empty recorder.
    pub fn new() -> Self {
        Self::default()
    }

    /// The waits requested so far, in order.
    pub fn waits(&self) -> Vec<Duration> {
        self.waits
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }
}

#[async_trait]
impl Sleeper for RecordingSleeper {
    async fn sleep(&self, d: Duration) {
        self.waits
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(d);
    }
}

/// Exponential backoff: retry `n` (0-based) waits `min(max, initial·2ⁿ)`, scaled down by up
/// to `jitter` (a fraction in [0, 1]) so that clients that failed together do not retry
/// together.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    /// The first delay.
    pub initial: Duration,
    /// The cap.
    pub max: Duration,
    /// Jitter fraction in [0, 1].
    pub jitter: f64,
}

/// Doublings after which the delay stops growing (2^20 · 1 ms ≈ 17 min).
pub(crate) const MAX_DOUBLINGS: u32 = 20;

impl Backoff {
    /// The delay before retry `retry` (0-based); `unit` in [0, 1) picks the point in the
    /// jitter range (0 → the full delay).
    pub fn delay(&self, retry: u32, unit: f64) -> Duration {
        let base = self
            .initial
            .saturating_mul(1u32 << retry.min(MAX_DOUBLINGS))
            .min(self.max);
        let scale = 1.0 - self.jitter.clamp(0.0, 1.0) * unit.clamp(0.0, 1.0);
        base.mul_f64(scale)
    }

    /// [`Self::delay`] with a random jitter.
    pub fn delay_random(&self, retry: u32) -> Duration {
        self.delay(retry, rand::random::<f64>())
    }
}

/// Parse a Retry-After header given in seconds (`"2"`, `"0.5"`). HTTP-date values are not
/// supported and give `None` (the caller then falls back to its backoff).
pub fn parse_retry_after(value: &str) -> Option<Duration> {
    let secs: f64 = value.trim().parse().ok()?;
    if secs.is_finite() && secs >= 0.0 {
        Duration::try_from_secs_f64(secs).ok()
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exponential_with_cap_and_jitter() {
        let b = Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_millis(1000),
            jitter: 0.5,
        };
        assert_eq!(b.delay(0, 0.0), Duration::from_millis(100));
        assert_eq!(b.delay(1, 0.0), Duration::from_millis(200));
        assert_eq!(b.delay(3, 0.0), Duration::from_millis(800));
        assert_eq!(b.delay(4, 0.0), Duration::from_millis(1000));
        assert_eq!(b.delay(40, 0.0), Duration::from_millis(1000));
        assert_eq!(b.delay(0, 1.0), Duration::from_millis(50));
        for r in 0..6 {
            let d = b.delay_random(r);
            let full = b.delay(r, 0.0);
            assert!(d <= full && d >= full / 2, "{d:?} vs {full:?}");
        }
    }

    #[test]
    fn retry_after_values() {
        assert_eq!(parse_retry_after("2"), Some(Duration::from_secs(2)));
        assert_eq!(
            parse_retry_after(" 0.25 "),
            Some(Duration::from_millis(250))
        );
        assert_eq!(parse_retry_after("-1"), None);
        assert_eq!(parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT"), None);
        assert_eq!(parse_retry_after("nan"), None);
    }
}
