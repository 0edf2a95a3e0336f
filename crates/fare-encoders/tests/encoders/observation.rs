//! The observation encoder: RoboTwin T-shape layout, resizing, streaming, typed input errors.
//! Reference values come from `tests/fixtures/gen_vae.py` (LingBot-VA's observation encoding
//! rewritten over diffusers' VAE).

use std::sync::Arc;

use crate::common::{fixtures_dir, load_cases, rel_err, REL_TOL};
use candle_core::{Device, Tensor};
use fare_encoders::observation::resize_bilinear;
use fare_encoders::vae::WanVae;
use fare_encoders::{
    CameraLayout, DecodeSeed, EncoderError, ObservationEncoder, VaeObservationEncoder,
};
use image::RgbImage;

const CAMS: [&str; 3] = ["cam_high", "cam_left_wrist", "cam_right_wrist"];

fn encoder() -> VaeObservationEncoder {
    let vae = WanVae::from_dir(&fixtures_dir().join("vae_tiny"), &Device::Cpu).unwrap();
    let layout = CameraLayout::RobotwinTShape {
        cameras: CAMS.map(String::from),
        height: 32,
        width: 32,
    };
    VaeObservationEncoder::new(Arc::new(vae), layout).unwrap()
}

fn image_of(t: &Tensor) -> RgbImage {
    let (h, w, _) = t.dims3().unwrap();
    let data: Vec<u8> = t.flatten_all().unwrap().to_vec1().unwrap();
    RgbImage::from_raw(w as u32, h as u32, data).unwrap()
}

fn frames(
    cases: &std::collections::HashMap<String, Tensor>,
    range: std::ops::Range<usize>,
) -> Vec<Vec<RgbImage>> {
    range
        .map(|i| {
            CAMS.iter()
                .map(|c| image_of(&cases[&format!("obs.frame{i}.{c}")]))
                .collect()
        })
        .collect()
}

#[test]
fn resize_matches_torch_interpolate() {
    let cases = load_cases("vae_cases.safetensors");
    let img = image_of(&cases["resize.in"]);
    for (key, h, w) in [("resize.out_32x32", 32, 32), ("resize.out_32x16", 32, 16)] {
        let ours = Tensor::from_vec(resize_bilinear(&img, h, w), (3, h, w), &Device::Cpu).unwrap();
        let e = rel_err(&ours, &cases[key]);
        assert!(e <= 1e-6, "{key}: rel err {e}");
    }
}

#[test]
fn robotwin_layout_geometry() {
    let l = CameraLayout::robotwin();
    assert_eq!(l.canvas_size(), (384, 320));
    let cams = l.cameras();
    assert_eq!((cams[0].height, cams[0].width), (256, 320));
    assert_eq!((cams[1].height, cams[1].width), (128, 160));
    assert_eq!((cams[2].height, cams[2].width), (128, 160));
}

