//! The `openai` backend against an in-process fake OpenAI-compatible server on 127.0.0.1:0.
//! The fake checks every request (model, temperature, eight labelled images, JPEG data URLs
//! within 320×240); each test asserts it found nothing wrong.

use std::sync::Arc;
use std::time::Duration;

use crate::support::fake_openai::{decode_jpeg_url, FakeOpenAi, FakeOptions, Reply};
use crate::support::{self, episode, obs, TASK};
use fare_progress::probe::synthetic_views;
use fare_progress::{
    BreakerState, EpisodeContext, ManualClock, Observation, OpenAiBackend, OpenAiConfig,
    ProgressBackend, ProgressError, RecordingSleeper, ReferenceEnd,
};
use image::{Rgb, RgbImage};

const MODEL: &str = "grm-test";

struct Harness {
    fake: FakeOpenAi,
    backend: OpenAiBackend,
    sleeper: Arc<RecordingSleeper>,
    clock: Arc<ManualClock>,
}

async fn fake() -> FakeOpenAi {
    let mut opts = FakeOptions::new(MODEL);
    opts.instruction = Some(TASK.to_owned());
    FakeOpenAi::start(opts).await
}

fn config(fake: &FakeOpenAi) -> OpenAiConfig {
    OpenAiConfig {
        api_key_env: None,
        // Generous: tests run in parallel on a loaded machine; the timeout tests set theirs.
        timeout_ms: 30_000,
        max_retries: 0,
        backoff_initial_ms: 10,
        backoff_max_ms: 40,
        ..OpenAiConfig::new(fake.base_url(), MODEL)
    }
}

async fn harness_with(edit: impl FnOnce(&mut OpenAiConfig)) -> Harness {
    let fake = fake().await;
    let mut cfg = config(&fake);
    edit(&mut cfg);
    let (backend, clock, sleeper) = support::backend(cfg);
    Harness {
        fake,
        backend,
        sleeper,
        clock,
    }
}

async fn harness() -> Harness {
    harness_with(|_| {}).await
}

/// A harness whose circuit breaker opens after `threshold` failures and cools down for
/// `cooldown_ms`.
async fn breaker_harness(threshold: u32, cooldown_ms: u64) -> Harness {
    harness_with(|c| {
        c.breaker_failure_threshold = threshold;
        c.breaker_cooldown_ms = cooldown_ms;
    })
    .await
}

impl Harness {
    async fn estimate(&self) -> Result<fare_progress::ProgressEstimate, ProgressError> {
        self.backend
            .estimate(episode().hop(&obs(0.2), &obs(0.4)).unwrap())
            .await
    }

    fn assert_clean(&self) {
        assert!(
            self.fake.violations().is_empty(),
            "{:?}",
            self.fake.violations()
        );
    }
}

#[tokio::test]
async fn valid_positive_score() {
    let h = harness().await;
    h.fake.push([Reply::answer("<score>+35%</score>")]);
    let est = h.estimate().await.unwrap();
    assert_eq!(est.value, 0.35);
    assert_eq!(est.raw.as_deref(), Some("<score>+35%</score>"));
    assert_eq!(est.attempts, 1);
    h.assert_clean();
    let reqs = h.fake.requests();
    assert_eq!(reqs.len(), 1);
    // Front views are downscaled to fit 320x240, wrist views go as they are.
    let sizes = &reqs[0].image_sizes;
    assert_eq!(sizes[0], (300, 240));
    assert_eq!(sizes[1], (300, 240));
    assert_eq!(&sizes[2..5], &[(300, 240), (160, 128), (160, 128)]);
    // The reference end is the blank (white) placeholder.
    let m = reqs[0].image_means[1];
    assert!(m.iter().all(|&c| c > 250.0), "{m:?}");
}

