//! The `--only packed` group: [`PackedLinear`] against `linear` on the model's 4 blocks x 8
//! weights, and [`attention_packed`] over pre-packed segments against the same call on plain
//! blocks (packed by each call) over 4 layers' caches, and over the same caches packed in bf16.

use super::*;

/// Reps statistics of a closure: (best, mean, median) milliseconds by `clock`.
fn reps(f: &mut dyn FnMut(), quick: bool, clock: &dyn Fn() -> f64) -> (f64, f64, f64) {
    for _ in 0..2 {
        f();
    }
    let budget = if quick { MEASURE / 4 } else { MEASURE };
    let mut ts = Vec::new();
    let start = Instant::now();
    while (start.elapsed() < budget || ts.len() < 10) && ts.len() < MAX_ITERS {
        let t = clock();
        f();
        ts.push(clock() - t);
    }
    let mean = ts.iter().sum::<f64>() / ts.len() as f64;
    ts.sort_by(f64::total_cmp);
    (ts[0], mean, ts[ts.len() / 2])
}

/// The 8 linear layers of one DiT block of the small preset as (out_dim, in_dim): self-attn
/// q, k, v, out, cross-attn q, out, FFN in, FFN out.
const BLOCK_LINEARS: [(usize, usize); 8] = [
    (256, 256),
    (256, 256),
    (256, 256),
    (256, 256),
    (256, 256),
    (256, 256),
    (1024, 256),
    (256, 1024),
];
/// Blocks of the small preset.
const BLOCKS: usize = 4;

/// One thread's measurement of a model sweep and the 2-thread wall time.
fn sweep_stats(f: &mut (dyn FnMut() + Send), quick: bool) -> [(f64, f64, f64); 2] {
    let p1 = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let p2 = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let one = p1.install(|| reps(f, quick, &thread_cpu_ms));
    let epoch = Instant::now();
    let wall = move || epoch.elapsed().as_secs_f64() * 1e3;
    let two = p2.install(|| reps(f, quick, &wall));
    [one, two]
}

fn print_sweep(name: &str, s: [(f64, f64, f64); 2], flops: f64) {
    let g = |ms: f64| flops / ms / 1e6;
    println!(
        "{name:<34} 1t cpu best {:>7.3} mean {:>7.3} ms ({:>5.1} / {:>5.1} GF/s) | 2t wall best {:>7.3} mean {:>7.3} ms ({:>5.1} / {:>5.1} GF/s)",
        s[0].0,
        s[0].1,
        g(s[0].0),
        g(s[0].1),
        s[1].0,
        s[1].1,
        g(s[1].0),
        g(s[1].1)
    );
}

/// How many times faster `new` is than `old` (best and mean, 1 and 2 threads); `what` names
/// the variant.
fn print_speedup(what: &str, old: [(f64, f64, f64); 2], new: [(f64, f64, f64); 2]) {
    println!(
        "{:<34} speedup{what} 1t best {:.2}x mean {:.2}x, 2t best {:.2}x mean {:.2}x",
        "",
        old[0].0 / new[0].0,
        old[0].1 / new[0].1,
        old[1].0 / new[1].0,
        old[1].1 / new[1].1
    );
}

/// A weight, its bias, and its `(out_dim, in_dim)`.
type Weight = (Vec<f32>, Vec<f32>, usize, usize);

/// One of the model's linears on `m` rows through `linear` (gemm, per-call packing).
fn gemm_linear(x: &[f32], m: usize, (w, b, n, k): &Weight, out: &mut [f32]) {
    linear(
        &x[..m * k],
        m,
        *k,
        w,
        Some(b),
        &mut out[..m * n],
        Tile::Auto,
    )
    .unwrap();
}

