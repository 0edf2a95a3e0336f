//! A circuit breaker with an injectable [`Clock`], so a dead progress endpoint costs one
//! fast error per step instead of a timeout per step.
//!
//! States: `Closed` (requests flow; consecutive endpoint failures are counted) → after
//! `failure_threshold` consecutive failures → `Open` until `now + cooldown` (requests fail
//! fast with [`ProgressError::CircuitOpen`]) → once the cool-down has passed, the next
//! request is let through as the single *trial* (`HalfOpen`): success closes the breaker,
//! failure re-opens it for another cool-down. Any success closes it.
//!
//! Only the endpoint's own failures count. A request that its caller abandons while it is
//! at the endpoint (the server's deadline drops the future of a request to an endpoint that
//! accepted and never answered) counts as a failure: the permit is a drop guard. Otherwise a
//! hung endpoint would never open the breaker, since every attempt is cancelled before it
//! can report, and each step would pay the caller's whole deadline for ever. So does one
//! abandoned while it waits to be resent after a failed attempt (the endpoint did fail).
//! One abandoned before it was ever sent — while its images were encoded, or while it
//! queued for a concurrency slot behind other requests — records nothing: the endpoint
//! never saw it, and counting it would let a single hung request open the breaker through
//! the estimates queued behind it.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::error::ProgressError;

/// A source of monotonic time, injectable so that tests are deterministic.
pub trait Clock: Send + Sync + fmt::Debug {
    /// The current instant.
    fn now(&self) -> Instant;
}

/// The real monotonic clock.
#[derive(Debug, Default, Clone, Copy)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> Instant {
        Instant::now()
    }
}

/// A clock that only moves when told to ([`ManualClock::advance`]); for tests and replays.
#[derive(Debug)]
pub struct ManualClock {
    base: Instant,
    offset: Mutex<Duration>,
}

impl ManualClock {
    /// A clock standing at an arbitrary fixed instant.
    pub fn new() -> Self {
        ManualClock {
            base: Instant::now(),
            offset: Mutex::new(Duration::ZERO),
        }
    }

    /// Move the clock forward by `by`.
    pub fn advance(&self, by: Duration) {
        let mut offset = self.offset.lock().unwrap_or_else(PoisonError::into_inner);
        *offset += by;
    }
}

impl Default for ManualClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Instant {
        self.base + *self.offset.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// The breaker's settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BreakerConfig {
    /// Consecutive endpoint failures that open the breaker (≥ 1).
    pub failure_threshold: u32,
    /// How long it stays open before one trial request is let through.
    pub cooldown: Duration,
}

/// The breaker's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BreakerState {
    /// Requests flow; `consecutive_failures` endpoint failures in a row so far.
    Closed {
        /// Failures since the last success.
        consecutive_failures: u32,
    },
    /// Requests fail fast until `until`.
    Open {
        /// When the next trial may go through.
        until: Instant,
    },
    /// The cool-down passed; one trial request decides (`trial_in_flight` while it runs).
    HalfOpen {
        /// Whether the trial request is running now.
        trial_in_flight: bool,
    },
}

/// A serializable view of [`BreakerState`] for metrics and health endpoints.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct BreakerSnapshot {
    /// `closed`, `open` or `half_open`.
    pub state: &'static str,
    /// Consecutive failures counted while closed (0 otherwise).
    pub consecutive_failures: u32,
    /// While open: milliseconds until the next trial.
    pub open_for_ms: Option<u64>,
}

/// The circuit breaker. Share it behind the backend; all methods take `&self`.
#[derive(Debug)]
pub struct CircuitBreaker {
    cfg: BreakerConfig,
    clock: Arc<dyn Clock>,
    state: Mutex<BreakerState>,
    cancelled: AtomicU64,
    cancelled_unsent: AtomicU64,
}