#[tokio::test]
async fn answers_give_their_scores() {
    let h = harness().await;
    for (answer, value) in [
        ("<score>-40%</score>", -0.4),
        // Scores over 100 % are clamped.
        ("<score>+180%</score>", 1.0),
        ("<score>-300%</score>", -1.0),
        // The fallback format: a bare percentage.
        ("The AFTER set is roughly 22% closer to done.", 0.22),
    ] {
        h.fake.push([Reply::answer(answer)]);
        assert_eq!(h.estimate().await.unwrap().value, value, "{answer}");
    }
    h.assert_clean();
}

#[tokio::test]
async fn garbage_is_invalid_not_zero() {
    let h = harness().await;
    h.fake
        .push([Reply::answer("I cannot judge these images, sorry.")]);
    let e = h.estimate().await.unwrap_err();
    assert_eq!(
        e,
        ProgressError::Unparsable {
            raw: "I cannot judge these images, sorry.".into()
        }
    );
    // The endpoint worked: an unparsable answer does not count against the breaker.
    assert_eq!(
        h.backend.circuit_breaker().state(),
        BreakerState::Closed {
            consecutive_failures: 0
        }
    );
    assert_eq!(h.backend.stats().unparsable, 1);
    h.assert_clean();
}

#[tokio::test]
async fn slow_answer_times_out() {
    let h = harness_with(|c| c.timeout_ms = 200).await;
    h.fake.push([Reply::Hang]);
    let e = h.estimate().await.unwrap_err();
    assert_eq!(e, ProgressError::Timeout { timeout_ms: 200 });
    assert_eq!(h.fake.chat_requests(), 1);
    // Timeouts are retried like other transport faults.
    let h = harness_with(|c| {
        c.timeout_ms = 200;
        c.max_retries = 1;
    })
    .await;
    h.fake.push([Reply::Hang, Reply::Hang]);
    assert_eq!(
        h.estimate().await.unwrap_err(),
        ProgressError::Timeout { timeout_ms: 200 }
    );
    assert_eq!(h.fake.chat_requests(), 2);
}

#[tokio::test]
async fn server_error_then_success_is_retried() {
    let h = harness_with(|c| c.max_retries = 2).await;
    h.fake.push([
        Reply::Status(500, "{\"error\":\"engine overloaded\"}".into()),
        Reply::answer("<score>+20%</score>"),
    ]);
    let est = h.estimate().await.unwrap();
    assert_eq!(est.value, 0.2);
    assert_eq!(est.attempts, 2);
    assert_eq!(h.fake.chat_requests(), 2);
    let waits = h.sleeper.waits();
    assert_eq!(waits.len(), 1);
    // First backoff: 10 ms with up to 50 % jitter.
    assert!(
        waits[0] >= Duration::from_millis(5) && waits[0] <= Duration::from_millis(10),
        "{waits:?}"
    );
    assert_eq!(h.backend.stats().retries, 1);
    h.assert_clean();
}

#[tokio::test]
async fn exhausted_retries_report_the_status() {
    let h = harness_with(|c| c.max_retries = 2).await;
    h.fake.push([
        Reply::Status(502, "bad gateway".into()),
        Reply::Status(503, "unavailable".into()),
        Reply::Status(500, "still broken".into()),
    ]);
    let e = h.estimate().await.unwrap_err();
    assert_eq!(
        e,
        ProgressError::Http {
            status: 500,
            body: "still broken".into()
        }
    );
    // Exponential: 10 ms then 20 ms, each with up to 50 % jitter.
    let waits = h.sleeper.waits();
    assert_eq!(waits.len(), 2);
    assert!(waits[1] >= Duration::from_millis(10) && waits[1] <= Duration::from_millis(20));
}

#[tokio::test]
async fn client_errors_are_not_retried() {
    let h = harness_with(|c| c.max_retries = 3).await;
    h.fake
        .push([Reply::Status(400, "{\"error\":\"model not found\"}".into())]);
    let e = h.estimate().await.unwrap_err();
    assert!(
        matches!(e, ProgressError::Http { status: 400, .. }),
        "{e:?}"
    );
    assert_eq!(h.fake.chat_requests(), 1);
}