/// `linear` (gemm, per-call packing) against [`PackedLinear`] on the model's 4 blocks x 8
/// weights, called in model order so the weights come from L2/L3 as in a pass.
pub(super) fn packed_linear_section(quick: bool) {
    println!("\n-- packed linear vs linear: 4 blocks x 8 weights cycled, x [m, 256] --");
    let mut rng = Rng(7);
    let weights: Vec<Weight> = (0..BLOCKS)
        .flat_map(|_| BLOCK_LINEARS)
        .map(|(n, k)| (rng.vec(n * k), rng.vec(n), n, k))
        .collect();
    let packed: Vec<PackedLinear> = weights
        .iter()
        .map(|(w, b, n, k)| PackedLinear::new(w, *n, *k, Some(b)).unwrap())
        .collect();
    for m in [1, 2, 32, 64, 240, 480] {
        let x = rng.vec(m * 1024);
        let mut out = vec![0.0f32; m * 1024];
        let flops: f64 = weights
            .iter()
            .map(|(_, _, n, k)| 2.0 * (m * n * k) as f64)
            .sum();
        let mut old = || {
            for weight in &weights {
                gemm_linear(&x, m, weight, &mut out);
            }
            black_box(&out);
        };
        let s_old = sweep_stats(&mut old, quick);
        let mut new = || {
            for p in &packed {
                let (n, k) = (p.out_dim(), p.in_dim());
                p.forward(&x[..m * k], m, &mut out[..m * n]).unwrap();
            }
            black_box(&out);
        };
        let s_new = sweep_stats(&mut new, quick);
        print_sweep(&format!("m {m:>3}: linear (gemm)"), s_old, flops);
        print_sweep(&format!("m {m:>3}: PackedLinear"), s_new, flops);
        print_speedup("", s_old, s_new);
    }
    // The video step's shape: two batch rows of 240 tokens as two parallel tasks.
    let m = 240;
    let xs = [rng.vec(m * 1024), rng.vec(m * 1024)];
    let mut outs = [vec![0.0f32; m * 1024], vec![0.0f32; m * 1024]];
    let flops: f64 = 2.0
        * weights
            .iter()
            .map(|(_, _, n, k)| 2.0 * (m * n * k) as f64)
            .sum::<f64>();
    let p2 = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let epoch = Instant::now();
    let wall = move || epoch.elapsed().as_secs_f64() * 1e3;
    for packed_path in [false, true] {
        let (o0, o1) = outs.split_at_mut(1);
        let mut f = || {
            let run = |x: &[f32], out: &mut [f32]| {
                for (i, weight) in weights.iter().enumerate() {
                    if packed_path {
                        let (_, _, n, k) = weight;
                        packed[i]
                            .forward(&x[..m * k], m, &mut out[..m * n])
                            .unwrap();
                    } else {
                        gemm_linear(x, m, weight, out);
                    }
                }
            };
            rayon::join(|| run(&xs[0], &mut o0[0]), || run(&xs[1], &mut o1[0]));
        };
        let s = p2.install(|| reps(&mut f, quick, &wall));
        println!(
            "2 rows x m 240 as 2 tasks, {:<13} 2t wall best {:>7.3} mean {:>7.3} median {:>7.3} ms ({:>5.1} / {:>5.1} GF/s)",
            if packed_path { "PackedLinear" } else { "linear" },
            s.0,
            s.1,
            s.2,
            flops / s.0 / 1e6,
            flops / s.1 / 1e6
        );
    }
}

/// One batch row's cache of one layer: (keys, values, rows) per block.
type RowBlocks = Vec<(Vec<f32>, Vec<f32>, usize)>;

