//! fare-progress's real `openai` client against the server, and exact answers to
//! hand-made PNG requests.

use base64::Engine as _;
use fare_grm::{score_text, ServeOptions};
use fare_progress::openai::encode::encode_data_url;
use fare_progress::{EpisodeContext, Observation, OpenAiBackend, OpenAiConfig, ProgressBackend};
use image::RgbImage;

use crate::support::{self, content, post_chat, views, HopImages, Server, MODEL_ID};

const TASK: &str = "Pick up the red cube and place it in the bin.";

/// What the server decodes from what the client sends for `img`: the client's own JPEG
/// data URL, decoded by the same `image` crate.
fn as_sent(cfg: &OpenAiConfig, img: &RgbImage) -> RgbImage {
    let url = encode_data_url(
        img,
        cfg.max_image_width,
        cfg.max_image_height,
        cfg.jpeg_quality,
    )
    .unwrap();
    let b64 = url.strip_prefix("data:image/jpeg;base64,").unwrap();
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(b64)
        .unwrap();
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .unwrap()
        .to_rgb8()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fare_progress_client_round_trip() {
    let model = support::model(42);
    let server = Server::start(model.clone(), ServeOptions::default()).await;
    let cfg = OpenAiConfig {
        api_key_env: None,
        timeout_ms: 30_000,
        max_retries: 0,
        ..OpenAiConfig::new(server.base_url(), MODEL_ID)
    };
    let backend = OpenAiBackend::new(cfg.clone()).unwrap();

    let health = backend.health().await;
    assert!(health.healthy, "{health:?}");
    assert_eq!(health.models, [MODEL_ID]);

    // Model-sized views, and camera-sized ones that both sides resize (the client to fit
    // 320x240, the model to its input sizes).
    for (front, wrist) in [((64, 64), (32, 32)), ((320, 256), (160, 128))] {
        let start = views(front, wrist, 0);
        let before = views(front, wrist, 70);
        let after = views(front, wrist, 190);
        let ctx =
            EpisodeContext::new(TASK, Observation::new(start.to_vec()).unwrap(), None).unwrap();
        let (b, a) = (
            Observation::new(before.to_vec()).unwrap(),
            Observation::new(after.to_vec()).unwrap(),
        );
        let est = backend.estimate(ctx.hop(&b, &a).unwrap()).await.unwrap();

        let sent = |v: &[RgbImage; 3]| v.clone().map(|img| as_sent(&cfg, &img));
        let expected = model
            .hop(&as_sent(&cfg, &start[0]), &sent(&before), &sent(&after))
            .unwrap();
        assert!(
            expected.hop.abs() > 1e-3,
            "a degenerate test hop: {expected:?}"
        );
        assert_eq!(est.raw.as_deref(), Some(score_text(expected.hop).as_str()));
        assert!(
            (f64::from(est.value) - expected.hop).abs() < 1e-4,
            "{} vs {expected:?}",
            est.value
        );
        assert_eq!(est.attempts, 1);
    }
    let stats = backend.stats();
    assert_eq!(
        (stats.requests, stats.endpoint_failures, stats.unparsable),
        (2, 0, 0)
    );
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn png_requests_are_exact_and_deterministic() {
    let model = support::model(7);
    let server = Server::start(model.clone(), ServeOptions::default()).await;
    let hop = HopImages::sample();
    let expected = model.hop(&hop.start, &hop.before, &hop.after).unwrap();
    assert!(
        expected.hop.abs() > 1e-3,
        "a degenerate test hop: {expected:?}"
    );
    let body = hop.request().to_string();
    let (status, first) = post_chat(&server, body.clone()).await;
    assert_eq!(status, 200, "{first}");
    assert_eq!(content(&first), score_text(expected.hop));
    assert_eq!(first["object"], "chat.completion");
    assert_eq!(first["model"], MODEL_ID);
    assert_eq!(first["choices"][0]["finish_reason"], "stop");
    assert_eq!(first["choices"][0]["message"]["role"], "assistant");
    assert!(first["id"].as_str().unwrap().starts_with("chatcmpl-"));
    assert!(first["created"].as_u64().unwrap() > 1_600_000_000);
    let (status, second) = post_chat(&server, body).await;
    assert_eq!(status, 200);
    assert_eq!(content(&second), content(&first));
    assert_ne!(second["id"], first["id"]);

    // The reference end is not used: another one gives the same answer.
    let mut other = HopImages::sample();
    other.end = support::image(50, 40, [1, 2, 3]);
    let (_, third) = post_chat(&server, other.request().to_string()).await;
    assert_eq!(content(&third), content(&first));
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_requests_queue_for_the_inference_slots() {
    let model = support::model(11);
    let server = Server::start(
        model.clone(),
        ServeOptions {
            max_concurrency: 1,
            ..ServeOptions::default()
        },
    )
    .await;
    let hop = HopImages::sample();
    let expected = score_text(model.hop(&hop.start, &hop.before, &hop.after).unwrap().hop);
    let body = hop.request().to_string();
    let url = server.url("/v1/chat/completions");
    let calls: Vec<_> = (0..6)
        .map(|_| tokio::spawn(support::post_to(url.clone(), body.clone())))
        .collect();
    for call in calls {
        let (status, v) = call.await.unwrap();
        assert_eq!(status, 200, "{v}");
        assert_eq!(content(&v), expected);
    }
    server.shutdown().await;
}