#[tokio::test]
async fn rate_limit_honours_retry_after() {
    let h = harness_with(|c| c.max_retries = 2).await;
    h.fake.push([
        Reply::RateLimited(Some("2".into())),
        Reply::answer("<score>+5%</score>"),
    ]);
    let est = h.estimate().await.unwrap();
    assert_eq!(est.value, 0.05);
    assert_eq!(h.sleeper.waits(), vec![Duration::from_secs(2)]);
    h.assert_clean();

    // Without Retry-After it falls back to the backoff.
    h.fake.push([
        Reply::RateLimited(None),
        Reply::answer("<score>+5%</score>"),
    ]);
    h.estimate().await.unwrap();
    let waits = h.sleeper.waits();
    assert_eq!(waits.len(), 2);
    assert!(waits[1] <= Duration::from_millis(10));
}

#[tokio::test]
async fn rate_limit_beyond_the_cap_fails_at_once() {
    let h = harness_with(|c| {
        c.max_retries = 2;
        c.max_retry_after_ms = 10_000;
    })
    .await;
    h.fake.push([Reply::RateLimited(Some("3600".into()))]);
    let e = h.estimate().await.unwrap_err();
    assert_eq!(
        e,
        ProgressError::RateLimited {
            retry_after_ms: Some(3_600_000)
        }
    );
    assert_eq!(h.fake.chat_requests(), 1);
    assert!(h.sleeper.waits().is_empty());
}

#[tokio::test]
async fn dropped_connection() {
    let h = harness().await;
    h.fake.push([Reply::Drop]);
    let e = h.estimate().await.unwrap_err();
    assert!(matches!(e, ProgressError::Transport { .. }), "{e:?}");
    // With a retry, the next attempt succeeds.
    let h = harness_with(|c| c.max_retries = 1).await;
    h.fake
        .push([Reply::Drop, Reply::answer("<score>+12%</score>")]);
    let est = h.estimate().await.unwrap();
    assert_eq!(est.value, 0.12);
    assert_eq!(est.attempts, 2);
    h.assert_clean();
}

#[tokio::test]
async fn connection_refused() {
    // Bind and release a port so nothing listens on it.
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let backend = OpenAiBackend::new(OpenAiConfig {
        api_key_env: None,
        max_retries: 0,
        ..OpenAiConfig::new(format!("http://127.0.0.1:{port}/v1"), MODEL)
    })
    .unwrap();
    let e = backend
        .estimate(episode().hop(&obs(0.2), &obs(0.4)).unwrap())
        .await
        .unwrap_err();
    assert!(matches!(e, ProgressError::Connect { .. }), "{e:?}");
    let health = backend.health().await;
    assert!(!health.healthy);
}

#[tokio::test]
async fn malformed_json_and_empty_choices() {
    let h = harness().await;
    h.fake.push([
        Reply::Body("{\"choices\": [".into()),
        Reply::Body("{\"choices\": []}".into()),
        Reply::Body("{\"object\": \"chat.completion\"}".into()),
    ]);
    assert!(matches!(
        h.estimate().await.unwrap_err(),
        ProgressError::MalformedResponse { .. }
    ));
    assert_eq!(h.estimate().await.unwrap_err(), ProgressError::EmptyChoices);
    assert!(matches!(
        h.estimate().await.unwrap_err(),
        ProgressError::MalformedResponse { .. }
    ));
    assert_eq!(h.backend.stats().endpoint_failures, 3);
}

