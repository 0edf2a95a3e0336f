//! Parity with the reference fixture `tests/fixtures/lingbot-va-tiny` (see its README).

use std::path::PathBuf;

use fare_wam::Backend;

fn fixture(name: &str) -> PathBuf {
    let p = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures")).join(name);
    assert!(
        p.join("case_config.json").is_file(),
        "fixture {} not found (it is committed with the repository)",
        p.display()
    );
    p
}

#[test]
fn lingbot_va_tiny_matches_reference() {
    check(Backend::Kernels);
}

/// The same fixture with the model loaded for candle's generic ops.
#[test]
fn lingbot_va_tiny_matches_reference_with_generic_ops() {
    check(Backend::Candle);
}

fn check(backend: Backend) {
    let report = fare_wam::parity::check_parity_with(&fixture("lingbot-va-tiny"), backend).unwrap();
    for t in &report.tensors {
        println!(
            "{:<24} max_abs {:.3e} max_rel {:.3e}",
            t.name, t.max_abs, t.max_rel
        );
    }
    let names: Vec<&str> = report.tensors.iter().map(|t| t.name.as_str()).collect();
    for want in [
        "fwd.video_out",
        "fwd.action_out",
        "chunk0.pred_latents",
        "chunk2.pred_actions",
    ] {
        assert!(names.contains(&want), "{want} was not compared: {names:?}");
    }
    println!(
        "{backend:?}: worst relative error {:.3e}",
        report.worst_rel()
    );
    assert!(
        report.passed(),
        "worst relative error {:.3e}",
        report.worst_rel()
    );
}
