//! Timings for the closing note (a benchmark, not a test):
//! `cargo run -p fare-encoders --example bench_encoders [-- REPEATS]`
//! (the dev profile already builds this crate and its dependencies at opt-level 3).
//! Prints medians of REPEATS runs (default 5) and FLOP-count estimates for the real sizes.

use std::time::Instant;

use candle_core::{Device, Tensor};
use fare_encoders::vae::VaeConfig;
use fare_encoders::{presets, DecodeSeed, ObservationEncoder, Preset, TextEncoder};
use image::RgbImage;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// CPU time of the whole process (all threads) in ms, from /proc/self/stat (Linux; 0 elsewhere).
/// Less sensitive than wall time to other processes competing for the two cores.
fn cpu_ms() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|u| u.parse().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    ticks * 10.0 // USER_HZ = 100
}

/// Median wall time (ms) of `reps` runs after a warm-up; also prints the mean CPU time per run.
fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> f64 {
    let _ = f(); // warm-up
    let c0 = cpu_ms();
    let wall = median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                let _ = f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    println!(
        "    (wall median {wall:.1} ms, CPU {:.1} ms per run over all threads)",
        (cpu_ms() - c0) / reps as f64
    );
    wall
}

/// Multiply-accumulates of the VAE encoder for `t` frames of `h`x`w` pixels after the first
/// frame of a stream (every causal conv counted at its real temporal taps), by walking the
/// same structure as `WanEncoder`.
fn encoder_macs(cfg: &VaeConfig, t: usize, h: usize, w: usize) -> f64 {
    let p = cfg.patch_size;
    let (mut t, mut hh, mut ww) = (t as f64, (h / p) as f64, (w / p) as f64);
    let conv3 = |i: usize, o: usize, t: f64, hh: f64, ww: f64| t * hh * ww * (27 * i * o) as f64;
    let mut macs = conv3(cfg.in_channels, cfg.base_dim, t, hh, ww);
    let mut dims = vec![cfg.base_dim];
    dims.extend(cfg.dim_mult.iter().map(|m| cfg.base_dim * m));
    let levels = cfg.dim_mult.len();
    for i in 0..levels {
        let mut c = dims[i];
        for _ in 0..cfg.num_res_blocks {
            macs += conv3(c, dims[i + 1], t, hh, ww) + conv3(dims[i + 1], dims[i + 1], t, hh, ww);
            if c != dims[i + 1] {
                macs += t * hh * ww * (c * dims[i + 1]) as f64;
            }
            c = dims[i + 1];
        }
        if i != levels - 1 {
            hh /= 2.0;
            ww /= 2.0;
            macs += t * hh * ww * (9 * c * c) as f64;
            if cfg.temperal_downsample[i] {
                t /= 2.0;
                macs += t * hh * ww * (3 * c * c) as f64;
            }
        }
    }
    let top = dims[levels];
    let n = hh * ww;
    macs += 2.0 * 2.0 * conv3(top, top, t, hh, ww); // mid resnets
    macs += t * (n * (4 * top * top) as f64 + 2.0 * n * n * top as f64); // attention
    macs += conv3(top, 2 * cfg.z_dim, t, hh, ww);
    macs
}

/// Multiply-accumulates of the decoder for one non-first latent frame of `h`x`w` latents.
fn decoder_macs(cfg: &VaeConfig, h: usize, w: usize) -> f64 {
    let base = cfg.decoder_base_dim;
    let levels = cfg.dim_mult.len();
    let mut dims = vec![base * cfg.dim_mult[levels - 1]];
    dims.extend(cfg.dim_mult.iter().rev().map(|m| base * m));
    let t_up: Vec<bool> = cfg.temperal_downsample.iter().rev().copied().collect();
    let (mut t, mut hh, mut ww) = (1.0f64, h as f64, w as f64);
    let conv3 = |i: usize, o: usize, t: f64, hh: f64, ww: f64| t * hh * ww * (27 * i * o) as f64;
    let mut macs = conv3(cfg.z_dim, dims[0], t, hh, ww);
    let n = hh * ww;
    macs += 4.0 * conv3(dims[0], dims[0], t, hh, ww)
        + t * (n * (4 * dims[0] * dims[0]) as f64 + 2.0 * n * n * dims[0] as f64);
    for i in 0..levels {
        let mut c = dims[i];
        for _ in 0..=cfg.num_res_blocks {
            macs += conv3(c, dims[i + 1], t, hh, ww) + conv3(dims[i + 1], dims[i + 1], t, hh, ww);
            if c != dims[i + 1] {
                macs += t * hh * ww * (c * dims[i + 1]) as f64;
            }
            c = dims[i + 1];
        }
        if i != levels - 1 {
            if t_up[i] {
                macs += t * hh * ww * (3 * c * 2 * c) as f64;
                t *= 2.0;
            }
            hh *= 2.0;
            ww *= 2.0;
            macs += t * hh * ww * (9 * c * c) as f64;
        }
    }
    macs + conv3(dims[levels], cfg.out_channels, t, hh, ww)
}

fn frame(layout: &fare_encoders::CameraLayout, k: u32) -> Vec<RgbImage> {
    layout
        .cameras()
        .iter()
        .map(|c| {
            RgbImage::from_fn(c.width as u32, c.height as u32, |x, y| {
                image::Rgb([(x + k) as u8, (y * 2) as u8, (x ^ y) as u8])
            })
        })
        .collect()
}