#[tokio::test]
async fn circuit_opens_and_later_closes() {
    let h = breaker_harness(2, 30_000).await;
    h.fake.push([
        Reply::Status(500, "down".into()),
        Reply::Status(500, "down".into()),
    ]);
    for _ in 0..2 {
        assert!(matches!(
            h.estimate().await.unwrap_err(),
            ProgressError::Http { status: 500, .. }
        ));
    }
    assert!(matches!(
        h.backend.circuit_breaker().state(),
        BreakerState::Open { .. }
    ));
    assert_eq!(h.backend.breaker().unwrap().state, "open");
    // While open: a fast error, and nothing reaches the server.
    let e = h.estimate().await.unwrap_err();
    assert_eq!(
        e,
        ProgressError::CircuitOpen {
            retry_in_ms: 30_000
        }
    );
    assert_eq!(h.fake.chat_requests(), 2);
    let health = h.backend.health().await;
    assert!(!health.healthy, "{health:?}");
    assert_eq!(health.breaker.unwrap().state, "open");

    // After the cool-down, one trial goes through; its success closes the breaker.
    h.clock.advance(Duration::from_secs(30));
    h.fake.push([Reply::answer("<score>+8%</score>")]);
    assert_eq!(h.estimate().await.unwrap().value, 0.08);
    assert_eq!(
        h.backend.circuit_breaker().state(),
        BreakerState::Closed {
            consecutive_failures: 0
        }
    );
    assert_eq!(h.fake.chat_requests(), 3);
    assert!(h.backend.health().await.healthy);
    assert_eq!(h.backend.stats().circuit_rejections, 1);
}

#[tokio::test]
async fn failed_trial_reopens_the_circuit() {
    let h = breaker_harness(1, 1_000).await;
    h.fake.push([Reply::Drop, Reply::Drop]);
    assert!(h.estimate().await.is_err());
    h.clock.advance(Duration::from_secs(1));
    assert!(matches!(
        h.estimate().await.unwrap_err(),
        ProgressError::Transport { .. }
    ));
    assert!(matches!(
        h.estimate().await.unwrap_err(),
        ProgressError::CircuitOpen { retry_in_ms: 1_000 }
    ));
    assert_eq!(h.fake.chat_requests(), 2);
}

/// An observation whose three views are solid `rgb`.
fn solid(rgb: [u8; 3]) -> Observation {
    Observation::new(vec![
        RgbImage::from_pixel(320, 256, Rgb(rgb)),
        RgbImage::from_pixel(160, 128, Rgb(rgb)),
        RgbImage::from_pixel(160, 128, Rgb(rgb)),
    ])
    .unwrap()
}

/// Solid red, green and blue observations: the fake tells them apart by `dominant`.
fn primaries() -> [Observation; 3] {
    [
        solid([220, 20, 20]),
        solid([20, 220, 20]),
        solid([20, 20, 220]),
    ]
}

fn dominant(m: [f64; 3]) -> usize {
    (0..3).max_by(|&a, &b| m[a].total_cmp(&m[b])).unwrap_or(0)
}

#[tokio::test]
async fn batch_of_three_with_one_failing() {
    let h = harness_with(|c| c.max_concurrency = 3).await;
    // Answers depend on the AFTER image, not on arrival order; each waits until all three
    // requests are in flight, which proves they were sent concurrently.
    h.fake.set_selector(|rec| {
        let inner = match dominant(rec.after_front_mean) {
            0 => Reply::answer("<score>+30%</score>"),
            1 => Reply::answer("<score>-10%</score>"),
            _ => Reply::Status(500, "hypothesis crashed the server".into()),
        };
        Reply::Gate(3, Box::new(inner))
    });
    let ctx = episode();
    let current = obs(0.3);
    let [red, green, blue] = primaries();
    let pairs = [(&current, &red), (&current, &green), (&current, &blue)];
    let out =
        fare_progress::estimate_batch(&h.backend, &ctx, &pairs, Duration::from_secs(20)).await;
    assert_eq!(out.len(), 3);
    assert_eq!(out[0].as_ref().unwrap().value, 0.3);
    assert_eq!(out[1].as_ref().unwrap().value, -0.1);
    assert!(matches!(
        out[2],
        Err(ProgressError::Http { status: 500, .. })
    ));
    assert_eq!(h.fake.max_in_flight(), 3);
    h.assert_clean();
    // All three share o_t as BEFORE: byte-identical images.
    let reqs = h.fake.requests();
    assert_eq!(reqs[0].image_urls[..5], reqs[1].image_urls[..5]);
    assert_eq!(reqs[1].image_urls[..5], reqs[2].image_urls[..5]);
}

