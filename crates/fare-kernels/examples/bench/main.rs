//! Benchmarks of the fare-kernels on the `small` preset's shapes, against naive versions.
//!
//! `cargo run --release -p fare-kernels --example bench [-- --sweep] [-- --quick] [-- --only NAME]`
//!
//! Prints median and best wall time per call (ms) on the current rayon pool (set
//! `RAYON_NUM_THREADS`), GFLOP/s for the products, and the fraction of the machine's measured
//! f32 matmul peak. `--sweep` also tries other tile sizes for `linear`. The attention section
//! times [`attention_packed`] on plain blocks (packed by each call) against a naive explicit
//! attention. `--only packed` compares [`PackedLinear`] with `linear` on the model's 4 blocks
//! x 8 weights (called in model order, so weights come from L2/L3) and [`attention_packed`] over
//! pre-packed segments with the same call on plain blocks, over 4 layers' caches (and over the
//! same caches packed in bf16, with their bytes), printing best and mean per sweep as
//! single-thread CPU time and as 2-thread wall time.
//! Timings on a shared machine are noisy: compare medians of repeated runs.

use fare_kernels::matmul::{tile_shape, Tile};
use fare_kernels::{
    attention_packed, gated_residual_add, gelu_tanh_inplace, layer_norm_modulate, linear, rms_norm,
    rope_interleaved_inplace, silu_inplace, Isa, KvBlock, KvDtype, KvSegment, PackedAttentionJob,
    PackedKv, PackedLinear,
};
use std::hint::black_box;
use std::time::{Duration, Instant};

mod packed;
use packed::{packed_attention_section, packed_linear_section};

/// Minimum measuring time per case.
const MEASURE: Duration = Duration::from_millis(400);
/// Iterations cap per case.
const MAX_ITERS: usize = 400;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

#[repr(C)]
struct Timespec {
    sec: i64,
    nsec: i64,
}

extern "C" {
    fn clock_gettime(clock: i32, tp: *mut Timespec) -> i32;
}

/// Linux `CLOCK_THREAD_CPUTIME_ID`: CPU time of the calling thread, which excludes the time
/// the thread waits while other processes run (the machine is shared).
const CLOCK_THREAD_CPUTIME_ID: i32 = 3;

fn thread_cpu_ms() -> f64 {
    let mut t = Timespec { sec: 0, nsec: 0 };
    // SAFETY: valid pointer to a timespec-layout struct; the clock id exists on Linux.
    unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.sec as f64 * 1e3 + t.nsec as f64 * 1e-6
}

/// (median, best) milliseconds per call of `f` by `clock`.
fn sample(f: &mut dyn FnMut(), quick: bool, clock: &dyn Fn() -> f64) -> (f64, f64) {
    for _ in 0..3 {
        f();
    }
    let budget = if quick { MEASURE / 4 } else { MEASURE };
    let mut ts = Vec::new();
    let start = Instant::now();
    while (start.elapsed() < budget || ts.len() < 5) && ts.len() < MAX_ITERS {
        let t = clock();
        f();
        ts.push(clock() - t);
    }
    ts.sort_by(f64::total_cmp);
    (ts[ts.len() / 2], ts[0])
}

/// Wall (median, best) on the global pool, and the median thread-CPU time of one call on a
/// one-thread pool (single-core cost, robust to other processes on the machine).
struct Stats {
    wall: (f64, f64),
    cpu1: f64,
}

fn time(mut f: impl FnMut() + Send, quick: bool) -> Stats {
    let epoch = Instant::now();
    let wall_clock = move || epoch.elapsed().as_secs_f64() * 1e3;
    let wall = sample(&mut f, quick, &wall_clock);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let cpu1 = pool.install(|| sample(&mut f, quick, &thread_cpu_ms).0);
    Stats { wall, cpu1 }
}

fn row(name: &str, t: Stats, flops: Option<f64>, peak: Option<f64>) {
    let mut s = format!(
        "{name:<46} wall med {:>8.3} best {:>8.3} | 1-thread cpu {:>8.3} ms",
        t.wall.0, t.wall.1, t.cpu1
    );
    if let Some(fl) = flops {
        let g = fl / t.wall.1 / 1e6;
        let g1 = fl / t.cpu1 / 1e6;
        s += &format!(" | {g:>6.1} GF/s best wall, {g1:>6.1} GF/s/core");
        if let Some(p) = peak {
            s += &format!(" ({:>3.0}% of 1-core peak)", 100.0 * g1 / p);
        }
    }
    println!("{s}");
}

