//! Parity on a fixture that evicts (see tests/fixtures/lingbot-va-tiny-evict/README.md).

use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures"))
}

#[test]
fn eviction_fixture_matches_reference() {
    // The eviction run reuses the reference fixture's weights.
    let weights = fixtures().join("lingbot-va-tiny/transformer");
    assert!(
        weights.join("config.json").is_file(),
        "{} not found (it is committed with the repository)",
        weights.display()
    );
    let tmp = eviction_fixture(&weights);
    let report = fare_wam::check_parity(tmp.path()).unwrap();
    for t in &report.tensors {
        println!(
            "{:<24} max_abs {:.3e} max_rel {:.3e}",
            t.name, t.max_abs, t.max_rel
        );
    }
    assert_eq!(report.tensors.len(), 12, "6 chunks × (latents, actions)");
    assert!(
        report.passed(),
        "worst relative error {:.3e}",
        report.worst_rel()
    );
}

/// The eviction fixture in bf16 (kernels and candle's ops), against its own yardstick.
#[test]
fn eviction_fixture_in_bf16_is_within_the_yardstick() {
    let tmp = eviction_fixture(&fixtures().join("lingbot-va-tiny/transformer"));
    for backend in [fare_wam::Backend::Kernels, fare_wam::Backend::Candle] {
        crate::parity::check_bf16(tmp.path(), backend);
    }
}

/// The eviction fixture's files in a temporary folder, with the reference fixture's weights
/// linked in as its `transformer/`.
fn eviction_fixture(weights: &std::path::Path) -> tempfile::TempDir {
    let own = fixtures().join("lingbot-va-tiny-evict");
    let tmp = tempfile::tempdir().unwrap();
    for f in [
        "case_config.json",
        "cases.safetensors",
        "bf16_yardstick.json",
    ] {
        std::fs::copy(own.join(f), tmp.path().join(f)).unwrap();
    }
    std::os::unix::fs::symlink(weights, tmp.path().join("transformer")).unwrap();
    tmp
}