#[tokio::test]
async fn batch_deadline_cancels_the_straggler() {
    // The deadline must outlast the two answered requests even on a loaded machine, and
    // the client timeout must outlast the deadline.
    let h = harness_with(|c| {
        c.max_concurrency = 3;
        c.timeout_ms = 60_000;
    })
    .await;
    h.fake
        .set_selector(|rec| match dominant(rec.after_front_mean) {
            2 => Reply::Hang,
            _ => Reply::answer("<score>+1%</score>"),
        });
    let ctx = episode();
    let current = obs(0.3);
    let [red, green, blue] = primaries();
    let pairs = [(&current, &red), (&current, &blue), (&current, &green)];
    let out = fare_progress::estimate_batch(&h.backend, &ctx, &pairs, Duration::from_secs(6)).await;
    assert_eq!(out[0].as_ref().unwrap().value, 0.01);
    assert_eq!(
        out[1].as_ref().unwrap_err(),
        &ProgressError::DeadlineExceeded { deadline_ms: 6000 }
    );
    assert_eq!(out[2].as_ref().unwrap().value, 0.01);
}

#[tokio::test]
async fn concurrency_limit_is_respected() {
    let h = harness_with(|c| c.max_concurrency = 1).await;
    let ctx = episode();
    let current = obs(0.3);
    let others: Vec<Observation> = (0..3).map(|i| obs(0.4 + 0.1 * i as f32)).collect();
    let pairs: Vec<_> = others.iter().map(|o| (&current, o)).collect();
    let out =
        fare_progress::estimate_batch(&h.backend, &ctx, &pairs, Duration::from_secs(20)).await;
    assert!(out.iter().all(|r| r.is_ok()));
    assert_eq!(h.fake.max_in_flight(), 1);
}

#[tokio::test]
async fn repeated_images_are_byte_identical() {
    let h = harness().await;
    let ctx = episode();
    let (o0, o1, o2) = (obs(0.0), obs(0.1), obs(0.2));
    h.backend
        .estimate(ctx.hop(&o0, &o1).unwrap())
        .await
        .unwrap();
    h.backend
        .estimate(ctx.hop(&o1, &o2).unwrap())
        .await
        .unwrap();
    h.assert_clean();
    let reqs = h.fake.requests();
    let (a, b) = (&reqs[0].image_urls, &reqs[1].image_urls);
    // Reference start and placeholder repeat in every request.
    assert_eq!(a[0], b[0]);
    assert_eq!(a[1], b[1]);
    // At step 0 BEFORE is the first observation: its front view is the reference start.
    assert_eq!(a[0], a[2]);
    // BEFORE of the second request = AFTER of the first, byte for byte.
    assert_eq!(a[5..8], b[2..5]);
    assert_ne!(a[5], b[5]);
    let stats = h.backend.stats();
    // Encoded: o0 (3 views), o1 (3), o2 (3) and the placeholder; everything else was reused.
    assert_eq!(stats.image_cache_misses, 10);
    assert_eq!(stats.image_cache_hits, 6);
}

