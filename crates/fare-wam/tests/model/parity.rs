//! Parity with the reference fixture `tests/fixtures/lingbot-va-tiny` (see its README).

use std::path::PathBuf;

use candle_core::Device;
use fare_wam::{Backend, Dtype};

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

/// One video token per latent pixel (patch 1x1x1, the bench model's), on both backends,
/// against the trainer's PyTorch implementation (tests/fixtures/lingbot-va-tiny-patch1).
#[test]
fn patch1_fixture_matches_the_trainer() {
    for backend in [Backend::Kernels, Backend::Candle] {
        let report =
            fare_wam::parity::check_parity_with(&fixture("lingbot-va-tiny-patch1"), backend)
                .unwrap();
        assert_eq!(report.tensors.len(), 8, "2 passes + 3 chunks x 2");
        assert!(
            report.passed(),
            "{backend:?}: worst relative error {:.3e}",
            report.worst_rel()
        );
    }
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

/// bf16 weights on the kernels backend (f32 arithmetic over exactly widened bf16 weights): each
/// tensor within 1.5x PyTorch's own bf16 error (the fixture's `bf16_yardstick.json`).
#[test]
fn lingbot_va_tiny_in_bf16_is_within_the_yardstick() {
    check_bf16(&fixture("lingbot-va-tiny"), Backend::Kernels);
}

/// bf16 on candle's ops: the layers multiply in bf16 (the path CUDA takes).
#[test]
fn lingbot_va_tiny_in_bf16_with_generic_ops_is_within_the_yardstick() {
    check_bf16(&fixture("lingbot-va-tiny"), Backend::Candle);
}

/// Runs `dir` in bf16 and checks every tensor against its yardstick bound; also that bf16 is
/// really in use (the error is above f32's, so the weights were rounded).
pub(crate) fn check_bf16(dir: &std::path::Path, backend: Backend) {
    let report = fare_wam::check_parity_as(dir, &Device::Cpu, backend, Dtype::Bf16).unwrap();
    for t in &report.tensors {
        println!(
            "{:<24} max_rel {:.3e} bound {:.3e} ({:.2} of it)",
            t.name,
            t.max_rel,
            t.tolerance,
            t.max_rel / t.tolerance
        );
        assert!(t.tolerance > fare_wam::parity::PARITY_REL_TOLERANCE);
    }
    assert!(report.passed(), "{backend:?}: over the bf16 yardstick");
    assert!(
        report.worst_rel() > 1e-4,
        "{backend:?}: worst {:.3e}, no bf16 rounding seen",
        report.worst_rel()
    );
}
