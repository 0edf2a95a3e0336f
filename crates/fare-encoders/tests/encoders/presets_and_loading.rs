//! Presets (in memory == written to disk and loaded back, deterministic from the seed) and
//! loader errors that name the tensor and its expected shape.

use std::collections::HashMap;
use std::path::PathBuf;

use crate::common::{fixtures_dir, rel_err};
use candle_core::{DType, Device, Tensor};
use fare_encoders::vae::{VaeConfig, WanVae};
use fare_encoders::weights::TensorStore;
use fare_encoders::{
    presets, DecodeSeed, EncoderError, ObservationEncoder, Preset, TextEncoder, Umt5TextEncoder,
    VaeObservationEncoder,
};
use image::RgbImage;

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fare-enc-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn test_frame(layout: &fare_encoders::CameraLayout, shade: u8) -> Vec<RgbImage> {
    layout
        .cameras()
        .iter()
        .map(|c| {
            // Inputs of another size than the target, to exercise resizing.
            RgbImage::from_fn(c.width as u32 + 7, c.height as u32 + 3, |x, y| {
                image::Rgb([(x * 3) as u8 ^ shade, (y * 5) as u8, shade])
            })
        })
        .collect()
}

#[test]
fn tiny_preset_written_to_disk_loads_and_equals_in_memory() {
    let dir = temp_dir("tiny");
    presets::write_checkpoint(Preset::Tiny, 11, &dir).unwrap();
    for f in [
        "vae/config.json",
        "vae/diffusion_pytorch_model.safetensors",
        "text_encoder/config.json",
        "text_encoder/model.safetensors",
        "tokenizer/tokenizer.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let dev = Device::Cpu;
    let mem = presets::observation_encoder(Preset::Tiny, 11, &dev).unwrap();
    let disk = VaeObservationEncoder::new(
        std::sync::Arc::new(WanVae::from_dir(&dir.join("vae"), &dev).unwrap()),
        Preset::Tiny.camera_layout(),
    )
    .unwrap();
    assert_eq!(mem.latent_size(), (6, 4));
    let layout = mem.layout().clone();
    let (mut s1, mut s2) = (mem.new_stream(), disk.new_stream());
    let f0 = vec![test_frame(&layout, 0)];
    let a = mem.encode(&mut s1, &f0).unwrap();
    let b = disk.encode(&mut s2, &f0).unwrap();
    assert_eq!(a.dims(), &[1, 48, 1, 6, 4]);
    assert_eq!(rel_err(&a, &b), 0.0);
    let chunk: Vec<_> = (1..5).map(|i| test_frame(&layout, i * 40)).collect();
    let a2 = mem.encode(&mut s1, &chunk).unwrap();
    assert_eq!(a2.dims(), &[1, 48, 1, 6, 4]);
    assert_eq!(rel_err(&a2, &disk.encode(&mut s2, &chunk).unwrap()), 0.0);
    // Decoding gives the views at their target sizes.
    let video = mem.decode(&a2, DecodeSeed::Context(&a)).unwrap();
    assert_eq!(video.len(), 4);
    let sizes: Vec<_> = video[0].iter().map(|i| i.dimensions()).collect();
    assert_eq!(sizes, vec![(64, 64), (32, 32), (32, 32)]);

    let text_mem = presets::text_encoder(Preset::Tiny, 11, 8, &dev).unwrap();
    let text_disk = Umt5TextEncoder::from_checkpoint(&dir, 8, &dev).unwrap();
    let e1 = text_mem.encode("pick up the red block").unwrap();
    let e2 = text_disk.encode("pick up the red block").unwrap();
    assert_eq!(e1.dims(), &[1, 8, 32]);
    assert_eq!(rel_err(&e1, &e2), 0.0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn presets_are_deterministic_and_seed_dependent() {
    let dev = Device::Cpu;
    let (_, a) = presets::generate_vae(Preset::Tiny, 5, &dev).unwrap();
    let (_, b) = presets::generate_vae(Preset::Tiny, 5, &dev).unwrap();
    let (_, c) = presets::generate_vae(Preset::Tiny, 6, &dev).unwrap();
    let name = "encoder.conv_in.weight";
    assert_eq!(rel_err(&a[name], &b[name]), 0.0);
    assert!(rel_err(&a[name], &c[name]) > 0.1);
    assert_eq!(a.len(), b.len());
}

#[test]
fn small_preset_has_the_robotwin_geometry_and_text_dim_256() {
    let dev = Device::Cpu;
    let enc = presets::observation_encoder(Preset::Small, 0, &dev).unwrap();
    assert_eq!(enc.latent_size(), (24, 20));
    assert_eq!(enc.latent_channels(), 48);
    assert_eq!(enc.frames_per_latent(), 4);
    let text =
        presets::text_encoder(Preset::Small, 0, Preset::Small.default_text_len(), &dev).unwrap();
    assert_eq!((text.text_len(), text.text_dim()), (64, 256));
    let e = text.encode("").unwrap();
    assert_eq!(e.dims(), &[1, 64, 256]);
}

#[test]
fn unknown_preset_is_an_error() {
    assert!(matches!("huge".parse::<Preset>(), Err(EncoderError::UnknownPreset(p)) if p == "huge"));
    assert_eq!("small".parse::<Preset>().unwrap(), Preset::Small);
}

fn fixture_vae_tensors() -> (VaeConfig, HashMap<String, Tensor>) {
    let dir = fixtures_dir().join("vae_tiny");
    let cfg = VaeConfig::from_file(&dir.join("config.json")).unwrap();
    let t = candle_core::safetensors::load(
        dir.join("diffusion_pytorch_model.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    (cfg, t)
}

#[test]
fn missing_tensor_error_names_it_and_its_shape() {
    let (cfg, mut t) = fixture_vae_tensors();
    t.remove("decoder.conv_in.weight");
    let err = WanVae::new(cfg, &TensorStore::from_map(t, &Device::Cpu)).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("decoder.conv_in.weight") && msg.contains("[16, 48, 3, 3, 3]"),
        "{msg}"
    );
    assert!(matches!(err, EncoderError::MissingTensor { .. }));
}

#[test]
fn wrong_shape_error_names_both_shapes() {
    let (cfg, mut t) = fixture_vae_tensors();
    t.insert(
        "encoder.mid_block.attentions.0.proj.bias".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    let err = WanVae::new(cfg, &TensorStore::from_map(t, &Device::Cpu)).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("encoder.mid_block.attentions.0.proj.bias")
            && msg.contains("[3]")
            && msg.contains("[16]"),
        "{msg}"
    );
}

#[test]
fn unsupported_dtype_in_a_file_is_named() {
    let (cfg, mut t) = fixture_vae_tensors();
    let name = "quant_conv.bias";
    t.insert(name.into(), t[name].to_dtype(DType::F64).unwrap());
    let dir = temp_dir("dtype");
    candle_core::safetensors::save(&t, dir.join("diffusion_pytorch_model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), cfg.to_json().to_string()).unwrap();
    let err = WanVae::from_dir(&dir, &Device::Cpu).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, EncoderError::TensorDtype { .. })
            && msg.contains(name)
            && msg.contains("F64"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_config_names_the_field() {
    let (cfg, _) = fixture_vae_tensors();
    let mut v = cfg.to_json();
    v["z_dim"] = serde_json::json!("forty-eight");
    let err = VaeConfig::from_value(&v, "test").unwrap_err();
    assert!(err.to_string().contains("`z_dim`"), "{err}");
    let mut v = cfg.to_json();
    v["latents_std"] = serde_json::json!([1.0, 2.0]);
    let err = VaeConfig::from_value(&v, "test").unwrap_err();
    assert!(err.to_string().contains("`latents_std`"), "{err}");
    let mut v = cfg.to_json();
    v["is_residual"] = serde_json::json!(false);
    let err = VaeConfig::from_value(&v, "test").unwrap_err();
    assert!(err.to_string().contains("`is_residual`"), "{err}");
    let bad_t5 = serde_json::json!({"d_model": 32, "feed_forward_proj": "swish"});
    let err = fare_encoders::text::Umt5Config::from_value(&bad_t5, "t5").unwrap_err();
    assert!(err.to_string().contains("`feed_forward_proj`"), "{err}");
}

#[test]
fn sharded_checkpoint_loads() {
    let (cfg, t) = fixture_vae_tensors();
    let dir = temp_dir("shards");
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    let mut weight_map = serde_json::Map::new();
    for (i, (k, v)) in t.iter().enumerate() {
        let file = if i % 2 == 0 {
            "part-1.safetensors"
        } else {
            "part-2.safetensors"
        };
        if i % 2 == 0 {
            a.insert(k.clone(), v.clone())
        } else {
            b.insert(k.clone(), v.clone())
        };
        weight_map.insert(k.clone(), serde_json::json!(file));
    }
    candle_core::safetensors::save(&a, dir.join("part-1.safetensors")).unwrap();
    candle_core::safetensors::save(&b, dir.join("part-2.safetensors")).unwrap();
    std::fs::write(
        dir.join("diffusion_pytorch_model.safetensors.index.json"),
        serde_json::json!({"metadata": {}, "weight_map": weight_map}).to_string(),
    )
    .unwrap();
    std::fs::write(dir.join("config.json"), cfg.to_json().to_string()).unwrap();
    let sharded = WanVae::from_dir(&dir, &Device::Cpu).unwrap();
    let single = WanVae::from_dir(&fixtures_dir().join("vae_tiny"), &Device::Cpu).unwrap();
    let x = Tensor::rand(-1f32, 1f32, (1, 3, 1, 32, 48), &Device::Cpu).unwrap();
    let ya = sharded.encode(&mut sharded.new_encode_state(), &x).unwrap();
    let yb = single.encode(&mut single.new_encode_state(), &x).unwrap();
    assert_eq!(rel_err(&ya, &yb), 0.0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn server_facing_types_are_shareable() {
    fn shareable<T: Send + Sync + ?Sized>() {}
    shareable::<dyn ObservationEncoder>();
    shareable::<dyn TextEncoder>();
    shareable::<fare_encoders::ObsStreamState>();
    shareable::<VaeObservationEncoder>();
    shareable::<fare_encoders::CachedTextEncoder<Umt5TextEncoder>>();
    shareable::<fare_encoders::PrecomputedTextEncoder>();
    let enc: std::sync::Arc<dyn ObservationEncoder> =
        std::sync::Arc::new(presets::observation_encoder(Preset::Tiny, 1, &Device::Cpu).unwrap());
    assert_eq!(enc.latent_size(), (6, 4));
}

#[test]
fn f16_weights_load_and_compute_in_f32() {
    let (cfg, t) = fixture_vae_tensors();
    let t16: HashMap<String, Tensor> = t
        .iter()
        .map(|(k, v)| (k.clone(), v.to_dtype(DType::F16).unwrap()))
        .collect();
    let dir = temp_dir("f16");
    candle_core::safetensors::save(&t16, dir.join("diffusion_pytorch_model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), cfg.to_json().to_string()).unwrap();
    let vae = WanVae::from_dir(&dir, &Device::Cpu).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let cases = crate::common::load_cases("vae_cases.safetensors");
    let mut st = vae.new_encode_state();
    let out = vae
        .encode(&mut st, &cases["clip"].narrow(2, 0, 1).unwrap())
        .unwrap();
    assert_eq!(out.dtype(), DType::F32);
    // bf16 weights re-rounded to f16 differ slightly from the reference weights.
    let e = rel_err(&out, &cases["encode_whole"].narrow(2, 0, 1).unwrap());
    assert!(e < 2e-2, "rel err {e}");
}