fn main() -> anyhow::Result<()> {
    let reps: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(5);
    let dev = Device::Cpu;
    println!(
        "threads: rayon {}, repeats {reps} (medians, ms; noisy shared machine)",
        rayon_threads()
    );

    let enc = presets::observation_encoder(Preset::Small, 0, &dev)?;
    let layout = enc.layout().clone();
    let first = vec![frame(&layout, 0)];
    let chunk: Vec<_> = (1..9).map(|k| frame(&layout, k)).collect();
    let ms_first = time(reps, || {
        let mut s = enc.new_stream();
        enc.encode(&mut s, &first).unwrap()
    });
    let mut s0 = enc.new_stream();
    let lat0 = enc.encode(&mut s0, &first)?;
    let ms_chunk = time(reps, || {
        let mut s = s0.clone();
        enc.encode(&mut s, &chunk).unwrap()
    });
    let lat = enc.encode(&mut s0.clone(), &chunk)?;
    // Set FARE_BENCH_SKIP_TAPS to skip the (slow) comparison with candle's conv2d path.
    if std::env::var_os("FARE_BENCH_SKIP_TAPS").is_none() {
        fare_encoders::vae::set_conv_impl(fare_encoders::vae::ConvImpl::Conv2dTaps);
        let ms_chunk_taps = time(1, || {
            let mut s = s0.clone();
            enc.encode(&mut s, &chunk).unwrap()
        });
        fare_encoders::vae::set_conv_impl(fare_encoders::vae::ConvImpl::Direct);
        println!(
            "small encode chunk with candle conv2d summed over taps (1 run): {ms_chunk_taps:.1} ms"
        );
    }
    println!("small encode: first observation {ms_first:.1} ms; chunk of 8 keyframes (2 latent frames) {ms_chunk:.1} ms");
    let ms_dec_fresh = time(reps, || enc.decode(&lat, DecodeSeed::Fresh).unwrap());
    let ms_dec_ctx = time(reps, || {
        enc.decode(&lat, DecodeSeed::Context(&lat0)).unwrap()
    });
    println!("small decode of a chunk's 2 imagined latent frames: fresh {ms_dec_fresh:.1} ms, with 1 context frame {ms_dec_ctx:.1} ms");
    let per_latent = time(reps, || {
        enc.decode(
            &lat.narrow(2, 1, 1).unwrap(),
            DecodeSeed::Context(&lat.narrow(2, 0, 1).unwrap()),
        )
        .unwrap()
    });
    println!("small decode, 1 context + 1 latent frame: {per_latent:.1} ms");

    let text = presets::text_encoder(Preset::Tiny, 0, 8, &dev)?;
    let ms_text = time(reps.max(20), || {
        text.encode("pick up the red block and place it on the blue plate")
            .unwrap()
    });
    let small_text = presets::text_encoder(Preset::Small, 0, 64, &dev)?;
    let ms_text_small = time(reps.max(10), || {
        small_text
            .encode("pick up the red block and place it on the blue plate")
            .unwrap()
    });
    println!("umT5 per instruction (uncached): tiny {ms_text:.2} ms, small {ms_text_small:.2} ms");

    // FLOP estimates (2 FLOP per MAC).
    let real: VaeConfig = VaeConfig {
        base_dim: 160,
        decoder_base_dim: 256,
        num_res_blocks: 2,
        ..Preset::Small.vae_config()
    };
    let small = Preset::Small.vae_config();
    let chunk_flops = |c: &VaeConfig| {
        2.0 * 4.0 * (encoder_macs(c, 2, 256, 320) + encoder_macs(c, 2, 128, 160) * 2.0)
    };
    let dec_flops = |c: &VaeConfig| 2.0 * 2.0 * decoder_macs(c, 24, 20);
    let (s_enc, r_enc) = (chunk_flops(&small), chunk_flops(&real));
    let (s_dec, r_dec) = (dec_flops(&small), dec_flops(&real));
    println!(
        "encode chunk (8 frames, 3 views): small {:.2} GFLOP, real {:.0} GFLOP (x{:.0})",
        s_enc / 1e9,
        r_enc / 1e9,
        r_enc / s_enc
    );
    println!(
        "decode 2 latent frames (canvas): small {:.2} GFLOP, real {:.0} GFLOP (x{:.0})",
        s_dec / 1e9,
        r_dec / 1e9,
        r_dec / s_dec
    );
    let gflops_enc = s_enc / 1e9 / (ms_chunk / 1e3);
    let gflops_dec = s_dec / 1e9 / (ms_dec_fresh / 1e3);
    println!("achieved: encode {gflops_enc:.1} GFLOP/s, decode {gflops_dec:.1} GFLOP/s");
    println!(
        "real-size estimate at these rates: encode chunk {:.1} s, decode 2 latent frames {:.1} s",
        r_enc / 1e9 / gflops_enc,
        r_dec / 1e9 / gflops_dec
    );
    // umT5-XXL: 24 layers, d 4096, ff 10240 (gated), 64 heads x 64; per token ~ 2*(4*d*d + 3*d*ff) MAC-FLOPs.
    let (d, ff, layers) = (4096.0f64, 10240.0f64, 24.0f64);
    let per_tok = 2.0 * layers * (4.0 * d * d + 3.0 * d * ff);
    println!("umT5-XXL: {:.1} GFLOP per token, {:.0} GFLOP for a 20-token instruction (once per instruction, cached)", per_tok / 1e9, 20.0 * per_tok / 1e9);
    let _ = Tensor::zeros(1, candle_core::DType::F32, &dev)?;
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
