//! Client overhead of one `openai` estimate against the in-process fake server (which
//! answers at once and skips its checks, so what is timed is the client: hashing, JPEG
//! encoding, JSON, loopback HTTP, parsing), for three views of 320×256 (W×H).
//!
//! Run: `cargo bench -p fare-progress --bench overhead` (prints medians and p90s).
//! Timings on a shared machine are noisy; the medians over many repetitions are reported.

#[path = "../tests/endpoint/support/fake_openai.rs"]
mod fake_openai;

use std::time::{Duration, Instant};

use fake_openai::{FakeOpenAi, FakeOptions, Reply};
use fare_progress::imaging::resize_triangle;
use fare_progress::openai::encode::encode_data_url;
use fare_progress::probe::synthetic_views;
use fare_progress::{EpisodeContext, Observation, OpenAiBackend, OpenAiConfig, ProgressBackend};
use image::RgbImage;

const MODEL: &str = "bench";
const VIEW_W: u32 = 320;
const VIEW_H: u32 = 256;
const WARMUP: usize = 5;
const ITERS: usize = 60;
/// Amplitude of the per-pixel noise added to every view (8-bit levels), so that frames
/// are unique and JPEG sizes resemble a real camera's rather than flat renderings'.
const NOISE: i32 = 3;

/// A 320×256 view: the synthetic front scene at `t`, varied per view, with sensor-like
/// noise from `seed`.
fn view(t: f32, v: usize, seed: u64) -> RgbImage {
    let mut img = synthetic_views(t).swap_remove(0);
    if v > 0 {
        image::imageops::flip_horizontal_in_place(&mut img);
    }
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(v as u64 * 1442695040888963407 + 1);
    for p in img.pixels_mut() {
        for c in p.0.iter_mut() {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let n = ((state >> 33) % (2 * NOISE as u64 + 1)) as i32 - NOISE;
            *c = (i32::from(*c) + n + if v == 2 { 8 } else { 0 }).clamp(0, 255) as u8;
        }
    }
    debug_assert_eq!(img.dimensions(), (VIEW_W, VIEW_H));
    img
}

fn observation(t: f32, seed: u64) -> Observation {
    Observation::new((0..3).map(|v| view(t, v, seed)).collect()).expect("valid views")
}

fn stats(name: &str, mut samples: Vec<Duration>) {
    samples.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let median = ms(samples[samples.len() / 2]);
    let p90 = ms(samples[samples.len() * 9 / 10]);
    let min = ms(samples[0]);
    println!("{name:<58} median {median:7.3} ms   p90 {p90:7.3} ms   min {min:7.3} ms");
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(run());
}

async fn run() {
    let mut fo = FakeOptions::new(MODEL);
    fo.validate = false;
    fo.default_reply = Reply::answer("<score>+12%</score>");
    let fake = FakeOpenAi::start(fo).await;
    let backend = OpenAiBackend::new(OpenAiConfig {
        api_key_env: None,
        max_retries: 0,
        ..OpenAiConfig::new(fake.base_url(), MODEL)
    })
    .expect("backend");

    // Frames are made before timing.
    let n = WARMUP + ITERS;
    let frames: Vec<(Observation, Observation, Observation)> = (0..n)
        .map(|i| {
            let s = 3 * i as u64;
            (
                observation(0.0, s),
                observation(0.3, s + 1),
                observation(0.6, s + 2),
            )
        })
        .collect();

    println!(
        "fare-progress client overhead per estimate: 3 views of {VIEW_W}x{VIEW_H} (WxH), \
         fake server on 127.0.0.1, {ITERS} runs after {WARMUP} warm-up"
    );

    // Cold: new episode, new BEFORE, new AFTER: 7 JPEG encodes (+ the cached placeholder).
    let mut cold = Vec::new();
    for (i, (start, before, after)) in frames.iter().enumerate() {
        let ctx = EpisodeContext::new("push the block", start.clone(), None).unwrap();
        let t0 = Instant::now();
        let est = backend
            .estimate(ctx.hop(before, after).unwrap())
            .await
            .expect("estimate");
        let dt = t0.elapsed();
        assert_eq!(est.value, 0.12);
        if i >= WARMUP {
            cold.push(dt);
        }
    }
    stats("cold: 8 images (7 encoded, 1 cached), request, parse", cold);

    // Incremental episode: BEFORE = previous AFTER and the reference start are cached, so
    // each estimate encodes the 3 new AFTER views.
    // Fresh frames (the cold run cached its own).
    let chain: Vec<Observation> = (0..=n)
        .map(|i| observation(0.5, 1_000_000 + i as u64))
        .collect();
    let ctx = EpisodeContext::new("push the block", chain[0].clone(), None).unwrap();
    let mut incremental = Vec::new();
    for (i, w) in chain.windows(2).enumerate() {
        let t0 = Instant::now();
        backend
            .estimate(ctx.hop(&w[0], &w[1]).unwrap())
            .await
            .expect("estimate");
        if i >= WARMUP {
            incremental.push(t0.elapsed());
        }
    }
    stats(
        "incremental: 8 images (3 encoded, 5 cached), request, parse",
        incremental,
    );

    // Everything cached: hashing, JSON, HTTP round trip, parsing.
    let (b, a) = (&chain[1], &chain[2]);
    let mut cached = Vec::new();
    for i in 0..n {
        let t0 = Instant::now();
        backend
            .estimate(ctx.hop(b, a).unwrap())
            .await
            .expect("estimate");
        if i >= WARMUP {
            cached.push(t0.elapsed());
        }
    }
    stats("cached: 8 images (0 encoded), request, parse", cached);

    // One JPEG encode (downscale 320x256 -> 300x240, quality 90), synchronously.
    let img = view(0.5, 0, 999);
    let mut enc = Vec::new();
    let mut bytes = 0;
    for i in 0..n {
        let t0 = Instant::now();
        let url = encode_data_url(&img, 320, 240, 90).expect("encode");
        if i >= WARMUP {
            enc.push(t0.elapsed());
        }
        bytes = url.len();
    }
    stats("one view: downscale + JPEG + base64 (sequential)", enc);
    let mut rs = Vec::new();
    let mut small = img.clone();
    for i in 0..n {
        let t0 = Instant::now();
        small = resize_triangle(&img, 300, 240);
        if i >= WARMUP {
            rs.push(t0.elapsed());
        }
    }
    stats("  of which downscale 320x256 -> 300x240", rs);
    let mut js = Vec::new();
    for i in 0..n {
        let t0 = Instant::now();
        encode_data_url(&small, 320, 240, 90).expect("encode");
        if i >= WARMUP {
            js.push(t0.elapsed());
        }
    }
    stats("  of which JPEG + base64 of 300x240", js);
    let mut im = Vec::new();
    for i in 0..n {
        let t0 = Instant::now();
        let _ = image::imageops::resize(&img, 300, 240, image::imageops::FilterType::Triangle);
        if i >= WARMUP {
            im.push(t0.elapsed());
        }
    }
    stats("  (for comparison: image::imageops::resize, Triangle)", im);
    let reqs = fake.chat_requests();
    println!(
        "data URL of one front view: {:.1} KiB; requests served: {reqs}; backend stats: {:?}",
        bytes as f64 / 1024.0,
        backend.stats()
    );
}
