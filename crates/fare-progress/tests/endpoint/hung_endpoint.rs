//! An endpoint that accepts TCP connections and never answers: every way the
//! request can end — the caller's deadline cancelling it, the client's own timeout, a batch
//! deadline — counts as a failure, so the circuit breaker opens and later estimates fail
//! fast instead of each paying the whole deadline.
//!
//! What does not count: estimates cancelled while they queue for a concurrency slot behind
//! the hung request (they never reached the endpoint). What still does: an estimate
//! cancelled while it waits to resend after a failed attempt.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::support::fake_openai::{FakeOpenAi, FakeOptions, Reply, SilentEndpoint};
use crate::support::{self, episode, obs};
use fare_progress::{
    BreakerState, ManualClock, Observation, OpenAiBackend, OpenAiConfig, OpenAiOptions,
    ProgressBackend, ProgressError, Sleeper,
};

/// The caller's deadline in the cancellation tests. Generous, so that encoding the images
/// (before the request is in flight) always finishes first on a loaded machine.
const CALLER_DEADLINE: Duration = Duration::from_secs(2);
/// Bound on a call that must fail fast; far below the client's own 60 s timeout.
const FAST: Duration = Duration::from_secs(10);
/// The deadline of estimates queued for a concurrency slot. Their images are all in the
/// cache, so they reach the slot's queue at once.
const QUEUED_DEADLINE: Duration = Duration::from_millis(500);

fn backend(
    endpoint: &SilentEndpoint,
    edit: impl FnOnce(&mut OpenAiConfig),
) -> (OpenAiBackend, Arc<ManualClock>) {
    let mut cfg = OpenAiConfig {
        api_key_env: None,
        timeout_ms: 60_000,
        max_retries: 0,
        breaker_failure_threshold: 3,
        breaker_cooldown_ms: 30_000,
        ..OpenAiConfig::new(endpoint.base_url(), "grm-test")
    };
    edit(&mut cfg);
    let (backend, clock, _) = support::backend(cfg);
    (backend, clock)
}

async fn estimate(b: &OpenAiBackend) -> Result<fare_progress::ProgressEstimate, ProgressError> {
    b.estimate(episode().hop(&obs(0.2), &obs(0.4)).unwrap())
        .await
}

#[tokio::test]
async fn cancelled_requests_open_the_breaker() {
    let endpoint = SilentEndpoint::start().await;
    let (b, clock) = backend(&endpoint, |_| {});
    for n in 1..=3u64 {
        // What the server does: its deadline drops the estimate's future.
        let r = tokio::time::timeout(CALLER_DEADLINE, estimate(&b)).await;
        assert!(r.is_err(), "call {n} answered: {r:?}");
        assert_eq!(b.stats().cancelled, n);
    }
    assert!(
        matches!(b.circuit_breaker().state(), BreakerState::Open { .. }),
        "{:?}",
        b.circuit_breaker().state()
    );
    // The next call fails fast, without reaching the endpoint.
    let r = tokio::time::timeout(FAST, estimate(&b))
        .await
        .expect("the open breaker must answer at once");
    assert_eq!(
        r.unwrap_err(),
        ProgressError::CircuitOpen {
            retry_in_ms: 30_000
        }
    );
    assert_eq!(b.stats().requests, 3);
    assert_eq!(b.stats().circuit_rejections, 1);

    // After the cool-down the one trial goes out; cancelled too, it re-opens the breaker.
    clock.advance(Duration::from_secs(30));
    assert!(tokio::time::timeout(CALLER_DEADLINE, estimate(&b))
        .await
        .is_err());
    assert_eq!(b.stats().requests, 4);
    let r = tokio::time::timeout(FAST, estimate(&b)).await.unwrap();
    assert_eq!(
        r.unwrap_err(),
        ProgressError::CircuitOpen {
            retry_in_ms: 30_000
        }
    );
    assert!(endpoint.accepted() >= 1);
}

#[tokio::test]
async fn client_timeouts_open_the_breaker() {
    let endpoint = SilentEndpoint::start().await;
    let (b, _clock) = backend(&endpoint, |c| {
        c.timeout_ms = 200;
        c.max_retries = 1;
        c.breaker_failure_threshold = 2;
    });
    for _ in 0..2 {
        assert_eq!(
            estimate(&b).await.unwrap_err(),
            ProgressError::Timeout { timeout_ms: 200 }
        );
    }
    assert_eq!(b.stats().requests, 4);
    let r = tokio::time::timeout(FAST, estimate(&b)).await.unwrap();
    assert!(matches!(r, Err(ProgressError::CircuitOpen { .. })), "{r:?}");
    assert_eq!(b.stats().requests, 4);
}