/// Permission to send one request, from [`CircuitBreaker::try_acquire`]. Call
/// [`BreakerPermit::in_flight`] when the request is really handed to the endpoint (after
/// any wait for a concurrency slot), then report the outcome with
/// [`BreakerPermit::success`], [`BreakerPermit::failure`] or [`BreakerPermit::release`].
///
/// Dropped unreported — the caller's deadline cancelled the request — the permit records a
/// failure if the request was in flight (a hung endpoint must open the breaker) or waiting
/// to be resent after a failed attempt, and nothing if it was never sent (still encoding,
/// or queued for a concurrency slot: the endpoint never saw it); a trial dropped before it
/// was sent lets the next request be the trial instead.
#[derive(Debug)]
pub struct BreakerPermit<'a> {
    breaker: &'a CircuitBreaker,
    trial: bool,
    in_flight: bool,
    reported: bool,
}

impl CircuitBreaker {
    /// A closed breaker.
    pub fn new(cfg: BreakerConfig, clock: Arc<dyn Clock>) -> Self {
        CircuitBreaker {
            cfg: BreakerConfig {
                failure_threshold: cfg.failure_threshold.max(1),
                ..cfg
            },
            clock,
            state: Mutex::new(BreakerState::Closed {
                consecutive_failures: 0,
            }),
            cancelled: AtomicU64::new(0),
            cancelled_unsent: AtomicU64::new(0),
        }
    }

    /// Requests cancelled by their caller after the endpoint had them: while in flight, or
    /// while waiting to be resent after a failed attempt (each counted as a failure).
    pub fn cancelled(&self) -> u64 {
        self.cancelled.load(Ordering::Relaxed)
    }

    /// Requests cancelled by their caller before they were ever sent (while encoding, or
    /// queued for a concurrency slot); not failures, the endpoint never saw them.
    pub fn cancelled_unsent(&self) -> u64 {
        self.cancelled_unsent.load(Ordering::Relaxed)
    }

    fn lock(&self) -> MutexGuard<'_, BreakerState> {
        // The state is a plain value; poisoning cannot leave it half-written.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Ask to send a request. Errors with [`ProgressError::CircuitOpen`] while open, or while
    /// half-open with the trial already running.
    pub fn try_acquire(&self) -> Result<BreakerPermit<'_>, ProgressError> {
        let now = self.clock.now();
        let mut state = self.lock();
        let trial = match *state {
            BreakerState::Closed { .. } => false,
            BreakerState::Open { until } if now < until => {
                return Err(ProgressError::CircuitOpen {
                    retry_in_ms: millis(until - now),
                });
            }
            BreakerState::Open { .. }
            | BreakerState::HalfOpen {
                trial_in_flight: false,
            } => {
                *state = BreakerState::HalfOpen {
                    trial_in_flight: true,
                };
                true
            }
            BreakerState::HalfOpen {
                trial_in_flight: true,
            } => return Err(ProgressError::CircuitOpen { retry_in_ms: 0 }),
        };
        Ok(BreakerPermit {
            breaker: self,
            trial,
            in_flight: false,
            reported: false,
        })
    }

    /// The current state. An `Open` state whose cool-down has passed is reported as it is
    /// (`Open` with `until` in the past); the next request turns it half-open.
    pub fn state(&self) -> BreakerState {
        *self.lock()
    }

    /// A serializable view of the state.
    pub fn snapshot(&self) -> BreakerSnapshot {
        let now = self.clock.now();
        match self.state() {
            BreakerState::Closed {
                consecutive_failures,
            } => BreakerSnapshot {
                state: "closed",
                consecutive_failures,
                open_for_ms: None,
            },
            BreakerState::Open { until } => BreakerSnapshot {
                state: "open",
                consecutive_failures: 0,
                open_for_ms: Some(millis(until.saturating_duration_since(now))),
            },
            BreakerState::HalfOpen { .. } => BreakerSnapshot {
                state: "half_open",
                consecutive_failures: 0,
                open_for_ms: None,
            },
        }
    }

    fn on_success(&self) {
        *self.lock() = BreakerState::Closed {
            consecutive_failures: 0,
        };
    }

    fn on_failure(&self, trial: bool) {
        let now = self.clock.now();
        let mut state = self.lock();
        match *state {
            BreakerState::Closed {
                consecutive_failures,
            } => {
                let n = consecutive_failures.saturating_add(1);
                *state = if n >= self.cfg.failure_threshold {
                    BreakerState::Open {
                        until: now + self.cfg.cooldown,
                    }
                } else {
                    BreakerState::Closed {
                        consecutive_failures: n,
                    }
                };
            }
            BreakerState::HalfOpen { .. } if trial => {
                *state = BreakerState::Open {
                    until: now + self.cfg.cooldown,
                };
            }
            // A request sent before the breaker opened, finishing late: nothing new to learn.
            BreakerState::Open { .. } | BreakerState::HalfOpen { .. } => {}
        }
    }

    fn on_abandoned_trial(&self) {
        let mut state = self.lock();
        if let BreakerState::HalfOpen {
            trial_in_flight: true,
        } = *state
        {
            *state = BreakerState::HalfOpen {
                trial_in_flight: false,
            };
        }
    }
}

