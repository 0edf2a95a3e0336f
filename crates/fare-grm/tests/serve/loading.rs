//! The loader's errors name the file and the field or tensor at fault.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use fare_grm::{GrmConfig, GrmError, GrmModel};
use serde_json::{json, Value};

use crate::support::{model_folder, random_tensors, write_folder};

fn default_config() -> Value {
    serde_json::to_value(GrmConfig::default()).unwrap()
}

/// The error of loading a folder of `config` and the default config's random tensors
/// edited by `edit`.
fn load_error(config: Value, edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> String {
    let dir = tempfile::tempdir().unwrap();
    let mut tensors = random_tensors(&GrmConfig::default(), 9);
    edit(&mut tensors);
    write_folder(dir.path(), &config, &tensors);
    let e = GrmModel::load(dir.path()).unwrap_err();
    e.to_string()
}

#[test]
fn a_good_folder_loads() {
    let dir = model_folder(1);
    let m = GrmModel::load(dir.path()).unwrap();
    assert_eq!(m.config(), &GrmConfig::default());
    assert!(m.source().ends_with("model.safetensors"));
    // Unknown config keys (a trainer's metadata) are ignored.
    let mut cfg = default_config();
    cfg["trained_on"] = json!("fare-sim pick-and-place");
    write_folder(dir.path(), &cfg, &random_tensors(&GrmConfig::default(), 1));
    GrmModel::load(dir.path()).unwrap();
}

#[test]
fn missing_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let e = GrmModel::load(dir.path()).unwrap_err();
    assert!(matches!(e, GrmError::Read { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.starts_with("cannot read ") && msg.contains("config.json"),
        "{msg}"
    );

    std::fs::write(dir.path().join("config.json"), default_config().to_string()).unwrap();
    let msg = GrmModel::load(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("model.safetensors"), "{msg}");

    std::fs::write(dir.path().join("model.safetensors"), b"not safetensors").unwrap();
    let msg = GrmModel::load(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("model.safetensors: not a readable safetensors file"),
        "{msg}"
    );
}

#[test]
fn config_errors_name_the_field() {
    let mut bad_format = default_config();
    bad_format["format"] = json!("grm-2.0");
    let msg = load_error(bad_format, |_| {});
    assert!(
        msg.contains("config.json: format: expected \"fare-grm-sim\", found \"grm-2.0\""),
        "{msg}"
    );

    let mut bad_version = default_config();
    bad_version["version"] = json!(2);
    let msg = load_error(bad_version, |_| {});
    assert!(
        msg.contains("config.json: version: expected 1, found 2"),
        "{msg}"
    );

    let mut indivisible = default_config();
    indivisible["wrist"] = json!([32, 36]);
    let msg = load_error(indivisible, |_| {});
    assert!(
        msg.contains("config.json: wrist[1]: width 36 is not divisible by 2^3 = 8"),
        "{msg}"
    );

    let mut zero = default_config();
    zero["hidden"] = json!(0);
    let msg = load_error(zero, |_| {});
    assert!(msg.contains("config.json: hidden: 0"), "{msg}");

    let mut wrong_type = default_config();
    wrong_type["widths_top"] = json!([16, "wide"]);
    let msg = load_error(wrong_type, |_| {});
    assert!(
        msg.contains("config.json: widths_top[1]: invalid type"),
        "{msg}"
    );

    let mut missing = default_config();
    missing.as_object_mut().unwrap().remove("hidden");
    let msg = load_error(missing, |_| {});
    assert!(
        msg.contains("config.json") && msg.contains("`hidden`"),
        "{msg}"
    );
}

#[test]
fn tensor_errors_name_the_tensor() {
    let msg = load_error(default_config(), |t| {
        t.remove("wrist.conv1.bias");
    });
    assert!(
        msg.contains("model.safetensors: tensor `wrist.conv1.bias`: missing (expected shape [32])"),
        "{msg}"
    );

    let msg = load_error(default_config(), |t| {
        t.insert(
            "head.fc1.weight".into(),
            Tensor::zeros((128, 2000), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    assert!(
        msg.contains("tensor `head.fc1.weight`: expected shape [128, 2048], found [128, 2000]"),
        "{msg}"
    );

    // A config with a top layer fewer than the file: the head's input is larger
    // (64·8·8 + 2·512 = 5120), which is the first mismatch.
    let mut fewer = default_config();
    fewer["widths_top"] = json!([16, 32, 64]);
    let msg = load_error(fewer, |_| {});
    assert!(
        msg.contains("tensor `head.fc1.weight`: expected shape [128, 5120], found [128, 2048]"),
        "{msg}"
    );
    // Tensors the config has no place for are named.
    let mut cfg = GrmConfig::default();
    cfg.widths_top.pop();
    let dir = tempfile::tempdir().unwrap();
    let mut tensors = random_tensors(&cfg, 2);
    tensors.insert(
        "top.conv3.weight".into(),
        Tensor::zeros((64, 64, 3, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    write_folder(dir.path(), &serde_json::to_value(&cfg).unwrap(), &tensors);
    let msg = GrmModel::load(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("tensor `top.conv3.weight`: unexpected"),
        "{msg}"
    );
}

/// The committed model (`models/grm-sim` of the workspace, or `FARE_GRM_MODEL`): the
/// forward pass here reproduces the PyTorch trainer's own outputs on the held-out frames of
/// its `reference_outputs.safetensors` (real and imagined ones).
#[test]
fn a_trained_model_matches_its_reference_outputs() {
    let dir = std::env::var_os("FARE_GRM_MODEL")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/grm-sim")
        });
    assert!(
        dir.join(REFERENCE_OUTPUTS).exists(),
        "no {}",
        dir.join(REFERENCE_OUTPUTS).display()
    );
    check_reference_outputs(&dir);
}

/// The check above on a folder whose reference outputs are written here, in the
/// trainer's layout, from this model.
#[test]
fn the_reference_output_check_reads_the_trainer_layout() {
    let dir = model_folder(4);
    let model = GrmModel::load(dir.path()).unwrap();
    let n = 3;
    let frames = |h: usize, w: usize, salt: usize| -> Tensor {
        let v: Vec<u8> = (0..n * h * w * 3)
            .map(|i| ((i * 31 + salt * 97) % 251) as u8)
            .collect();
        Tensor::from_vec(v, (n, h, w, 3), &Device::Cpu).unwrap()
    };
    let tensors: HashMap<String, Tensor> = [
        ("reference_top", frames(64, 64, 1)),
        ("top", frames(64, 64, 2)),
        ("left", frames(32, 32, 3)),
        ("right", frames(32, 32, 4)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect();
    let (starts, views) = reference_inputs(&tensors);
    let items: Vec<_> = starts.iter().zip(&views).collect();
    let phi = model.phi_batch(&items).unwrap();
    let mut tensors = tensors;
    tensors.insert(
        "phi".into(),
        Tensor::from_vec(phi, n, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&tensors, dir.path().join(REFERENCE_OUTPUTS)).unwrap();
    check_reference_outputs(dir.path());
}

/// What the trainer writes next to the checkpoint: a few frames as uint8 NHWC
/// (`reference_top`, `top`, `left`, `right`) and its Φ̂ of each (`phi`).
const REFERENCE_OUTPUTS: &str = "reference_outputs.safetensors";

fn reference_inputs(
    t: &HashMap<String, Tensor>,
) -> (Vec<image::RgbImage>, Vec<[image::RgbImage; 3]>) {
    let images = |name: &str| -> Vec<image::RgbImage> {
        let x = t[name].to_dtype(DType::U8).unwrap();
        let (n, h, w, c) = x.dims4().unwrap();
        assert_eq!(c, 3, "{name}");
        let raw: Vec<u8> = x.flatten_all().unwrap().to_vec1().unwrap();
        raw.chunks_exact(h * w * 3)
            .take(n)
            .map(|p| image::RgbImage::from_raw(w as u32, h as u32, p.to_vec()).unwrap())
            .collect()
    };
    let starts = images("reference_top");
    let (tops, lefts, rights) = (images("top"), images("left"), images("right"));
    let views = (0..starts.len())
        .map(|i| [tops[i].clone(), lefts[i].clone(), rights[i].clone()])
        .collect();
    (starts, views)
}

fn check_reference_outputs(dir: &std::path::Path) {
    let model = GrmModel::load(dir).unwrap();
    let t = candle_core::safetensors::load(dir.join(REFERENCE_OUTPUTS), &Device::Cpu).unwrap();
    let expected: Vec<f32> = t["phi"]
        .to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let (starts, views) = reference_inputs(&t);
    assert_eq!(starts.len(), expected.len());
    let items: Vec<_> = starts.iter().zip(&views).collect();
    let got = model.phi_batch(&items).unwrap();
    for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
        assert!(
            (g - e).abs() < 1e-4,
            "frame {i}: {g} here, {e} in the trainer"
        );
    }
}
