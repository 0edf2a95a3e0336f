//! The `--only packed` group: [`PackedLinear`] against `linear` on the model's 4 blocks x 8
//! weights, and [`attention_packed`] against `attention_batched` over 4 layers' caches.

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

/// `linear` (gemm, per-call packing) against [`PackedLinear`] on the model's 4 blocks x 8
/// weights, called in model order so the weights come from L2/L3 as in a pass.
pub(super) fn packed_linear_section(quick: bool) {
    println!("\n-- packed linear vs linear: 4 blocks x 8 weights cycled, x [m, 256] --");
    let mut rng = Rng(7);
    let weights: Vec<(Vec<f32>, Vec<f32>, usize, usize)> = (0..BLOCKS)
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
            for (w, b, n, k) in &weights {
                linear(&x[..m * k], m, *k, w, Some(b), &mut out[..m * n]).unwrap();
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
        println!(
            "{:<34} speedup 1t best {:.2}x mean {:.2}x, 2t best {:.2}x mean {:.2}x",
            "",
            s_old[0].0 / s_new[0].0,
            s_old[0].1 / s_new[0].1,
            s_old[1].0 / s_new[1].0,
            s_old[1].1 / s_new[1].1
        );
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
                for (i, (w, b, n, k)) in weights.iter().enumerate() {
                    if packed_path {
                        packed[i]
                            .forward(&x[..m * k], m, &mut out[..m * n])
                            .unwrap();
                    } else {
                        linear(&x[..m * k], m, *k, w, Some(b), &mut out[..m * n]).unwrap();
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

/// `attention_batched` (plain blocks) against [`attention_packed`] (the cache's segments
/// packed, the pass's own last block plain, or everything packed) on the model's shapes,
/// cycling through the caches of the 4 blocks as a pass does.
pub(super) fn packed_attention_section(quick: bool) {
    println!(
        "\n-- packed attention vs attention_batched: 2 heads x 128, 4 layers' caches cycled --"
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
        let packed: Vec<Vec<Vec<PackedKv>>> = kv
            .iter()
            .map(|rows| {
                rows.iter()
                    .map(|bl| {
                        bl.iter()
                            .map(|(k, v, l)| PackedKv::new(k, v, *l, hd, heads, d).unwrap())
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let blocks: Vec<Vec<Vec<KvBlock<'_>>>> = kv
            .iter()
            .map(|rows| {
                rows.iter()
                    .map(|bl| {
                        bl.iter()
                            .map(|(k, v, l)| KvBlock {
                                k,
                                v,
                                len: *l,
                                row_stride: hd,
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect();
        // The last block is the pass's own tokens: plain in the mixed variant.
        let mixed: Vec<Vec<Vec<KvSegment<'_>>>> = (0..BLOCKS)
            .map(|li| {
                (0..batch)
                    .map(|r| {
                        let n = lens.len();
                        (0..n)
                            .map(|b| {
                                if b + 1 == n {
                                    KvSegment::Plain(blocks[li][r][b])
                                } else {
                                    (&packed[li][r][b]).into()
                                }
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let all: Vec<Vec<Vec<KvSegment<'_>>>> = packed
            .iter()
            .map(|rows| {
                rows.iter()
                    .map(|p| p.iter().map(KvSegment::from).collect())
                    .collect()
            })
            .collect();
        let qs: Vec<Vec<f32>> = (0..batch).map(|_| rng.vec(q_len * hd)).collect();
        let mut outs: Vec<Vec<f32>> = (0..batch).map(|_| vec![0.0f32; q_len * hd]).collect();
        let flops = (BLOCKS * batch) as f64 * 4.0 * (q_len * keys * hd) as f64;
        let mut old = || {
            for layer in &blocks {
                let mut jobs: Vec<AttentionJob<'_>> = qs
                    .iter()
                    .zip(outs.iter_mut())
                    .zip(layer)
                    .map(|((q, o), bl)| AttentionJob {
                        q,
                        q_len,
                        q_row_stride: hd,
                        blocks: bl,
                        out: o,
                        out_row_stride: hd,
                    })
                    .collect();
                attention_batched(&mut jobs, heads, d, scale).unwrap();
            }
        };
        let s_old = sweep_stats(&mut old, quick);
        let mut results = Vec::new();
        for segs in [&mixed, &all] {
            let mut new = || {
                for layer in segs.iter() {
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
            results.push(sweep_stats(&mut new, quick));
        }
        let name = format!("b{batch} q{q_len} k{keys} ({} segs)", lens.len());
        print_sweep(&format!("{name}: batched"), s_old, flops);
        print_sweep(&format!("{name}: packed+own plain"), results[0], flops);
        print_sweep(&format!("{name}: all packed"), results[1], flops);
        println!(
            "{:<34} speedup (packed+own plain) 1t best {:.2}x mean {:.2}x, 2t best {:.2}x mean {:.2}x",
            "",
            s_old[0].0 / results[0][0].0,
            s_old[0].1 / results[0][0].1,
            s_old[1].0 / results[0][1].0,
            s_old[1].1 / results[0][1].1
        );
    }
}
