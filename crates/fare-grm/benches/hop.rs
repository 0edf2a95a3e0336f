//! Time per hop (batch 2) of the default-config model with random weights, on images at
//! the model's sizes and on larger ones that are resized first. `cargo bench -p fare-grm`;
//! `RAYON_NUM_THREADS=1` pins candle to one core.

use std::time::Instant;

use fare_grm::{GrmConfig, GrmModel};
use image::{Rgb, RgbImage};

fn random_model() -> GrmModel {
    let cfg = GrmConfig::default();
    let tensors = fare_grm::model::random_tensors(&cfg, 0x9e37_79b9_7f4a_7c15);
    GrmModel::from_tensors(cfg, tensors).expect("model")
}

fn views(front: (u32, u32), wrist: (u32, u32), c: u8) -> [RgbImage; 3] {
    let img = |(w, h): (u32, u32), k: u8| {
        RgbImage::from_fn(w, h, |x, y| {
            Rgb([c.wrapping_add(k), (x % 256) as u8, (y % 256) as u8])
        })
    };
    [img(front, 0), img(wrist, 50), img(wrist, 100)]
}

fn main() {
    let model = random_model();
    for (label, front, wrist) in [
        ("model-sized (64x64, 32x32)", (64, 64), (32, 32)),
        ("resized (300x240, 160x128)", (300, 240), (160, 128)),
    ] {
        let start = views(front, wrist, 0)[0].clone();
        let (before, after) = (views(front, wrist, 40), views(front, wrist, 200));
        for _ in 0..20 {
            model.hop(&start, &before, &after).expect("hop");
        }
        let n = 300;
        let t = Instant::now();
        for _ in 0..n {
            std::hint::black_box(model.hop(&start, &before, &after).expect("hop"));
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / f64::from(n);
        println!("hop (batch 2), {label}: {ms:.3} ms");
    }
}
