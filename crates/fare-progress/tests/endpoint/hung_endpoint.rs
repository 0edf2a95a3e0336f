//! An endpoint that accepts TCP connections and never answers (issue 10): every way the
//! request can end — the caller's deadline cancelling it, the client's own timeout, a batch
//! deadline — counts as a failure, so the circuit breaker opens and later estimates fail
//! fast instead of each paying the whole deadline.

use std::sync::Arc;
use std::time::Duration;

use crate::support::fake_openai::SilentEndpoint;
use crate::support::{self, episode, obs};
use fare_progress::{
    BreakerState, ManualClock, Observation, OpenAiBackend, OpenAiConfig, ProgressBackend,
    ProgressError,
};

/// The caller's deadline in the cancellation tests. Generous, so that encoding the images
/// (before the request is in flight) always finishes first on a loaded machine.
const CALLER_DEADLINE: Duration = Duration::from_secs(2);
/// Bound on a call that must fail fast; far below the client's own 60 s timeout.
const FAST: Duration = Duration::from_secs(10);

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
