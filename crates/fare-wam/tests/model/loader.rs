//! Checkpoint loading: the preset writer's folder loads back, sharded and bf16 checkpoints
//! load, and every broken checkpoint gives an error that names what is wrong.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use fare_wam::preset::{preset_tensors, write_preset_checkpoint, WEIGHTS_FILE};
use fare_wam::{Backend, Dtype, Modality, Preset, RunConfig, WorldActionModel};

fn write_tiny(dir: &Path) {
    write_preset_checkpoint(Preset::Tiny, 5, dir).unwrap();
}

fn load_err(dir: &Path) -> String {
    WorldActionModel::load(dir, Preset::Tiny.run_config(), &Device::Cpu)
        .unwrap_err()
        .to_string()
}

fn rewrite(dir: &Path, edit: impl FnOnce(&mut HashMap<String, Tensor>)) {
    let mut t = preset_tensors(Preset::Tiny, 5).unwrap();
    edit(&mut t);
    candle_core::safetensors::save(&t, dir.join("transformer").join(WEIGHTS_FILE)).unwrap();
}

/// One forward pass's output, to compare checkpoints by what they compute.
fn probe(model: &WorldActionModel) -> Vec<f32> {
    let dev = Device::Cpu;
    let td = model.config().text_dim;
    let text = Tensor::ones((1, 4, td), DType::F32, &dev).unwrap();
    let text = model
        .prepare_text(&text, Some(&text.zeros_like().unwrap()))
        .unwrap();
    let run = model.run_config();
    let x = Tensor::ones((1, 48, 2, run.lat_h, run.lat_w), DType::F32, &dev).unwrap();
    let out = model
        .forward(&mut model.new_cache(), &text, Modality::Video, &x, 500.0, 0)
        .unwrap();
    out.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn written_checkpoint_loads_and_matches_the_in_memory_preset() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    assert!(tmp.path().join("transformer/config.json").is_file());
    let loaded =
        WorldActionModel::load(tmp.path(), Preset::Tiny.run_config(), &Device::Cpu).unwrap();
    let memory = WorldActionModel::from_preset(Preset::Tiny, 5, &Device::Cpu).unwrap();
    assert_eq!(probe(&loaded), probe(&memory));
    assert_eq!(
        loaded.transformer().parameter_count(),
        memory.transformer().parameter_count()
    );
}

