//! A direct CPU kernel for the VAE's convolutions: all temporal taps of a causal 3-D conv
//! (or a plain 2-D conv, `kt = 1`) in one pass, parallel over (batch, output frame, output
//! channel) planes, with each output row kept in L1 while the input rows stream past.
//!
//! Why: candle's CPU `conv2d` is a tiled im2col + gemm whose per-tile gemm calls dominate at the
//! small channel counts of the presets (8-64 channels at up to 192x160 positions); measured
//! about 1 GFLOP/s there, against several times that for this kernel. Zero padding frames
//! and pixels are skipped rather than materialised. Wide real-size layers on a GPU keep using
//! candle's conv2d (the "sum of conv2d over taps" path in `layers.rs`).

use rayon::prelude::*;

/// Geometry of one direct convolution.
#[derive(Debug, Clone, Copy)]
pub struct DirectConv {
    /// Input channels.
    pub ci: usize,
    /// Output channels.
    pub co: usize,
    /// Temporal taps.
    pub kt: usize,
    /// Spatial kernel (square).
    pub k: usize,
    /// Spatial stride.
    pub stride: usize,
    /// Zero rows on top.
    pub pad_top: usize,
    /// Zero columns on the left.
    pub pad_left: usize,
    /// Zero rows at the bottom.
    pub pad_bottom: usize,
    /// Zero columns on the right.
    pub pad_right: usize,
}

