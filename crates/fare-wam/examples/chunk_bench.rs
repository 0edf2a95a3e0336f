//! Benchmarks of fare-wam on this machine (numbers for the closing note, not a test):
//!
//! ```text
//! cargo run --release -p fare-wam --example chunk_bench -- [--chunks N] [--preset small|tiny|bench|full] [--device cpu|cuda:N]
//! cargo run --release -p fare-wam --example chunk_bench -- --write-checkpoint DIR   # for scripts/lingbot_torch.py time
//! ```
//! Prints, for the preset: per-chunk latency (generation and cache construction), the
//! transformer's GFLOP/s against a plain f32 matmul of the same shapes, snapshot cost at 1 and
//! 30 chunks, truncate vs replay at a 20-chunk history, and KV bytes per chunk against
//! layers × 2 × tokens × width × 4 B × batch; then the bytes the weights occupy and the
//! process's resident memory (VmRSS, peak VmHWM) at the end. On a GPU (`--device cuda:N`,
//! built with `--features cuda`) it prints the per-chunk latency only, synchronising the
//! device before each clock read.

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use fare_wam::{ActionChunk, ChunkRequest, KvCache, NoiseRng, Preset, TextCond, WorldActionModel};

struct Episode {
    model: WorldActionModel,
    text: TextCond,
    rng: NoiseRng,
    data: NoiseRng,
    first: Tensor,
}

impl Episode {
    fn new(preset: Preset, dev: &Device) -> Result<Self> {
        let dev = dev.clone();
        let model = WorldActionModel::from_preset(preset, 0, &dev)?;
        let mut data = NoiseRng::new(1);
        let td = model.config().text_dim;
        let tl = preset.text_len();
        let cond = data.tensor(&[1, tl, td], &dev)?;
        let uncond = data.tensor(&[1, tl, td], &dev)?;
        let text = model.prepare_text(&cond, Some(&uncond))?;
        let run = model.run_config().clone();
        let first = data.tensor(&[1, 48, 1, run.lat_h, run.lat_w], &dev)?;
        Ok(Episode {
            model,
            text,
            rng: NoiseRng::new(2),
            data,
            first,
        })
    }