impl BreakerPermit<'_> {
    /// Whether this request is the half-open trial.
    pub fn is_trial(&self) -> bool {
        self.trial
    }

    /// The request is being handed to the endpoint (its concurrency slot is held and it is
    /// sent now): from here on, dropping the permit unreported (a cancelled request) counts
    /// as an endpoint failure. That includes the waits before a retry (a backoff, a
    /// Retry-After, the next concurrency slot): the attempt before it failed at the
    /// endpoint.
    pub fn in_flight(&mut self) {
        self.in_flight = true;
    }

    /// The request was not sent, or failed for a reason that is not the endpoint's: record
    /// nothing (a trial's slot goes to the next request).
    pub fn release(mut self) {
        self.reported = true;
        if self.trial {
            self.breaker.on_abandoned_trial();
        }
    }

    /// The request reached the endpoint and got a usable answer.
    pub fn success(mut self) {
        self.reported = true;
        self.breaker.on_success();
    }

    /// The request failed at the endpoint (transport, HTTP error, protocol).
    pub fn failure(mut self) {
        self.reported = true;
        self.breaker.on_failure(self.trial);
    }
}

impl Drop for BreakerPermit<'_> {
    fn drop(&mut self) {
        if self.reported {
            return;
        }
        if self.in_flight {
            // Cancelled at the endpoint (a timeout by another name), or after it failed.
            self.breaker.cancelled.fetch_add(1, Ordering::Relaxed);
            self.breaker.on_failure(self.trial);
        } else {
            // Never sent: the endpoint is not to blame.
            self.breaker
                .cancelled_unsent
                .fetch_add(1, Ordering::Relaxed);
            if self.trial {
                self.breaker.on_abandoned_trial();
            }
        }
    }
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn breaker(threshold: u32, cooldown_s: u64) -> (Arc<ManualClock>, CircuitBreaker) {
        let clock = Arc::new(ManualClock::new());
        let b = CircuitBreaker::new(
            BreakerConfig {
                failure_threshold: threshold,
                cooldown: Duration::from_secs(cooldown_s),
            },
            clock.clone(),
        );
        (clock, b)
    }

    #[test]
    fn opens_after_threshold_and_recovers_through_a_trial() {
        let (clock, b) = breaker(3, 10);
        for n in 1..3 {
            b.try_acquire().unwrap().failure();
            assert_eq!(
                b.state(),
                BreakerState::Closed {
                    consecutive_failures: n
                }
            );
        }
        b.try_acquire().unwrap().failure();
        assert!(matches!(b.state(), BreakerState::Open { .. }));
        let e = b.try_acquire().unwrap_err();
        assert_eq!(
            e,
            ProgressError::CircuitOpen {
                retry_in_ms: 10_000
            }
        );
        assert_eq!(b.snapshot().state, "open");
        assert_eq!(b.snapshot().open_for_ms, Some(10_000));

        clock.advance(Duration::from_secs(4));
        assert_eq!(
            b.try_acquire().unwrap_err(),
            ProgressError::CircuitOpen { retry_in_ms: 6_000 }
        );

        clock.advance(Duration::from_secs(6));
        let trial = b.try_acquire().unwrap();
        assert!(trial.is_trial());
        // Only one trial at a time.
        assert!(matches!(
            b.try_acquire(),
            Err(ProgressError::CircuitOpen { .. })
        ));
        assert_eq!(b.snapshot().state, "half_open");
        trial.failure();
        assert!(matches!(b.state(), BreakerState::Open { .. }));

        clock.advance(Duration::from_secs(10));
        let trial = b.try_acquire().unwrap();
        trial.success();
        assert_eq!(
            b.state(),
            BreakerState::Closed {
                consecutive_failures: 0
            }
        );
    }

    #[test]
    fn success_resets_the_count() {
        let (_clock, b) = breaker(2, 1);
        b.try_acquire().unwrap().failure();
        b.try_acquire().unwrap().success();
        b.try_acquire().unwrap().failure();
        assert_eq!(
            b.state(),
            BreakerState::Closed {
                consecutive_failures: 1
            }
        );
    }

    #[test]
    fn abandoned_trial_frees_the_slot() {
        let (clock, b) = breaker(1, 1);
        b.try_acquire().unwrap().failure();
        clock.advance(Duration::from_secs(1));
        drop(b.try_acquire().unwrap());
        assert_eq!(
            b.state(),
            BreakerState::HalfOpen {
                trial_in_flight: false
            }
        );
        assert!(b.try_acquire().unwrap().is_trial());
    }

    #[test]
    fn a_request_cancelled_in_flight_is_a_failure() {
        let (clock, b) = breaker(2, 5);
        for n in 1..=2u32 {
            let mut p = b.try_acquire().unwrap();
            p.in_flight();
            drop(p);
            assert_eq!(b.cancelled(), u64::from(n));
        }
        assert!(matches!(b.state(), BreakerState::Open { .. }));
        assert!(b.try_acquire().is_err());
        // A trial cancelled at the endpoint re-opens the breaker for another cool-down.
        clock.advance(Duration::from_secs(5));
        let mut trial = b.try_acquire().unwrap();
        assert!(trial.is_trial());
        trial.in_flight();
        drop(trial);
        assert_eq!(
            b.try_acquire().unwrap_err(),
            ProgressError::CircuitOpen { retry_in_ms: 5_000 }
        );
        assert_eq!(b.cancelled(), 3);
        assert_eq!(b.cancelled_unsent(), 0);
    }

    #[test]
    fn a_released_permit_records_nothing() {
        let (_clock, b) = breaker(1, 5);
        let mut p = b.try_acquire().unwrap();
        p.in_flight();
        p.release();
        b.try_acquire().unwrap().release();
        assert_eq!(
            b.state(),
            BreakerState::Closed {
                consecutive_failures: 0
            }
        );
        assert_eq!(b.cancelled(), 0);
    }

    #[test]
    fn a_request_cancelled_before_it_was_sent_records_nothing() {
        let (_clock, b) = breaker(1, 5);
        for n in 1..=3u64 {
            // Queued for a concurrency slot when the caller's deadline dropped it.
            drop(b.try_acquire().unwrap());
            assert_eq!(b.cancelled_unsent(), n);
        }
        assert_eq!(
            b.state(),
            BreakerState::Closed {
                consecutive_failures: 0
            }
        );
        assert_eq!(b.cancelled(), 0);
        // Released permits are reported: not counted as cancelled at all.
        b.try_acquire().unwrap().release();
        assert_eq!(b.cancelled_unsent(), 3);
    }

    #[test]
    fn late_failure_while_open_does_not_extend() {
        let (clock, b) = breaker(1, 5);
        let early = b.try_acquire().unwrap();
        b.try_acquire().unwrap().failure();
        let BreakerState::Open { until } = b.state() else {
            panic!("expected open")
        };
        clock.advance(Duration::from_secs(2));
        early.failure();
        assert_eq!(b.state(), BreakerState::Open { until });
    }
}
