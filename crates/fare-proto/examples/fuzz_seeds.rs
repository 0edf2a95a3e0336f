//! Writes the binary seed inputs of the fuzz targets `image_decode` and `observation` (see
//! `fuzz/README.md`) into `<dir>/<target>/`:
//! `cargo run -p fare-proto --example fuzz_seeds -- fuzz/seeds`. Valid inputs give libFuzzer
//! a head start into the PNG/JPEG decoders and past the protobuf parser.

use std::io::Cursor;
use std::path::Path;

use fare_proto::v1;
use image::{ImageFormat, RgbImage};
use prost::Message;

fn picture(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 8) as u8, (y * 10) as u8, (x ^ y) as u8])
    })
}

fn encode(img: &RgbImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), format)
        .expect("encode");
    out
}

fn view(w: u32, h: u32, enc: v1::ImageEncoding) -> v1::Image {
    let img = picture(w, h);
    let data = match enc {
        v1::ImageEncoding::Png => encode(&img, ImageFormat::Png),
        v1::ImageEncoding::Jpeg => encode(&img, ImageFormat::Jpeg),
        _ => img.into_raw(),
    };
    v1::Image {
        width: w,
        height: h,
        encoding: enc as i32,
        data,
    }
}

fn keyframe(enc: v1::ImageEncoding, t: f64) -> v1::Keyframe {
    v1::Keyframe {
        views: vec![view(16, 12, enc), view(8, 6, enc)],
        capture_time_s: t,
    }
}

fn write(dir: &Path, name: &str, selector: Option<u8>, body: &[u8]) {
    std::fs::create_dir_all(dir).expect("mkdir");
    let mut data = selector.map(|s| vec![s]).unwrap_or_default();
    data.extend_from_slice(body);
    std::fs::write(dir.join(name), data).expect("write seed");
}

fn main() {
    let root = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "fuzz/seeds".into());
    let root = Path::new(&root);

    let dir = root.join("image_decode");
    let img = picture(32, 24);
    write(&dir, "png", Some(0), &encode(&img, ImageFormat::Png));
    write(&dir, "jpeg", Some(1), &encode(&img, ImageFormat::Jpeg));
    write(&dir, "rgb8", Some(2), img.as_raw());

    let dir = root.join("observation");
    let initial = v1::Observation {
        keyframes: vec![keyframe(v1::ImageEncoding::Png, 0.0)],
        ..Default::default()
    };
    write(&dir, "initial_png", Some(0), &initial.encode_to_vec());
    let chunk = v1::Observation {
        keyframes: vec![
            keyframe(v1::ImageEncoding::Jpeg, 0.1),
            keyframe(v1::ImageEncoding::Rgb8, 0.2),
        ],
        executed_actions: Some(v1::ActionChunk {
            data: (0..8).map(|i| i as f32 * 0.1).collect(),
            steps: 4,
            channels: 2,
        }),
        robot_state: Some(v1::ActionChunk {
            data: (0..8).map(|i| i as f32 * 0.1 + 0.01).collect(),
            steps: 4,
            channels: 2,
        }),
        client_progress: Some(0.25),
        expected_chunk_index: Some(1),
    };
    write(&dir, "chunk_jpeg_rgb8", Some(1), &chunk.encode_to_vec());
    let session = v1::CreateSessionRequest {
        instruction: "stack the blocks".into(),
        seed: 7,
        goal: Some(keyframe(v1::ImageEncoding::Png, 0.0)),
        fare: Some(v1::FareSettings {
            hypotheses: vec![1, 2, 3],
            epsilon_p: Some(0.03),
            n_k: Some(3),
            history_capacity: Some(8),
            ..Default::default()
        }),
        ..Default::default()
    };
    write(&dir, "session_goal", Some(2), &session.encode_to_vec());

    println!("seeds written under {}", root.display());
}