#[test]
fn tshape_stream_matches_reference_and_decodes() {
    let enc = encoder();
    let cases = load_cases("vae_cases.safetensors");
    assert_eq!(enc.latent_size(), (3, 2));
    let mut st = enc.new_stream();
    let first = enc.encode(&mut st, &frames(&cases, 0..1)).unwrap();
    let e = rel_err(&first, &cases["obs.first"]);
    assert!(e <= REL_TOL, "first: rel err {e}");
    // A snapshot at the chunk boundary, taken before the chunk is encoded.
    let snapshot = st.clone();
    let chunk = enc.encode(&mut st, &frames(&cases, 1..5)).unwrap();
    let e = rel_err(&chunk, &cases["obs.chunk"]);
    assert!(e <= REL_TOL, "chunk: rel err {e}");
    assert_eq!(st.frames_seen(), 5);
    // Rolling back to the snapshot and encoding again gives the same latents.
    let mut rolled = snapshot;
    let again = enc.encode(&mut rolled, &frames(&cases, 1..5)).unwrap();
    assert_eq!(rel_err(&again, &chunk), 0.0);

    // Decoding the canvas with a fresh stream: 1 + 4 frames, each view cropped from the canvas.
    let lat = Tensor::cat(&[&first, &chunk], 2).unwrap();
    let video = enc.decode(&lat, DecodeSeed::Fresh).unwrap();
    assert_eq!(video.len(), 5);
    let reference = &cases["obs.decode"]; // [1, 3, 5, 48, 32]
    let rects = enc.layout().canvas_rects();
    let mut max_diff = 0i32;
    for (f, views) in video.iter().enumerate() {
        assert_eq!(views.len(), 3);
        let frame: Vec<f32> = reference
            .narrow(2, f, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (img, &(top, left, h, w)) in views.iter().zip(&rects) {
            assert_eq!(img.dimensions(), (w as u32, h as u32));
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        let r = frame[c * 48 * 32 + (top + y) * 32 + left + x];
                        let r = ((r + 1.0) / 2.0 * 255.0).round() as i32;
                        let o = img.get_pixel(x as u32, y as u32)[c] as i32;
                        max_diff = max_diff.max((r - o).abs());
                    }
                }
            }
        }
    }
    assert!(max_diff <= 1, "decoded pixels differ by {max_diff} levels");

    // Seeding with context decodes only the given latents, as a continuation.
    let cont = enc.decode(&chunk, DecodeSeed::Context(&first)).unwrap();
    assert_eq!(cont.len(), 4);
    assert_eq!(cont[3][0].as_raw(), video[4][0].as_raw());
}

#[test]
fn bad_inputs_are_typed_errors_and_leave_state_alone() {
    let enc = encoder();
    let cases = load_cases("vae_cases.safetensors");
    let mut st = enc.new_stream();
    // Two frames on a fresh stream.
    let err = enc.encode(&mut st, &frames(&cases, 0..2)).unwrap_err();
    assert!(matches!(err, EncoderError::FrameCount(_)), "{err}");
    // A missing view names the cameras.
    let mut f = frames(&cases, 0..1);
    f[0].pop();
    let err = enc.encode(&mut st, &f).unwrap_err();
    assert!(err.to_string().contains("cam_right_wrist"), "{err}");
    assert!(matches!(
        err,
        EncoderError::CameraCount {
            expected: 3,
            actual: 2,
            ..
        }
    ));
    // An empty image names its camera.
    let mut f = frames(&cases, 0..1);
    f[0][1] = RgbImage::new(0, 0);
    let err = enc.encode(&mut st, &f).unwrap_err();
    assert!(
        matches!(&err, EncoderError::CameraSize { camera, .. } if camera == "cam_left_wrist"),
        "{err}"
    );
    assert_eq!(st.frames_seen(), 0);
    // The state is still fresh: the first observation still encodes to the reference.
    let first = enc.encode(&mut st, &frames(&cases, 0..1)).unwrap();
    assert!(rel_err(&first, &cases["obs.first"]) <= REL_TOL);
    // Three frames after the first is not a whole latent frame.
    let err = enc.encode(&mut st, &frames(&cases, 1..4)).unwrap_err();
    assert!(matches!(err, EncoderError::FrameCount(_)));
    let chunk = enc.encode(&mut st, &frames(&cases, 1..5)).unwrap();
    assert!(rel_err(&chunk, &cases["obs.chunk"]) <= REL_TOL);
    // Latents of the wrong canvas are rejected by decode.
    let bad = Tensor::zeros((1, 48, 1, 2, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(
        enc.decode(&bad, DecodeSeed::Fresh),
        Err(EncoderError::LatentShape { .. })
    ));
}

#[test]
fn layout_validation() {
    let bad = CameraLayout::SideBySide {
        cameras: vec!["a".into(), "b".into()],
        height: 30,
        width: 32,
    };
    assert!(matches!(bad.validate(16), Err(EncoderError::Layout(m)) if m.contains("`a`")));
    let dup = CameraLayout::SideBySide {
        cameras: vec!["a".into(), "a".into()],
        height: 32,
        width: 32,
    };
    assert!(dup.validate(16).is_err());
    let ok = CameraLayout::SideBySide {
        cameras: vec!["a".into(), "b".into()],
        height: 32,
        width: 48,
    };
    assert_eq!(ok.canvas_size(), (32, 96));
    assert!(ok.validate(16).is_ok());
}