#[test]
fn sharded_and_bf16_checkpoints_load() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    let reference = probe(
        &WorldActionModel::load(tmp.path(), Preset::Tiny.run_config(), &Device::Cpu).unwrap(),
    );

    // two shards and an index, no single file
    let tdir = tmp.path().join("transformer");
    std::fs::remove_file(tdir.join(WEIGHTS_FILE)).unwrap();
    let all = preset_tensors(Preset::Tiny, 5).unwrap();
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    let mut map = serde_json::Map::new();
    for (name, t) in all {
        let shard = if name.starts_with("blocks.1") {
            "b.safetensors"
        } else {
            "a.safetensors"
        };
        map.insert(name.clone(), serde_json::Value::String(shard.into()));
        if shard == "a.safetensors" {
            a.insert(name, t)
        } else {
            b.insert(name, t)
        };
    }
    candle_core::safetensors::save(&a, tdir.join("a.safetensors")).unwrap();
    candle_core::safetensors::save(&b, tdir.join("b.safetensors")).unwrap();
    let index = serde_json::json!({ "metadata": {}, "weight_map": map });
    std::fs::write(
        tdir.join("diffusion_pytorch_model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    let sharded = probe(
        &WorldActionModel::load(tmp.path(), Preset::Tiny.run_config(), &Device::Cpu).unwrap(),
    );
    assert_eq!(sharded, reference);

    // bf16 storage loads (converted to f32), and computes nearly the same function
    std::fs::remove_file(tdir.join("diffusion_pytorch_model.safetensors.index.json")).unwrap();
    std::fs::remove_file(tdir.join("a.safetensors")).unwrap();
    std::fs::remove_file(tdir.join("b.safetensors")).unwrap();
    rewrite(tmp.path(), |t| {
        for v in t.values_mut() {
            *v = v.to_dtype(DType::BF16).unwrap();
        }
    });
    let half = probe(
        &WorldActionModel::load(tmp.path(), Preset::Tiny.run_config(), &Device::Cpu).unwrap(),
    );
    let worst = half
        .iter()
        .zip(&reference)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    let scale = reference.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    assert!(
        worst > 0.0 && worst < 0.05 * scale,
        "bf16 drift {worst} of {scale}"
    );

    // A checkpoint with its linear weights (the 2-d tensors) in bf16 computes what the f32
    // preset computes when it rounds them at load (so the stored bits are used as they are),
    // on both backends, in half the bytes.
    let run = Preset::Tiny.run_config();
    rewrite(tmp.path(), |t| {
        for v in t.values_mut() {
            if v.rank() == 2 {
                *v = v.to_dtype(DType::BF16).unwrap();
            }
        }
    });
    for backend in [Backend::Kernels, Backend::Candle] {
        let stored =
            WorldActionModel::load_as(tmp.path(), run.clone(), &Device::Cpu, backend, Dtype::Bf16)
                .unwrap();
        let rounded = WorldActionModel::new(
            fare_wam::preset::preset_transformer_as(
                Preset::Tiny,
                5,
                &Device::Cpu,
                backend,
                Dtype::Bf16,
            )
            .unwrap(),
            run.clone(),
        )
        .unwrap();
        assert_eq!(stored.transformer().dtype(), Dtype::Bf16);
        assert!(
            probe(&stored) == probe(&rounded),
            "{backend:?}: stored != rounded"
        );
        let f32 =
            WorldActionModel::from_preset_with_backend(Preset::Tiny, 5, &Device::Cpu, backend)
                .unwrap();
        let ratio =
            stored.transformer().weight_bytes() as f64 / f32.transformer().weight_bytes() as f64;
        assert!(ratio < 0.6, "{backend:?}: bf16 / f32 weight bytes {ratio}");
    }
}

#[test]
fn missing_tensor_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    rewrite(tmp.path(), |t| {
        t.remove("blocks.1.attn1.norm_k.weight");
    });
    let e = load_err(tmp.path());
    assert!(
        e.contains("missing tensor `blocks.1.attn1.norm_k.weight`") && e.contains("[48]"),
        "{e}"
    );
}

#[test]
fn wrong_shape_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    rewrite(tmp.path(), |t| {
        t.insert(
            "blocks.0.ffn.net.0.proj.weight".into(),
            Tensor::zeros((97, 48), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = load_err(tmp.path());
    assert!(
        e.contains("blocks.0.ffn.net.0.proj.weight")
            && e.contains("[97, 48]")
            && e.contains("expected [96, 48]"),
        "{e}"
    );
}

#[test]
fn wrong_dtype_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    rewrite(tmp.path(), |t| {
        t.insert(
            "proj_out.bias".into(),
            Tensor::zeros(192, DType::I64, &Device::Cpu).unwrap(),
        );
    });
    let e = load_err(tmp.path());
    assert!(
        e.contains("proj_out.bias") && e.contains("unsupported dtype"),
        "{e}"
    );
}

#[test]
fn malformed_config_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    let path = tmp.path().join("transformer/config.json");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("\"ffn_dim\": 96", "\"ffn_dim\": -3")).unwrap();
    let e = load_err(tmp.path());
    assert!(e.contains("ffn_dim"), "{e}");
    std::fs::write(&path, "{ \"patch_size\": [1, 2, 2] ").unwrap();
    let e = load_err(tmp.path());
    assert!(e.contains("config"), "{e}");
    std::fs::write(&path, text.replace("\"num_layers\": 2,", "")).unwrap();
    let e = load_err(tmp.path());
    assert!(e.contains("num_layers"), "{e}");
}

#[test]
fn run_config_is_checked_against_the_model() {
    let tmp = tempfile::tempdir().unwrap();
    write_tiny(tmp.path());
    let run = RunConfig {
        lat_w: 5,
        ..Preset::Tiny.run_config()
    };
    let e = WorldActionModel::load(tmp.path(), run, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("lat_w"), "{e}");
}