/// `out[m x n] = a[m x k] * b` through `gemm` with its own threading; `a` row-major, element
/// `(kk, j)` of `b` at `b[kk * b_stride.0 + j * b_stride.1]`.
fn gemm_own_threads(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_stride: (usize, usize),
    out: &mut [f32],
) {
    let (rs, cs) = b_stride;
    assert!(a.len() >= m * k && out.len() >= m * n);
    assert!(m * n * k == 0 || b.len() > (k - 1) * rs + (n - 1) * cs);
    // SAFETY: the asserts above keep every access inside a, b and out.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            cs as isize,
            rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        );
    }
}

fn naive_gelu(x: &mut [f32]) {
    let c = (2.0f32 / std::f32::consts::PI).sqrt();
    for v in x {
        *v = 0.5 * *v * (1.0 + (c * (*v + 0.044715 * *v * *v * *v)).tanh());
    }
}

fn naive_silu(x: &mut [f32]) {
    for v in x {
        *v /= 1.0 + (-*v).exp();
    }
}

fn naive_layer_norm(x: &[f32], width: usize, sh: &[f32], sc: &[f32], out: &mut [f32]) {
    for (xr, o) in x.chunks(width).zip(out.chunks_mut(width)) {
        let mean = xr.iter().sum::<f32>() / width as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / width as f32;
        let r = 1.0 / (var + 1e-6).sqrt();
        for j in 0..width {
            o[j] = (xr[j] - mean) * r * (1.0 + sc[j]) + sh[j];
        }
    }
}

/// Explicit attention (like candle's non-flash path): copy each head's q/k/v out of the
/// blocks, full score matrix via `linear`, scalar softmax, then `P V`.
fn naive_attention(
    q: &[f32],
    q_len: usize,
    blocks: &[KvBlock<'_>],
    heads: usize,
    d: usize,
    out: &mut [f32],
) {
    let hd = heads * d;
    let n: usize = blocks.iter().map(|b| b.len).sum();
    let scale = 1.0 / (d as f32).sqrt();
    for h in 0..heads {
        let qh: Vec<f32> = (0..q_len)
            .flat_map(|i| q[i * hd + h * d..i * hd + (h + 1) * d].iter().copied())
            .collect();
        let mut kh = Vec::with_capacity(n * d);
        let mut vt = vec![0.0f32; d * n]; // V^T, a [d, n] "weight" for linear
        let mut j = 0;
        for b in blocks {
            for r in 0..b.len {
                kh.extend_from_slice(
                    &b.k[r * b.row_stride + h * d..r * b.row_stride + (h + 1) * d],
                );
                for c in 0..d {
                    vt[c * n + j] = b.v[r * b.row_stride + h * d + c];
                }
                j += 1;
            }
        }
        let mut s = vec![0.0f32; q_len * n];
        linear(&qh, q_len, d, &kh, None, &mut s, Tile::Auto).unwrap();
        for row in s.chunks_mut(n) {
            let m = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b * scale));
            let mut sum = 0.0;
            for v in row.iter_mut() {
                *v = (*v * scale - m).exp();
                sum += *v;
            }
            for v in row.iter_mut() {
                *v /= sum;
            }
        }
        let mut oh = vec![0.0f32; q_len * d];
        linear(&s, q_len, n, &vt, None, &mut oh, Tile::Auto).unwrap();
        for i in 0..q_len {
            out[i * hd + h * d..i * hd + (h + 1) * d].copy_from_slice(&oh[i * d..(i + 1) * d]);
        }
    }
}

