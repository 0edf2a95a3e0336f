//! A fast separable triangle-filter resampler for RGB8 images, in fixed-point integers.
//!
//! `image::imageops::resize` takes ~3 ms for 320×256 → 300×240 (generic pixel access, f32);
//! this one does the same filter (a triangle whose support widens with the down-scaling
//! factor, like `FilterType::Triangle`) in a fraction of that, which matters because every
//! progress estimate downscales up to seven views.

use image::RgbImage;

/// Fixed-point precision of the filter weights (weights of one output sum to 1 << 14).
const WEIGHT_BITS: u32 = 14;
const WEIGHT_ONE: i32 = 1 << WEIGHT_BITS;
const CHANNELS: usize = 3;

/// The taps of one output coordinate: first source index and integer weights.
struct Taps {
    start: usize,
    weights: Vec<i32>,
}

/// Triangle-filter taps mapping `src` samples onto `dst` samples (pixel centres aligned).
fn taps(src: usize, dst: usize) -> Vec<Taps> {
    let scale = src as f64 / dst as f64;
    // Down-scaling widens the kernel to cover every source pixel (anti-aliasing);
    // up-scaling uses plain linear interpolation.
    let radius = scale.max(1.0);
    (0..dst)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale;
            let lo = ((centre - radius).floor().max(0.0)) as usize;
            let hi = ((centre + radius).ceil() as usize).min(src);
            let raw: Vec<f64> = (lo..hi)
                .map(|i| (1.0 - ((i as f64 + 0.5 - centre) / radius).abs()).max(0.0))
                .collect();
            let sum: f64 = raw.iter().sum();
            if sum <= 0.0 {
                // Cannot happen for src, dst ≥ 1 (the nearest pixel always has weight > 0),
                // but keep a valid single tap rather than divide by zero.
                let nearest = (centre as usize).min(src - 1);
                return Taps {
                    start: nearest,
                    weights: vec![WEIGHT_ONE],
                };
            }
            let mut weights: Vec<i32> = raw
                .iter()
                .map(|w| (w / sum * f64::from(WEIGHT_ONE)).round() as i32)
                .collect();
            // Make the weights sum to exactly one so flat images stay flat.
            let err = WEIGHT_ONE - weights.iter().sum::<i32>();
            if let Some(max) = weights
                .iter_mut()
                .enumerate()
                .max_by_key(|(_, w)| **w)
                .map(|(_, w)| w)
            {
                *max += err;
            }
            // Drop zero-weight ends so the inner loops stay short.
            let first = weights.iter().position(|&w| w != 0).unwrap_or(0);
            let last = weights.iter().rposition(|&w| w != 0).unwrap_or(0);
            Taps {
                start: lo + first,
                weights: weights[first..=last].to_vec(),
            }
        })
        .collect()
}

/// Taps per output pixel of the fixed-width horizontal kernel: enough for down-scaling by
/// up to 1.5× (RoboTwin's 320 → 300 needs 3 or 4), the common case of this crate.
const FIXED_TAPS: usize = 4;

/// The taps re-expressed as exactly [`FIXED_TAPS`] weights from a start that keeps the
/// window inside the row, or `None` when some output needs more taps (or the row is short).
fn fixed_taps(taps: &[Taps], src: usize) -> Option<Vec<(usize, [i32; FIXED_TAPS])>> {
    if src < FIXED_TAPS {
        return None;
    }
    taps.iter()
        .map(|t| {
            if t.weights.len() > FIXED_TAPS {
                return None;
            }
            let start = t.start.min(src - FIXED_TAPS);
            let shift = t.start - start;
            let mut w = [0i32; FIXED_TAPS];
            w[shift..shift + t.weights.len()].copy_from_slice(&t.weights);
            Some((start, w))
        })
        .collect()
}

/// The horizontal pass with a fixed 4-tap window: one bounds check per output pixel and a
/// fully unrolled multiply-accumulate.
fn horizontal_fixed(
    src: &[u8],
    mid: &mut [u8],
    sw: usize,
    dw: usize,
    taps: &[(usize, [i32; FIXED_TAPS])],
) {
    for (row, out) in src
        .chunks_exact(sw * CHANNELS)
        .zip(mid.chunks_exact_mut(dw * CHANNELS))
    {
        for ((start, w), px_out) in taps.iter().zip(out.chunks_exact_mut(CHANNELS)) {
            let window: &[u8; FIXED_TAPS * CHANNELS] = row
                [start * CHANNELS..(start + FIXED_TAPS) * CHANNELS]
                .try_into()
                .unwrap_or_else(|_| unreachable!("window of FIXED_TAPS pixels"));
            let mut acc = [0i32; CHANNELS];
            for k in 0..FIXED_TAPS {
                for c in 0..CHANNELS {
                    acc[c] += w[k] * i32::from(window[k * CHANNELS + c]);
                }
            }
            for c in 0..CHANNELS {
                px_out[c] = round_shift(acc[c]);
            }
        }
    }
}