#[tokio::test]
async fn a_missed_batch_deadline_counts_for_each_estimate() {
    let endpoint = SilentEndpoint::start().await;
    let (b, _clock) = backend(&endpoint, |c| c.max_concurrency = 3);
    let ctx = episode();
    let current = obs(0.3);
    let others: Vec<Observation> = (0..3).map(|i| obs(0.4 + 0.1 * i as f32)).collect();
    let pairs: Vec<_> = others.iter().map(|o| (&current, o)).collect();
    let out = fare_progress::estimate_batch(&b, &ctx, &pairs, CALLER_DEADLINE).await;
    for r in &out {
        assert_eq!(
            r.as_ref().unwrap_err(),
            &ProgressError::DeadlineExceeded { deadline_ms: 2_000 }
        );
    }
    assert_eq!(b.stats().cancelled, 3);
    assert!(matches!(
        b.circuit_breaker().state(),
        BreakerState::Open { .. }
    ));
    let out = tokio::time::timeout(
        FAST,
        fare_progress::estimate_batch(&b, &ctx, &pairs, Duration::from_secs(60)),
    )
    .await
    .expect("the open breaker must answer at once");
    assert!(out
        .iter()
        .all(|r| matches!(r, Err(ProgressError::CircuitOpen { .. }))));
}

#[tokio::test]
async fn estimates_cancelled_while_queued_for_a_slot_do_not_count() {
    let endpoint = SilentEndpoint::start().await;
    let (b, _clock) = backend(&endpoint, |c| {
        c.max_concurrency = 1;
        c.breaker_failure_threshold = 2;
    });
    // The first estimate takes the only slot and hangs at the endpoint; it is polled until
    // the endpoint has its connection, then kept alive (unpolled) like a request in flight.
    let mut hung = Box::pin(estimate(&b));
    let started = Instant::now();
    while endpoint.accepted() == 0 {
        assert!(
            started.elapsed() < FAST,
            "the request never reached the endpoint"
        );
        let r = tokio::time::timeout(Duration::from_millis(10), &mut hung).await;
        assert!(r.is_err(), "the silent endpoint answered: {r:?}");
    }
    let misses = b.stats().image_cache_misses;
    // More estimates than the threshold queue behind it, and their deadline cancels them.
    for n in 1..=3u64 {
        let r = tokio::time::timeout(QUEUED_DEADLINE, estimate(&b)).await;
        assert!(r.is_err(), "queued call {n} answered: {r:?}");
        assert_eq!(b.stats().cancelled_unsent, n);
    }
    let stats = b.stats();
    // Same images as the hung one: all from the cache, so nothing held them up before the
    // slot; none was sent.
    assert_eq!(stats.image_cache_misses, misses);
    assert_eq!(stats.requests, 1);
    assert_eq!(endpoint.accepted(), 1);
    assert_eq!(stats.cancelled, 0);
    assert_eq!(stats.endpoint_failures, 0);
    assert_eq!(
        b.circuit_breaker().state(),
        BreakerState::Closed {
            consecutive_failures: 0
        }
    );
    assert_eq!(b.circuit_breaker().snapshot().state, "closed");

    // The hung one, cancelled as the caller's deadline would (dropped at the endpoint),
    // counts.
    drop(hung);
    assert_eq!(b.stats().cancelled, 1);
    assert_eq!(
        b.circuit_breaker().state(),
        BreakerState::Closed {
            consecutive_failures: 1
        }
    );
    // A second request that hangs (the slot is free now) opens the breaker: hung requests
    // still do, the queued ones never did.
    let r = tokio::time::timeout(CALLER_DEADLINE, estimate(&b)).await;
    assert!(r.is_err(), "{r:?}");
    let stats = b.stats();
    assert_eq!((stats.cancelled, stats.cancelled_unsent), (2, 3));
    assert_eq!(stats.requests, 2);
    assert!(
        matches!(b.circuit_breaker().state(), BreakerState::Open { .. }),
        "{:?}",
        b.circuit_breaker().state()
    );
}

/// A sleeper whose waits never end: every backoff outlasts the caller's deadline.
#[derive(Debug)]
struct EndlessBackoff;

#[async_trait::async_trait]
impl Sleeper for EndlessBackoff {
    async fn sleep(&self, _d: Duration) {
        std::future::pending::<()>().await;
    }
}

#[tokio::test]
async fn an_estimate_cancelled_in_its_backoff_counts_the_failed_attempt() {
    let mut fo = FakeOptions::new("grm-test");
    fo.default_reply = Reply::Status(503, "overloaded".into());
    let fake = FakeOpenAi::start(fo).await;
    let b = OpenAiBackend::with_options(
        OpenAiConfig {
            api_key_env: None,
            timeout_ms: 30_000,
            max_retries: 2,
            breaker_failure_threshold: 3,
            ..OpenAiConfig::new(fake.base_url(), "grm-test")
        },
        OpenAiOptions {
            field_path: "progress.executed".into(),
            openai_section: None,
            clock: Arc::new(ManualClock::new()),
            sleeper: Arc::new(EndlessBackoff),
        },
    )
    .unwrap();
    // The 503 came back; the estimate waits to retry when its deadline cancels it.
    let r = tokio::time::timeout(CALLER_DEADLINE, estimate(&b)).await;
    assert!(r.is_err(), "{r:?}");
    let stats = b.stats();
    assert_eq!((stats.requests, stats.retries), (1, 1));
    assert_eq!((stats.cancelled, stats.cancelled_unsent), (1, 0));
    assert_eq!(
        b.circuit_breaker().state(),
        BreakerState::Closed {
            consecutive_failures: 1
        }
    );
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
}