/// [`attention_packed`] on plain blocks only (each packed by the call) against the same call
/// with the cache's segments pre-packed (the pass's own last block plain, or everything
/// packed) on the model's shapes, cycling through the caches of the 4 blocks as a pass does.
pub(super) fn packed_attention_section(quick: bool) {
    println!(
        "\n-- pre-packed vs plain attention_packed: 2 heads x 128, 4 layers' caches cycled --"
    );
    let (heads, d) = (2, 128);
    let hd = heads * d;
    let scale = 1.0 / (d as f32).sqrt();
    let mut rng = Rng(9);
    for (batch, q_len, keys) in [
        (1, 240, 1056),
        (2, 240, 1056),
        (1, 32, 1056),
        (1, 240, 4896),
        (1, 240, 9792),
        (1, 32, 9792),
        (1, 240, 64),
    ] {
        let lens = cache_lens(keys);
        // [layer][row] -> blocks (k, v, len)
        let kv: Vec<Vec<RowBlocks>> = (0..BLOCKS)
            .map(|_| {
                (0..batch)
                    .map(|_| {
                        lens.iter()
                            .map(|&l| (rng.vec(l * hd), rng.vec(l * hd), l))
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let pack = |dtype| -> Vec<Vec<Vec<PackedKv>>> {
            kv.iter()
                .map(|rows| {
                    rows.iter()
                        .map(|bl| {
                            bl.iter()
                                .map(|(k, v, l)| {
                                    PackedKv::new(k, v, *l, hd, heads, d, dtype).unwrap()
                                })
                                .collect()
                        })
                        .collect()
                })
                .collect()
        };
        let (packed, packed16) = (pack(KvDtype::F32), pack(KvDtype::Bf16));
        let bytes = |p: &[Vec<Vec<PackedKv>>]| -> usize {
            p.iter().flatten().flatten().map(PackedKv::bytes).sum()
        };
        let qs: Vec<Vec<f32>> = (0..batch).map(|_| rng.vec(q_len * hd)).collect();
        let mut outs: Vec<Vec<f32>> = (0..batch).map(|_| vec![0.0f32; q_len * hd]).collect();
        let flops = (BLOCKS * batch) as f64 * 4.0 * (q_len * keys * hd) as f64;
        let n = lens.len();
        // Plain blocks only; the cache packed and the pass's own last block plain; all packed.
        let variants = [("plain", 0), ("packed+own plain", n - 1), ("all packed", n)];
        let mut results = Vec::new();
        let runs = variants
            .iter()
            .map(|&(_, below)| (&packed, below))
            .chain([(&packed16, n)]);
        for (packings, packed_below) in runs {
            let segs = layer_segments(&kv, packings, hd, packed_below);
            let mut f = || {
                for layer in &segs {
                    let mut jobs: Vec<PackedAttentionJob<'_>> = qs
                        .iter()
                        .zip(outs.iter_mut())
                        .zip(layer)
                        .map(|((q, o), sg)| PackedAttentionJob {
                            q,
                            q_len,
                            q_row_stride: hd,
                            segments: sg,
                            out: o,
                            out_row_stride: hd,
                        })
                        .collect();
                    attention_packed(&mut jobs, heads, d, scale).unwrap();
                }
            };
            results.push(sweep_stats(&mut f, quick));
        }
        let name = format!("b{batch} q{q_len} k{keys} ({n} segs)");
        let names = variants.iter().map(|(w, _)| *w).chain(["all packed bf16"]);
        for (what, s) in names.zip(&results) {
            print_sweep(&format!("{name}: {what}"), *s, flops);
        }
        print_speedup(" (packed+own plain)", results[0], results[1]);
        print_speedup(" (bf16 over f32, all packed)", results[2], results[3]);
        println!(
            "{:<34} cache bytes: f32 {} bf16 {} ({:.3}x)",
            "",
            bytes(&packed),
            bytes(&packed16),
            bytes(&packed16) as f64 / bytes(&packed) as f64
        );
    }
}

/// Each layer's and batch row's segments: blocks below `packed_below` as their packings, the
/// rest as plain blocks (packed by each call).
fn layer_segments<'a>(
    kv: &'a [Vec<RowBlocks>],
    packed: &'a [Vec<Vec<PackedKv>>],
    hd: usize,
    packed_below: usize,
) -> Vec<Vec<Vec<KvSegment<'a>>>> {
    kv.iter()
        .zip(packed)
        .map(|(rows, prows)| {
            rows.iter()
                .zip(prows)
                .map(|(blocks, pk)| {
                    blocks
                        .iter()
                        .zip(pk)
                        .enumerate()
                        .map(|(b, ((k, v, len), p))| {
                            if b < packed_below {
                                p.into()
                            } else {
                                KvSegment::Plain(KvBlock {
                                    k,
                                    v,
                                    len: *len,
                                    row_stride: hd,
                                })
                            }
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}