/// The horizontal pass for any number of taps.
fn horizontal_general(src: &[u8], mid: &mut [u8], sw: usize, dw: usize, taps: &[Taps]) {
    for (row, out) in src
        .chunks_exact(sw * CHANNELS)
        .zip(mid.chunks_exact_mut(dw * CHANNELS))
    {
        for (t, px_out) in taps.iter().zip(out.chunks_exact_mut(CHANNELS)) {
            let mut acc = [0i32; CHANNELS];
            for (k, &w) in t.weights.iter().enumerate() {
                let p = (t.start + k) * CHANNELS;
                for c in 0..CHANNELS {
                    acc[c] += w * i32::from(row[p + c]);
                }
            }
            for c in 0..CHANNELS {
                px_out[c] = round_shift(acc[c]);
            }
        }
    }
}

#[inline]
fn round_shift(acc: i32) -> u8 {
    ((acc + (1 << (WEIGHT_BITS - 1))) >> WEIGHT_BITS).clamp(0, 255) as u8
}

/// Resample `img` to `width`×`height` with a triangle filter. Returns a copy when the size
/// is unchanged. Both target sides must be ≥ 1 (smaller values are raised to 1).
pub fn resize_triangle(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (width, height) = (width.max(1), height.max(1));
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    let (dw, dh) = (width as usize, height as usize);
    if (sw, sh) == (dw, dh) || sw == 0 || sh == 0 {
        return img.clone();
    }
    let src = img.as_raw();
    // Horizontal pass: sh rows of dw pixels.
    let htaps = taps(sw, dw);
    let mut mid = vec![0u8; sh * dw * CHANNELS];
    match fixed_taps(&htaps, sw) {
        Some(fixed) => horizontal_fixed(src, &mut mid, sw, dw, &fixed),
        None => horizontal_general(src, &mut mid, sw, dw, &htaps),
    }
    // Vertical pass: whole rows at a time, which vectorises.
    let vtaps = taps(sh, dh);
    let stride = dw * CHANNELS;
    let mut dst = vec![0u8; dh * stride];
    let mut acc = vec![0i32; stride];
    for (y, t) in vtaps.iter().enumerate() {
        acc.iter_mut().for_each(|a| *a = 0);
        for (k, &w) in t.weights.iter().enumerate() {
            let row = &mid[(t.start + k) * stride..(t.start + k + 1) * stride];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += w * i32::from(v);
            }
        }
        for (d, &a) in dst[y * stride..(y + 1) * stride].iter_mut().zip(&acc) {
            *d = round_shift(a);
        }
    }
    RgbImage::from_raw(width, height, dst)
        .unwrap_or_else(|| unreachable!("buffer sized width*height*3"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::{self, FilterType};
    use image::Rgb;

    #[test]
    fn flat_stays_flat() {
        let img = RgbImage::from_pixel(320, 256, Rgb([17, 130, 250]));
        let out = resize_triangle(&img, 300, 240);
        assert_eq!(out.dimensions(), (300, 240));
        assert!(out.pixels().all(|p| p.0 == [17, 130, 250]));
    }

    #[test]
    fn weights_sum_to_one() {
        for (s, d) in [(320, 300), (256, 240), (7, 3), (3, 7), (100, 1), (1, 5)] {
            for t in taps(s, d) {
                assert_eq!(t.weights.iter().sum::<i32>(), WEIGHT_ONE, "{s}->{d}");
                assert!(t.start + t.weights.len() <= s);
            }
        }
    }

    #[test]
    fn close_to_image_crate_triangle() {
        let img = RgbImage::from_fn(320, 256, |x, y| {
            Rgb([
                (x * 255 / 319) as u8,
                ((x * y) % 256) as u8,
                if (x / 8 + y / 8) % 2 == 0 { 255 } else { 0 },
            ])
        });
        let ours = resize_triangle(&img, 300, 240);
        let theirs = imageops::resize(&img, 300, 240, FilterType::Triangle);
        let mut total = 0u64;
        for (a, b) in ours.as_raw().iter().zip(theirs.as_raw()) {
            total += u64::from(a.abs_diff(*b));
        }
        let mean = total as f64 / ours.as_raw().len() as f64;
        assert!(mean < 1.5, "mean abs diff {mean}");
    }

    #[test]
    fn fixed_and_general_paths_agree() {
        let img = RgbImage::from_fn(320, 7, |x, y| {
            Rgb([(x * 7 + y) as u8, (x * 13) as u8, (y * 40) as u8])
        });
        let htaps = taps(320, 300);
        let fixed = fixed_taps(&htaps, 320).expect("320 -> 300 fits 4 taps");
        let mut a = vec![0u8; 7 * 300 * 3];
        let mut b = a.clone();
        horizontal_fixed(img.as_raw(), &mut a, 320, 300, &fixed);
        horizontal_general(img.as_raw(), &mut b, 320, 300, &htaps);
        assert_eq!(a, b);
        // Strong down-scaling needs more taps and takes the general path.
        assert!(fixed_taps(&taps(320, 100), 320).is_none());
    }

    #[test]
    fn same_size_is_a_copy_and_upscale_works() {
        let img = RgbImage::from_fn(4, 3, |x, y| Rgb([(x * 60) as u8, (y * 80) as u8, 5]));
        assert_eq!(resize_triangle(&img, 4, 3), img);
        let up = resize_triangle(&img, 8, 6);
        assert_eq!(up.dimensions(), (8, 6));
        // Monotone ramp stays monotone.
        let reds: Vec<u8> = (0..8).map(|x| up.get_pixel(x, 0).0[0]).collect();
        assert!(reds.windows(2).all(|w| w[0] <= w[1]), "{reds:?}");
    }
}