    /// One closed-loop chunk; returns (generate s, construct s).
    fn chunk(&mut self, cache: &mut KvCache) -> Result<(f64, f64)> {
        let run = self.model.run_config().clone();
        let noise = self.model.sample_noise(&mut self.rng)?;
        let first = (cache.frame_st_id() == 0).then_some(&self.first);
        let dev = self.first.device().clone();
        dev.synchronize()?;
        let t0 = Instant::now();
        let out = self.model.generate_chunk(
            cache,
            &self.text,
            ChunkRequest {
                first_frame: first,
                noise: &noise,
            },
        )?;
        dev.synchronize()?;
        let generate = t0.elapsed().as_secs_f64();
        let frames = if first.is_some() {
            run.frame_chunk_size - 1
        } else {
            run.frame_chunk_size
        };
        let real = self
            .data
            .tensor(&[1, 48, frames, run.lat_h, run.lat_w], &dev)?;
        let executed = ActionChunk::new(
            out.actions.data.iter().map(|v| v * 0.5).collect(),
            out.actions.steps,
            out.actions.channels,
        )?;
        let t1 = Instant::now();
        self.model
            .construct_cache(cache, &self.text, &real, &executed)?;
        dev.synchronize()?;
        Ok((generate, t1.elapsed().as_secs_f64()))
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Plain f32 matmul throughput for an (m × k) · (k × n) product, best of `reps`, the faster
/// of candle's matmul (gemm with its own threading) and fare-kernels' linear.
fn matmul_gflops(m: usize, k: usize, n: usize, reps: usize) -> Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
    let b = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?;
    let bt = b.t()?;
    let av: Vec<f32> = a.flatten_all()?.to_vec1()?;
    let bv: Vec<f32> = b.flatten_all()?.to_vec1()?;
    let mut out = vec![0f32; m * n];
    let mut best = f64::MAX;
    for _ in 0..reps {
        let t = Instant::now();
        let c = a.matmul(&bt)?;
        std::hint::black_box(&c);
        best = best.min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        fare_kernels::linear(&av, m, k, &bv, None, &mut out).map_err(|e| anyhow::anyhow!("{e}"))?;
        std::hint::black_box(&out);
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (m * k * n) as f64 / best / 1e9)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let chunks: usize = arg("--chunks").map_or(Ok(4), |s| s.parse())?;
    let preset: Preset = arg("--preset").map_or(Ok(Preset::Small), |s| s.parse())?;
    let device_name = arg("--device").unwrap_or_else(|| "cpu".into());
    let device = match device_name.strip_prefix("cuda:") {
        None if device_name == "cpu" => Device::Cpu,
        Some(n) => Device::new_cuda(n.parse()?)?,
        None => anyhow::bail!("--device: expected cpu or cuda:N, got {device_name:?}"),
    };
    if let Some(dir) = arg("--write-checkpoint") {
        // the same weights (seed 0) for `scripts/lingbot_torch.py time --ckpt DIR`
        fare_wam::write_preset_checkpoint(preset, 0, std::path::Path::new(&dir))?;
        println!("wrote {dir}/transformer");
        return Ok(());
    }
    println!(
        "preset {preset:?}, {chunks} chunks, device {device_name}, threads {}",
        candle_core::utils::get_num_threads()
    );

    // 1. per-chunk latency
    let t = Instant::now();
    let mut ep = Episode::new(preset, &device)?;
    println!(
        "weights generated in {:.1} s: {:.2} G parameters",
        t.elapsed().as_secs_f64(),
        ep.model.transformer().parameter_count() as f64 / 1e9
    );
    let mut cache = ep.model.new_cache();
    let mut gens = vec![];
    let mut cons = vec![];
    let mut flops = vec![];
    for c in 0..chunks {
        fare_wam::cpu::profile::take_flops();
        let (g, k) = ep.chunk(&mut cache)?;
        let (fl, fa) = fare_wam::cpu::profile::take_flops();
        println!(
            "chunk {c}: generate {:.0} ms, cache construction {:.0} ms, cache {} tokens, {:.1} GFLOP ({:.0}% attention)",
            g * 1e3,
            k * 1e3,
            cache.len(),
            (fl + fa) as f64 / 1e9,
            100.0 * fa as f64 / (fl + fa).max(1) as f64
        );
        if c > 0 || chunks == 1 {
            gens.push(g);
            cons.push(k);
            flops.push((fl + fa) as f64 / (g + k));
        }
    }
    let gen = median(gens);
    let (prof, passes) = fare_wam::cpu::profile::take();
    if prof.iter().any(|(_, t)| *t > 0.0) {
        println!(
            "per chunk (FARE_WAM_PROFILE): video passes {:.0} ms, action passes {:.0} ms",
            passes[0] * 1e3 / chunks as f64,
            passes[1] * 1e3 / chunks as f64
        );
        let total: f64 = prof.iter().map(|(_, t)| t).sum();
        let line: Vec<String> = prof
            .iter()
            .map(|(k, t)| {
                format!(
                    "{k} {:.0} ms ({:.0}%)",
                    t * 1e3 / chunks as f64,
                    100.0 * t / total
                )
            })
            .collect();
        println!("per chunk (FARE_WAM_PROFILE): {}", line.join(", "));
    }
    println!(
        "median generate {:.1} ms, median construction {:.1} ms",
        gen * 1e3,
        median(cons) * 1e3
    );
    if !device.is_cpu() {
        // What follows compares against CPU matmul and reads the CPU path's counters.
        return Ok(());
    }

    // single passes on the current cache, best of 15 (robust to a busy machine)
    {
        let dev = Device::Cpu;
        let run = ep.model.run_config().clone();
        let td = ep.model.config().text_dim;
        let cond = ep.data.tensor(&[1, preset.text_len(), td], &dev)?;
        let one_row = ep.model.transformer().prepare_text(&cond, None)?;
        let lat = ep
            .data
            .tensor(&[1, 48, run.frame_chunk_size, run.lat_h, run.lat_w], &dev)?;
        let act = ep.data.tensor(
            &[1, 30, run.frame_chunk_size, run.action_per_frame, 1],
            &dev,
        )?;
        let fs = cache.frame_st_id();
        let best = |f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
            let mut b = f64::MAX;
            for _ in 0..15 {
                let t = Instant::now();
                f()?;
                b = b.min(t.elapsed().as_secs_f64());
            }
            Ok(b)
        };
        let show = |label: &str| {
            let (prof, _) = fare_wam::cpu::profile::take();
            if prof.iter().any(|(_, t)| *t > 0.0) {
                let line: Vec<String> = prof
                    .iter()
                    .map(|(k, t)| format!("{k} {:.2}", t * 1e3 / 15.0))
                    .collect();
                println!(
                    "  {label} per pass (ms, FARE_WAM_PROFILE): {}",
                    line.join(", ")
                );
            }
        };
        fare_wam::cpu::profile::take();
        let mut c1 = cache.snapshot();
        let tv = best(&mut || {
            ep.model.forward(
                &mut c1,
                &ep.text,
                fare_wam::Modality::Video,
                &lat,
                500.0,
                fs,
            )?;
            Ok(())
        })?;
        show("video step");
        let mut c2 = cache.snapshot();
        let ta = best(&mut || {
            ep.model.forward(
                &mut c2,
                &one_row,
                fare_wam::Modality::Action,
                &act,
                500.0,
                fs,
            )?;
            Ok(())
        })?;
        show("action step");
        println!(
            "single passes over {} cached tokens (best of 15): video step (2 rows) {:.2} ms, action step (1 row) {:.2} ms",
            cache.len(),
            tv * 1e3,
            ta * 1e3
        );
    }