/// The block list of a cache with `video` video segments of 240 rows and action segments of
/// 32 rows between them (1056 = 4 x 240 + 3 x 32), or a single block.
fn cache_lens(total: usize) -> Vec<usize> {
    match total {
        64 => vec![64],
        _ => {
            let mut lens = Vec::new();
            let mut left = total;
            let mut video = true;
            while left > 0 {
                let take = if video { 240 } else { 32 }.min(left);
                lens.push(take);
                left -= take;
                video = !video;
            }
            lens
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sweep = args.iter().any(|a| a == "--sweep");
    let quick = args.iter().any(|a| a == "--quick");
    // `--only NAME`: run only the sections whose name contains NAME (elementwise, linear, attention).
    let only = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1))
        .cloned();
    let want = |section: &str| only.as_deref().is_none_or(|o| section.contains(o));
    if want("packed-linear") {
        packed_linear_section(quick);
    }
    if want("packed-attention") {
        packed_attention_section(quick);
    }
    let threads = rayon::current_num_threads();
    println!(
        "fare-kernels bench: isa {:?}, {threads} rayon threads",
        Isa::active()
    );
    let mut rng = Rng(42);

    // Machine peak: a large square product through gemm, single-threaded CPU time.
    let n = 1024;
    let a = rng.vec(n * n);
    let b = rng.vec(n * n);
    let mut c = vec![0.0f32; n * n];
    // b row-major: element (kk, j) at kk * n + j.
    let tp = time(|| gemm_own_threads(n, n, n, &a, &b, (n, 1), &mut c), quick);
    let peak = 2.0 * (n * n * n) as f64 / tp.cpu1 / 1e6;
    row(
        &format!("peak: gemm {n}^3 (gemm's own threading)"),
        tp,
        Some(2.0 * (n * n * n) as f64),
        None,
    );
    let peak = Some(peak);

    if want("elementwise") {
        println!("\n-- elementwise / rows (2 x 240 tokens) --");
        let mut x = rng.vec(480 * 1024);
        let x0 = x.clone();
        row(
            "gelu_tanh 480x1024",
            time(
                || {
                    x.copy_from_slice(&x0);
                    gelu_tanh_inplace(&mut x)
                },
                quick,
            ),
            None,
            None,
        );
        row(
            "  naive scalar gelu",
            time(
                || {
                    x.copy_from_slice(&x0);
                    naive_gelu(&mut x)
                },
                quick,
            ),
            None,
            None,
        );
        row(
            "  copy only (subtract from the above)",
            time(|| x.copy_from_slice(&x0), quick),
            None,
            None,
        );
        row(
            "silu 480x1024",
            time(
                || {
                    x.copy_from_slice(&x0);
                    silu_inplace(&mut x)
                },
                quick,
            ),
            None,
            None,
        );
        row(
            "  naive scalar silu",
            time(
                || {
                    x.copy_from_slice(&x0);
                    naive_silu(&mut x)
                },
                quick,
            ),
            None,
            None,
        );

        let (rows, width) = (480, 256);
        let xs = rng.vec(rows * width);
        let sh = rng.vec(2 * width);
        let sc = rng.vec(2 * width);
        let groups: Vec<u32> = (0..rows).map(|r| (r / 240) as u32).collect();
        let mut out = vec![0.0f32; rows * width];
        row(
            "layer_norm_modulate 480x256",
            time(
                || {
                    layer_norm_modulate(&xs, rows, width, 1e-6, &sh, &sc, &groups, &mut out)
                        .unwrap()
                },
                quick,
            ),
            None,
            None,
        );
        row(
            "  naive scalar layer norm",
            time(|| naive_layer_norm(&xs, width, &sh, &sc, &mut out), quick),
            None,
            None,
        );
        row(
            "rms_norm 480x256",
            time(
                || rms_norm(&xs, rows, width, 1e-6, &sh[..width], &mut out).unwrap(),
                quick,
            ),
            None,
            None,
        );
        let mut y = xs.clone();
        // Gate 1e-6: repeated calls keep y's scale.
        let gate = vec![1e-6f32; 2 * width];
        row(
            "gated_residual_add 480x256",
            time(
                || gated_residual_add(&mut y, &xs, rows, width, &gate, &groups).unwrap(),
                quick,
            ),
            None,
            None,
        );
        // Real rotations (|cos + i sin| = 1), so repeated calls keep the data's scale.
        let theta = rng.vec(rows * 64);
        let cs: Vec<f32> = theta.iter().map(|t| (t * 3.0).cos()).collect();
        let sn: Vec<f32> = theta.iter().map(|t| (t * 3.0).sin()).collect();
        row(
            "rope 480 rows x 2 heads x 128",
            time(
                || rope_interleaved_inplace(&mut y, rows, width, 2, 128, &cs, &sn).unwrap(),
                quick,
            ),
            None,
            None,
        );
    }
    if want("linear") {
        println!("\n-- linear (x [m,k] * W^T [k,n] + b) --");
        for (m, k, nn) in [
            (480, 256, 256),
            (480, 256, 768),
            (480, 256, 1024),
            (480, 256, 1536),
            (480, 1024, 256),
            (64, 256, 1024),
        ] {
            let x = rng.vec(m * k);
            let w = rng.vec(nn * k);
            let bias = rng.vec(nn);
            let mut out = vec![0.0f32; m * nn];
            let fl = Some(2.0 * (m * k * nn) as f64);
            let tile = tile_shape(m, nn, k);
            row(
                &format!("linear {m}x{k} * {k}x{nn} (tile {}x{})", tile.0, tile.1),
                time(
                    || linear(&x, m, k, &w, Some(&bias), &mut out, Tile::Auto).unwrap(),
                    quick,
                ),
                fl,
                peak,
            );
            // W^T: element (kk, j) at j * k + kk.
            let t_own = time(
                || gemm_own_threads(m, nn, k, &x, &w, (1, k), &mut out),
                quick,
            );
            row("  gemm's own threading, no bias", t_own, fl, peak);
            if sweep {
                for t in [
                    (480, 64),
                    (480, 96),
                    (480, 128),
                    (480, 192),
                    (480, 256),
                    (240, 96),
                    (240, 192),
                    (240, 256),
                    (160, 256),
                    (96, 256),
                    (64, 256),
                    (64, 128),
                    (64, 96),
                    (32, 256),
                ] {
                    if t.0 > m || t.1 > nn {
                        continue;
                    }
                    row(
                        &format!("  tile {}x{}", t.0, t.1),
                        time(
                            || {
                                linear(&x, m, k, &w, Some(&bias), &mut out, Tile::Fixed(t.0, t.1))
                                    .unwrap()
                            },
                            quick,
                        ),
                        fl,
                        peak,
                    );
                }
            }
        }
    }
    if want("attention") {
        println!("\n-- attention_packed on plain blocks (2 heads x 128, scale 1/sqrt(128)) --");
        let (heads, d) = (2, 128);
        let hd = heads * d;
        for (batch, q_len, keys) in [
            (1, 240, 1056),
            (2, 240, 1056),
            (1, 32, 1056),
            (1, 240, 9792),
            (1, 32, 9792),
            (1, 240, 64),
            (2, 240, 64),
        ] {
            let lens = cache_lens(keys);
            let kv: Vec<(Vec<f32>, Vec<f32>, usize)> = lens
                .iter()
                .map(|&l| (rng.vec(l * hd), rng.vec(l * hd), l))
                .collect();
            let blocks: Vec<KvBlock<'_>> = kv
                .iter()
                .map(|(k, v, l)| KvBlock {
                    k,
                    v,
                    len: *l,
                    row_stride: hd,
                })
                .collect();
            let qs: Vec<Vec<f32>> = (0..batch).map(|_| rng.vec(q_len * hd)).collect();
            let mut outs: Vec<Vec<f32>> = (0..batch).map(|_| vec![0.0f32; q_len * hd]).collect();
            let fl = Some(batch as f64 * 4.0 * (q_len * keys * d * heads) as f64);
            let scale = 1.0 / (d as f32).sqrt();
            // Plain blocks, packed by each call (the form the pass's own keys take).
            let segments: Vec<KvSegment<'_>> =
                blocks.iter().copied().map(KvSegment::from).collect();
            let run = || {
                let mut jobs: Vec<PackedAttentionJob<'_>> = qs
                    .iter()
                    .zip(outs.iter_mut())
                    .map(|(q, o)| PackedAttentionJob {
                        q,
                        q_len,
                        q_row_stride: hd,
                        segments: &segments,
                        out: o,
                        out_row_stride: hd,
                    })
                    .collect();
                attention_packed(&mut jobs, heads, d, scale).unwrap();
                black_box(&jobs);
            };
            let name = format!(
                "attention b{batch} q{q_len} k{keys} ({} blocks)",
                lens.len()
            );
            row(&name, time(run, quick), fl, peak);
            if batch == 1 && keys <= 1056 {
                let mut o = vec![0.0f32; q_len * hd];
                row(
                    "  naive explicit attention (copies, full S)",
                    time(
                        || naive_attention(&qs[0], q_len, &blocks, heads, d, &mut o),
                        quick,
                    ),
                    fl,
                    peak,
                );
            }
        }
    }
}
