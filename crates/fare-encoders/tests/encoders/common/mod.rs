//! Shared helpers of the integration tests: fixture paths and error metrics.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};

/// The crate's committed fixtures (`tests/fixtures`), produced by the generator scripts there.
pub fn fixtures_dir() -> PathBuf {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures"));
    assert!(
        dir.is_dir(),
        "fixture folder {} is missing (it is committed with the crate)",
        dir.display()
    );
    dir
}

/// Loads a safetensors file of the fixture folder.
pub fn load_cases(name: &str) -> HashMap<String, Tensor> {
    let path = fixtures_dir().join(name);
    candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("cannot load {}: {e}", path.display()))
}

/// `max |t|` over every element.
fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// `max |a - b| / max |b|`.
pub fn rel_err(ours: &Tensor, reference: &Tensor) -> f32 {
    assert_eq!(ours.dims(), reference.dims(), "shape mismatch");
    let diff = max_abs(&(ours - reference).unwrap());
    diff / max_abs(reference).max(f32::MIN_POSITIVE)
}

/// Parity threshold of the encoders against the reference outputs.
pub const REL_TOL: f32 = 1e-4;