    // 2. FLOPs executed (counted by the CPU path) against plain matmul throughput
    let cfg = ep.model.config().clone();
    let run = ep.model.run_config().clone();
    let rows_v = 2 * run.video_tokens_per_chunk(&cfg);
    let shapes = [
        (rows_v, cfg.dim(), cfg.dim()),
        (rows_v, cfg.dim(), cfg.ffn_dim),
        (rows_v, cfg.ffn_dim, cfg.dim()),
    ];
    let mut best = 0f64;
    for (m, k, n) in shapes {
        let g = matmul_gflops(m, k, n, 20)?;
        println!("plain matmul {m}x{k} · {k}x{n}: {g:.1} GFLOP/s");
        best = best.max(g);
    }
    let gflops = median(flops) / 1e9;
    println!(
        "chunk (generation + construction): {gflops:.1} GFLOP/s executed = {:.0}% of the best plain matmul ({best:.1} GFLOP/s)",
        100.0 * gflops / best
    );

    // 3. snapshot and truncate/replay on a history built by cache construction alone
    let mut hist = ep.model.new_cache();
    let mut snap_at = vec![];
    let mut at20 = None;
    for c in 0..30 {
        let frames = run.frame_chunk_size;
        let real = ep
            .data
            .tensor(&[1, 48, frames, run.lat_h, run.lat_w], &Device::Cpu)?;
        let steps = frames * run.action_per_frame;
        let ch = ep.model.codec().channels();
        let executed = ActionChunk::new(
            ep.data.normal(steps * ch).iter().map(|v| v * 0.1).collect(),
            steps,
            ch,
        )?;
        ep.model
            .construct_cache(&mut hist, &ep.text, &real, &executed)?;
        if c == 0 || c == 29 {
            snap_at.push(hist.clone());
        }
        if c == 19 {
            at20 = Some(hist.clone());
        }
    }
    for c in &snap_at {
        let n = 100_000;
        let t = Instant::now();
        for _ in 0..n {
            std::hint::black_box(c.snapshot());
        }
        println!(
            "snapshot at {} chunks ({} segments): {:.3} µs",
            c.num_chunks(),
            c.segments().len(),
            t.elapsed().as_secs_f64() / n as f64 * 1e6
        );
    }
    let h20 = at20.expect("built");
    let keep = 10;
    let t = Instant::now();
    let mut tr = h20.snapshot();
    tr.keep_chunks(keep)?;
    let t_trunc = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let re = ep.model.replay(&ep.text, &h20.records()[..keep])?;
    let t_replay = t.elapsed().as_secs_f64();
    println!(
        "20-chunk history, keep {keep}: truncate {:.1} µs, replay {:.1} ms ({} vs {} tokens)",
        t_trunc * 1e6,
        t_replay * 1e3,
        tr.len(),
        re.len()
    );

    // 4. KV bytes per chunk
    let per = h20.bytes() as f64 / h20.num_chunks() as f64;
    let formula = ep.model.kv_bytes_per_chunk() as f64;
    println!(
        "KV bytes per chunk: {:.0} measured, {:.0} formula ({:+.2}%)",
        per,
        formula,
        100.0 * (per / formula - 1.0)
    );

    // 5. memory: the weights as held (one form per backend) and the process at the end
    println!(
        "weights held ({:?} backend): {} bytes",
        ep.model.backend(),
        ep.model.transformer().weight_bytes()
    );
    if let Ok(status) = std::fs::read_to_string("/proc/self/status") {
        for l in status
            .lines()
            .filter(|l| l.starts_with("VmRSS") || l.starts_with("VmHWM"))
        {
            println!("{}", l.split_whitespace().collect::<Vec<_>>().join(" "));
        }
    }
    Ok(())
}