impl DirectConv {
    /// Output spatial size for an `h` x `w` input.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + self.pad_top + self.pad_bottom - self.k) / self.stride + 1,
            (w + self.pad_left + self.pad_right - self.k) / self.stride + 1,
        )
    }

    /// Runs the convolution.
    ///
    /// - `x`: input frames `[B, T_in, ci, h, w]`, contiguous.
    /// - `windows`: for every output frame, the input frame index of each temporal tap
    ///   (`None` = a causal zero frame).
    /// - `weight`: `[co, ci, kt, k, k]`, `bias`: `[co]`.
    ///
    /// Returns `[B, windows.len(), co, h_out, w_out]`.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        x: &[f32],
        b: usize,
        t_in: usize,
        h: usize,
        w: usize,
        windows: &[Vec<Option<usize>>],
        weight: &[f32],
        bias: &[f32],
    ) -> Vec<f32> {
        let (ho, wo) = self.out_size(h, w);
        let t_out = windows.len();
        let plane = ho * wo;
        let in_frame = self.ci * h * w;
        let mut out = vec![0f32; b * t_out * self.co * plane];
        let s = self.stride;
        let (pt, pl) = (self.pad_top as isize, self.pad_left as isize);
        let same3 = self.k == 3
            && s == 1
            && self.pad_top == 1
            && self.pad_left == 1
            && self.pad_bottom == 1
            && self.pad_right == 1
            && w >= 2
            && h >= 2;
        out.par_chunks_mut(plane)
            .enumerate()
            .for_each(|(task, dst)| {
                let co = task % self.co;
                let to = (task / self.co) % t_out;
                let bi = task / (self.co * t_out);
                dst.fill(bias[co]);
                for y in 0..ho {
                    if same3 && y > 0 && y + 1 < ho {
                        // Interior row of a 3x3 "same" conv: all nine taps in one sweep per
                        // input channel, so the output row is loaded and stored once per 9 FMAs.
                        let row = &mut dst[y * wo..(y + 1) * wo];
                        for (kt, src) in windows[to].iter().enumerate() {
                            let Some(src) = *src else { continue };
                            let f0 = (bi * t_in + src) * in_frame;
                            let frame = &x[f0..f0 + in_frame];
                            for c in 0..self.ci {
                                let chan = &frame[c * h * w..(c + 1) * h * w];
                                let wb = ((co * self.ci + c) * self.kt + kt) * 9;
                                let wk: &[f32; 9] = weight[wb..wb + 9].try_into().expect("9 taps");
                                let r0 = &chan[(y - 1) * w..y * w];
                                let r1 = &chan[y * w..(y + 1) * w];
                                let r2 = &chan[(y + 1) * w..(y + 2) * w];
                                accumulate_3x3_row(row, [r0, r1, r2], wk);
                            }
                        }
                        continue;
                    }
                    let row = &mut dst[y * wo..(y + 1) * wo];
                    for (kt, src) in windows[to].iter().enumerate() {
                        let Some(src) = *src else { continue };
                        let frame =
                            &x[(bi * t_in + src) * in_frame..(bi * t_in + src + 1) * in_frame];
                        for c in 0..self.ci {
                            let chan = &frame[c * h * w..(c + 1) * h * w];
                            let wbase = ((co * self.ci + c) * self.kt + kt) * self.k * self.k;
                            for dy in 0..self.k {
                                let iy = (y * s) as isize + dy as isize - pt;
                                if iy < 0 || iy >= h as isize {
                                    continue;
                                }
                                let in_row = &chan[iy as usize * w..(iy as usize + 1) * w];
                                for dx in 0..self.k {
                                    let wv = weight[wbase + dy * self.k + dx];
                                    // Output columns whose input column dx + x*s - pl is inside.
                                    let off = dx as isize - pl;
                                    let x_lo = if off >= 0 {
                                        0
                                    } else {
                                        ((-off) as usize).div_ceil(s)
                                    };
                                    let last = w as isize - 1 - off;
                                    if last < 0 {
                                        continue;
                                    }
                                    let x_hi = (last as usize / s + 1).min(wo);
                                    if x_lo >= x_hi {
                                        continue;
                                    }
                                    let i0 = (x_lo * s) as isize + off;
                                    let i0 = i0 as usize;
                                    if s == 1 {
                                        let n = x_hi - x_lo;
                                        for (o, i) in
                                            row[x_lo..x_hi].iter_mut().zip(&in_row[i0..i0 + n])
                                        {
                                            *o += wv * i;
                                        }
                                    } else {
                                        for (j, o) in row[x_lo..x_hi].iter_mut().enumerate() {
                                            *o += wv * in_row[i0 + j * s];
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            });
        out
    }
}

/// `out[x] += sum_{dy,dx} w[dy*3+dx] * rows[dy][x + dx - 1]` with zero padding at both ends.
/// Dispatches at run time to an AVX2 build of the same loop where the CPU has it (the
/// workspace compiles for baseline x86-64, i.e. SSE2 only).
#[inline]
fn accumulate_3x3_row(out: &mut [f32], rows: [&[f32]; 3], w: &[f32; 9]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the features the function is compiled for were just detected.
            unsafe { row3x3_avx2(out, rows, w) };
            return;
        }
    }
    row3x3_body(out, rows, w);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row3x3_avx2(out: &mut [f32], rows: [&[f32]; 3], w: &[f32; 9]) {
    row3x3_body(out, rows, w);
}

#[inline(always)]
fn row3x3_body(out: &mut [f32], rows: [&[f32]; 3], w: &[f32; 9]) {
    let n = out.len();
    let m = n - 2;
    // Plain multiply-add (no `mul_add`: without hardware FMA it is a slow library call, and
    // keeping one rounding scheme keeps both builds bit-identical).
    let madd = |acc: f32, a: f32, b: f32| acc + a * b;
    {
        // Interior columns 1..n-1; equal-length slices let the loop vectorise without bounds checks.
        let o = &mut out[1..m + 1];
        let (a0, a1, a2) = (&rows[0][..m], &rows[0][1..m + 1], &rows[0][2..m + 2]);
        let (b0, b1, b2) = (&rows[1][..m], &rows[1][1..m + 1], &rows[1][2..m + 2]);
        let (c0, c1, c2) = (&rows[2][..m], &rows[2][1..m + 1], &rows[2][2..m + 2]);
        for i in 0..m {
            let mut acc = o[i];
            acc = madd(acc, w[0], a0[i]);
            acc = madd(acc, w[1], a1[i]);
            acc = madd(acc, w[2], a2[i]);
            acc = madd(acc, w[3], b0[i]);
            acc = madd(acc, w[4], b1[i]);
            acc = madd(acc, w[5], b2[i]);
            acc = madd(acc, w[6], c0[i]);
            acc = madd(acc, w[7], c1[i]);
            acc = madd(acc, w[8], c2[i]);
            o[i] = acc;
        }
    }
    let (a, b, c) = (rows[0], rows[1], rows[2]);
    // Column 0 (its left tap is padding) and column n-1 (its right tap is padding).
    out[0] += w[1] * a[0] + w[2] * a[1] + w[4] * b[0] + w[5] * b[1] + w[7] * c[0] + w[8] * c[1];
    let l = n - 1;
    out[l] += w[0] * a[l - 1]
        + w[1] * a[l]
        + w[3] * b[l - 1]
        + w[4] * b[l]
        + w[6] * c[l - 1]
        + w[7] * c[l];
}
