//! The cap on the response body (`max_response_bytes`): an answer over it is refused —
//! on its Content-Length before the body is read, or while a chunked body streams in —
//! with an error naming the config field and the limit, and counts as an endpoint failure.

use std::time::Duration;

use crate::support::fake_openai::{completion, FakeOpenAi, FakeOptions, Reply};
use crate::support::{self, episode, obs, TASK};
use fare_progress::{BreakerState, OpenAiBackend, OpenAiConfig, ProgressBackend, ProgressError};

const MODEL: &str = "grm-test";
/// The cap under test (small, so the oversized bodies are small too).
const CAP: usize = 4096;
/// The field the errors must name.
const FIELD: &str = "progress.executed.max_response_bytes";
/// Bound on a call that must fail without reading the body; far below the 60 s timeout.
const FAST: Duration = Duration::from_secs(10);

async fn harness(threshold: u32) -> (FakeOpenAi, OpenAiBackend) {
    let mut opts = FakeOptions::new(MODEL);
    opts.instruction = Some(TASK.to_owned());
    let fake = FakeOpenAi::start(opts).await;
    let (backend, _clock, _sleeper) = support::backend(OpenAiConfig {
        api_key_env: None,
        timeout_ms: 60_000,
        max_retries: 0,
        breaker_failure_threshold: threshold,
        max_response_bytes: CAP,
        ..OpenAiConfig::new(fake.base_url(), MODEL)
    });
    (fake, backend)
}

async fn estimate(b: &OpenAiBackend) -> Result<fare_progress::ProgressEstimate, ProgressError> {
    let r = tokio::time::timeout(
        FAST,
        b.estimate(episode().hop(&obs(0.2), &obs(0.4)).unwrap()),
    )
    .await;
    r.expect("the estimate must end without waiting for the body")
}

/// A chat completion answering `score` whose JSON is padded with trailing whitespace to
/// exactly `len` bytes.
fn completion_of_len(score: &str, len: usize) -> String {
    let mut body = completion(score);
    assert!(body.len() <= len, "{} > {len}", body.len());
    body.extend(std::iter::repeat_n(' ', len - body.len()));
    body
}

fn assert_too_large(e: &ProgressError, content_length: Option<u64>) {
    assert_eq!(
        e,
        &ProgressError::ResponseTooLarge {
            field: FIELD.into(),
            limit_bytes: CAP as u64,
            content_length,
        }
    );
    let msg = e.to_string();
    assert!(msg.contains(FIELD) && msg.contains("4096 bytes"), "{msg}");
}

#[tokio::test]
async fn an_answer_over_the_cap_with_a_content_length_is_refused() {
    let (fake, b) = harness(3).await;
    fake.push([
        // Declares one byte too many and never sends the body: refused on the header alone.
        Reply::DeclaredLength(CAP as u64 + 1),
        // A well-formed completion, too big.
        Reply::Body(completion_of_len("<score>+5%</score>", 3 * CAP)),
    ]);
    assert_too_large(&estimate(&b).await.unwrap_err(), Some(CAP as u64 + 1));
    assert_too_large(&estimate(&b).await.unwrap_err(), Some(3 * CAP as u64));
    let stats = b.stats();
    assert_eq!(stats.endpoint_failures, 2);
    assert_eq!(stats.requests, 2);
    assert_eq!(
        b.circuit_breaker().state(),
        BreakerState::Closed {
            consecutive_failures: 2
        }
    );
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
}

#[tokio::test]
async fn a_chunked_answer_over_the_cap_is_refused() {
    let (fake, b) = harness(2).await;
    fake.push([
        // Chunked transfer, no Content-Length: one byte over, in chunks of 1000.
        Reply::Chunked(completion_of_len("<score>+5%</score>", CAP + 1), 1000),
        // A body that never ends: cut off at the cap instead of read for ever.
        Reply::Endless(1024),
    ]);
    assert_too_large(&estimate(&b).await.unwrap_err(), None);
    assert_too_large(&estimate(&b).await.unwrap_err(), None);
    assert_eq!(b.stats().endpoint_failures, 2);
    // Two endpoint failures at threshold 2: the breaker is open.
    assert!(
        matches!(b.circuit_breaker().state(), BreakerState::Open { .. }),
        "{:?}",
        b.circuit_breaker().state()
    );
    assert!(matches!(
        estimate(&b).await.unwrap_err(),
        ProgressError::CircuitOpen { .. }
    ));
    assert_eq!(fake.chat_requests(), 2);
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
}

#[tokio::test]
async fn answers_up_to_the_cap_are_read_whole() {
    let (fake, b) = harness(3).await;
    fake.push([
        Reply::Body(completion_of_len("<score>+20%</score>", CAP)),
        Reply::Chunked(completion_of_len("<score>-30%</score>", CAP), 7),
        Reply::Chunked(completion("<score>+40%</score>"), 1),
    ]);
    for want in [0.2, -0.3, 0.4] {
        assert_eq!(estimate(&b).await.unwrap().value, want);
    }
    assert_eq!(b.stats().endpoint_failures, 0);
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
}

#[tokio::test]
async fn an_error_status_keeps_its_status_whatever_its_body_size() {
    let (fake, b) = harness(3).await;
    fake.push([Reply::Status(500, "e".repeat(10 * CAP))]);
    match estimate(&b).await.unwrap_err() {
        ProgressError::Http { status, body } => {
            assert_eq!(status, 500);
            // The start of the body, truncated (512 characters and an ellipsis).
            assert_eq!(body, format!("{}…", "e".repeat(512)));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(b.stats().endpoint_failures, 1);
}

#[tokio::test]
async fn a_shared_openai_section_is_named_in_the_error() {
    // A `fare serve` file keeps both roles' OpenAI settings in one `[progress.openai]`.
    let fake = FakeOpenAi::start(FakeOptions::new(MODEL)).await;
    let cfg = OpenAiConfig {
        api_key_env: None,
        max_retries: 0,
        max_response_bytes: CAP,
        ..OpenAiConfig::new(fake.base_url(), MODEL)
    };
    let opts = fare_progress::OpenAiOptions {
        openai_section: Some("progress.openai".into()),
        ..fare_progress::OpenAiOptions::default()
    };
    let b = fare_progress::roles::build_backend(
        &fare_progress::BackendConfig::Openai(cfg),
        "progress.executed",
        &opts,
    )
    .unwrap();
    fake.push([Reply::DeclaredLength(CAP as u64 + 1)]);
    let e = tokio::time::timeout(
        FAST,
        b.estimate(episode().hop(&obs(0.2), &obs(0.4)).unwrap()),
    )
    .await
    .unwrap()
    .unwrap_err();
    assert!(
        matches!(&e, ProgressError::ResponseTooLarge { field, .. } if field == "progress.openai.max_response_bytes"),
        "{e:?}"
    );
}