#[tokio::test]
async fn reference_end_can_be_the_session_goal() {
    let h = harness_with(|c| c.reference_end = ReferenceEnd::SessionGoal).await;
    let goal = solid([10, 200, 10]);
    let ctx = EpisodeContext::new(TASK, obs(0.0), Some(goal)).unwrap();
    h.backend
        .estimate(ctx.hop(&obs(0.1), &obs(0.2)).unwrap())
        .await
        .unwrap();
    h.assert_clean();
    let rec = &h.fake.requests()[0];
    assert_eq!(dominant(rec.image_means[1]), 1);
    let img = decode_jpeg_url(&rec.image_urls[1]).unwrap();
    assert_eq!(img.dimensions(), (300, 240));
}

#[tokio::test]
async fn wrong_view_count_is_rejected_before_sending() {
    let h = harness().await;
    let two = Observation::new(synthetic_views(0.0)[..2].to_vec()).unwrap();
    let ctx = EpisodeContext::new(TASK, two.clone(), None).unwrap();
    let e = h
        .backend
        .estimate(ctx.hop(&two, &two).unwrap())
        .await
        .unwrap_err();
    assert!(matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "after.views"));
    assert_eq!(h.fake.chat_requests(), 0);
}

#[tokio::test]
async fn empty_instruction_is_rejected_before_sending() {
    let h = harness().await;
    let ctx = EpisodeContext::new(" ", obs(0.0), None).unwrap();
    let e = h
        .backend
        .estimate(ctx.hop(&obs(0.1), &obs(0.2)).unwrap())
        .await
        .unwrap_err();
    assert!(matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "instruction"));
    assert_eq!(h.fake.chat_requests(), 0);
}

#[tokio::test]
async fn api_key_from_env_is_sent() {
    // Read a variable every process here has rather than setting one: set_var races
    // with the getenv calls of other test threads.
    let path = std::env::var("PATH").expect("PATH is set for cargo");
    let h = harness_with(|c| c.api_key_env = Some("PATH".into())).await;
    h.estimate().await.unwrap();
    assert_eq!(
        h.fake.requests()[0].authorization,
        Some(format!("Bearer {path}"))
    );
    // An unset variable (or none configured): no header.
    let h = harness_with(|c| c.api_key_env = Some("FARE_PROGRESS_TEST_UNSET_VARIABLE_9F3A".into()))
        .await;
    h.estimate().await.unwrap();
    assert_eq!(h.fake.requests()[0].authorization, None);
}

#[tokio::test]
async fn health_lists_models() {
    let h = harness().await;
    let r = h.backend.health().await;
    assert!(r.healthy, "{r:?}");
    assert_eq!(r.models, vec![MODEL.to_owned()]);
    assert_eq!(h.fake.model_requests(), 1);
    let other = harness_with(|c| c.model = "another-model".into()).await;
    let r = other.backend.health().await;
    assert!(!r.healthy);
    assert!(r.detail.contains("another-model"), "{}", r.detail);
}

#[tokio::test]
async fn custom_template_file() {
    let dir = std::env::temp_dir().join(format!("fare-progress-template-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("one_view.txt");
    std::fs::write(
        &path,
        "Task: {task}\nSTART: <image>\nEND: <image>\nBEFORE: <image>\nAFTER: <image>\nAnswer <score>±NN%</score>.",
    )
    .unwrap();
    let mut opts = FakeOptions::new(MODEL);
    opts.labels = ["START:", "END:", "BEFORE:", "AFTER:"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let fake = FakeOpenAi::start(opts).await;
    let backend = OpenAiBackend::new(OpenAiConfig {
        prompt_template: Some(path.clone()),
        ..config(&fake)
    })
    .unwrap();
    let one = Observation::new(vec![synthetic_views(0.0).remove(0)]).unwrap();
    let ctx = EpisodeContext::new(TASK, one.clone(), None).unwrap();
    fake.push([Reply::answer("<score>+3%</score>")]);
    assert_eq!(
        backend
            .estimate(ctx.hop(&one, &one).unwrap())
            .await
            .unwrap()
            .value,
        0.03
    );
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
    std::fs::remove_dir_all(&dir).ok();
}
