//! `progress_probe` (what `fare progress-probe` runs) against the fake endpoint.

use crate::support::fake_openai::{FakeOpenAi, FakeOptions, Reply};
use fare_progress::probe::{
    progress_probe, synthetic_views, ProbeOptions, DEFAULT_PROBE_INSTRUCTION,
};
use fare_progress::ErrorKind;

const MODEL: &str = "grm-probe";

fn options(fake: &FakeOpenAi) -> ProbeOptions {
    let mut o = ProbeOptions::new(fake.base_url(), MODEL);
    o.config.api_key_env = None;
    o
}

#[tokio::test]
async fn synthetic_images_valid_answer() {
    let mut fo = FakeOptions::new(MODEL);
    fo.instruction = Some(DEFAULT_PROBE_INSTRUCTION.to_owned());
    let fake = FakeOpenAi::start(fo).await;
    fake.push([Reply::answer("<score>+42%</score>")]);
    let r = progress_probe(&options(&fake)).await.unwrap();
    assert!(r.valid);
    assert_eq!(r.progress, Some(0.42));
    assert_eq!(r.raw.as_deref(), Some("<score>+42%</score>"));
    assert!(r.latency_ms > 0.0);
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
    // One JSON line with the documented fields.
    let line = serde_json::to_string(&r).unwrap();
    assert!(!line.contains('\n'));
    let v: serde_json::Value = serde_json::from_str(&line).unwrap();
    for key in ["progress", "valid", "latency_ms", "raw"] {
        assert!(v.get(key).is_some(), "{key} missing in {line}");
    }
}

#[tokio::test]
async fn image_files_and_unparsable_answer() {
    let dir = std::env::temp_dir().join(format!("fare-progress-probe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let write = |tag: &str, t: f32| -> Vec<std::path::PathBuf> {
        synthetic_views(t)
            .iter()
            .enumerate()
            .map(|(i, img)| {
                let p = dir.join(format!("{tag}_{i}.png"));
                img.save(&p).unwrap();
                p
            })
            .collect()
    };
    let mut fo = FakeOptions::new(MODEL);
    fo.instruction = Some("open the lid".into());
    let fake = FakeOpenAi::start(fo).await;
    fake.push([Reply::answer("hmm, hard to say")]);
    let mut o = options(&fake);
    o.instruction = Some("open the lid".into());
    o.before = Some(write("before", 0.1));
    o.after = Some(write("after", 0.9));
    let r = progress_probe(&o).await.unwrap();
    assert!(!r.valid);
    assert_eq!(r.progress, None);
    assert_eq!(r.raw.as_deref(), Some("hmm, hard to say"));
    assert_eq!(r.error_kind, Some(ErrorKind::Unparsable));
    assert!(fake.violations().is_empty(), "{:?}", fake.violations());
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test]
async fn unreachable_endpoint_is_a_result_not_an_error() {
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let mut o = ProbeOptions::new(format!("http://127.0.0.1:{port}/v1"), MODEL);
    o.config.api_key_env = None;
    let r = progress_probe(&o).await.unwrap();
    assert!(!r.valid);
    assert_eq!(r.error_kind, Some(ErrorKind::Connect));
    assert!(r.error.unwrap().contains("127.0.0.1"));
}
