//! The model's own costs, on fare-wam directly (no server, no encoders): one closed-loop
//! chunk, single forward passes, FLOPs against plain matmul of the same shapes, KV snapshot,
//! Prefix by truncation against replay, KV bytes per chunk.

use std::time::Instant;

use anyhow::{anyhow, Result};
use candle_core::{Device, Tensor};
use fare_wam::{
    ActionChunk, ChunkRequest, Dtype, KvCache, NoiseRng, Preset, TextCond, WorldActionModel,
};
use serde::Serialize;

use super::median;

/// What [`measure`] found. Times are medians unless named "best".
#[derive(Debug, Clone, Serialize)]
pub struct ModelNumbers {
    /// Chunks run (the first, which builds nothing to attend to, is left out of medians).
    pub chunks: usize,
    /// One closed-loop chunk: generation plus cache construction of the executed chunk.
    pub chunk_ms: f64,
    /// Every chunk's generation plus construction, chunk 0 included, in order (the PyTorch
    /// side, `scripts/lingbot_torch.py time`, reports the mean of these).
    pub chunks_ms: Vec<f64>,
    /// Its generation part.
    pub generate_ms: f64,
    /// Its cache-construction part.
    pub construct_ms: f64,
    /// Best of 15 single video passes (2 rows: conditional and unconditional) on the cache
    /// the chunks left (CPU only).
    pub video_pass_ms: Option<f64>,
    /// Best of 15 single action passes (1 row).
    pub action_pass_ms: Option<f64>,
    /// FLOPs the CPU path counted over a chunk, per second of it.
    pub forward_gflops: Option<f64>,
    /// The best plain f32 matmul of the model's linear shapes (candle's gemm or
    /// fare-kernels' linear, whichever is faster), best of 20.
    pub matmul_gflops: Option<f64>,
    /// `forward_gflops / matmul_gflops`.
    pub forward_efficiency: Option<f64>,
    /// KV snapshot at a 1-chunk history.
    pub snapshot_us_1: Option<f64>,
    /// KV snapshot at a 30-chunk history.
    pub snapshot_us_30: Option<f64>,
    /// Chunks the Prefix below keeps of 20: 10, or the fewest the attention window allows.
    pub prefix_keep_20: Option<usize>,
    /// Prefix at a 20-chunk history keeping `prefix_keep_20`, by truncating the cache.
    pub prefix_truncate_us_20: Option<f64>,
    /// The same prefix rebuilt by replaying cache construction.
    pub prefix_replay_ms_20: Option<f64>,
    /// Cache bytes per chunk, measured on the 20-chunk history.
    pub kv_bytes_per_chunk: Option<f64>,
    /// layers x 2 x tokens x width x element bytes x batch.
    pub kv_bytes_theory: Option<f64>,
    /// Bytes of the transformer's weights as held by the loaded backend.
    pub weight_bytes: u64,
    /// The forward-pass backend the model was loaded for.
    pub backend: String,
    /// Per-chunk time by op when `FARE_WAM_PROFILE=1` (ms), else empty.
    pub profile_ms: Vec<(String, f64)>,
}

/// An episode of random inputs on a preset with random weights (seed 0, as
/// `fare init-tiny` and `scripts/lingbot_torch.py time` use).
struct Episode {
    model: WorldActionModel,
    text: TextCond,
    rng: NoiseRng,
    data: NoiseRng,
    first: Tensor,
}

impl Episode {
    fn new(preset: Preset, dev: &Device, dtype: Dtype) -> Result<Self> {
        let model = WorldActionModel::from_preset_as(preset, 0, dev, dtype)?;
        let mut data = NoiseRng::new(1);
        let td = model.config().text_dim;
        let tl = preset.text_len();
        let cond = data.tensor(&[1, tl, td], dev)?;
        let uncond = data.tensor(&[1, tl, td], dev)?;
        let text = model.prepare_text(&cond, Some(&uncond))?;
        let run = model.run_config().clone();
        let first = data.tensor(&[1, 48, 1, run.lat_h, run.lat_w], dev)?;
        Ok(Episode {
            model,
            text,
            rng: NoiseRng::new(2),
            data,
            first,
        })
    }

    /// One closed-loop chunk; returns (generate s, construct s), the device synchronised
    /// before each clock read.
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

/// Plain f32 matmul throughput for an (m x k) . (k x n) product, best of `reps`, the faster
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
        fare_kernels::linear(&av, m, k, &bv, None, &mut out, fare_kernels::Tile::Auto)
            .map_err(|e| anyhow!("{e}"))?;
        std::hint::black_box(&out);
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (m * k * n) as f64 / best / 1e9)
}

/// Best of `n` runs of `f`, in seconds.
fn best_of(n: usize, f: &mut dyn FnMut() -> Result<()>) -> Result<f64> {
    let mut b = f64::MAX;
    for _ in 0..n {
        let t = Instant::now();
        f()?;
        b = b.min(t.elapsed().as_secs_f64());
    }
    Ok(b)
}

/// Runs `chunks` closed-loop chunks of `preset` on `device`, then (on the CPU) the single
/// passes, the FLOP rate against plain matmul, snapshots, truncate against replay and the
/// KV bytes. On a GPU only the chunk latency is measured (the rest compares against CPU
/// matmul or reads the CPU path's counters).
pub fn measure(
    preset: Preset,
    device: &Device,
    chunks: usize,
    dtype: Dtype,
) -> Result<ModelNumbers> {
    let chunks = chunks.max(2);
    let mut ep = Episode::new(preset, device, dtype)?;
    let mut cache = ep.model.new_cache();
    let (mut gens, mut cons, mut flops, mut every) = (vec![], vec![], vec![], vec![]);
    fare_wam::cpu::profile::take();
    for c in 0..chunks {
        fare_wam::cpu::profile::take_flops();
        let (g, k) = ep.chunk(&mut cache)?;
        let (fl, fa) = fare_wam::cpu::profile::take_flops();
        every.push((g + k) * 1e3);
        if c > 0 {
            gens.push(g);
            cons.push(k);
            flops.push((fl + fa) as f64 / (g + k));
        }
    }
    let (prof, _) = fare_wam::cpu::profile::take();
    let profile_ms = prof
        .iter()
        .filter(|(_, t)| *t > 0.0)
        .map(|(k, t)| (k.to_string(), t * 1e3 / chunks as f64))
        .collect();
    let (generate, construct) = (median(gens.clone()), median(cons.clone()));
    let chunk = median(gens.iter().zip(&cons).map(|(g, k)| g + k).collect());
    let mut n = ModelNumbers {
        chunks,
        chunk_ms: chunk * 1e3,
        chunks_ms: every,
        generate_ms: generate * 1e3,
        construct_ms: construct * 1e3,
        video_pass_ms: None,
        action_pass_ms: None,
        forward_gflops: None,
        matmul_gflops: None,
        forward_efficiency: None,
        snapshot_us_1: None,
        snapshot_us_30: None,
        prefix_keep_20: None,
        prefix_truncate_us_20: None,
        prefix_replay_ms_20: None,
        kv_bytes_per_chunk: None,
        kv_bytes_theory: None,
        weight_bytes: ep.model.transformer().weight_bytes() as u64,
        backend: format!("{:?}", ep.model.backend()),
        profile_ms,
    };
    if !device.is_cpu() {
        return Ok(n);
    }
    let dev = Device::Cpu;
    let run = ep.model.run_config().clone();
    let cfg = ep.model.config().clone();

    // single passes on the cache the chunks left
    let cond = ep
        .data
        .tensor(&[1, preset.text_len(), cfg.text_dim], &dev)?;
    let one_row = ep.model.transformer().prepare_text(&cond, None)?;
    let lat = ep
        .data
        .tensor(&[1, 48, run.frame_chunk_size, run.lat_h, run.lat_w], &dev)?;
    let act = ep.data.tensor(
        &[1, 30, run.frame_chunk_size, run.action_per_frame, 1],
        &dev,
    )?;
    let fs = cache.frame_st_id();
    let mut c1 = cache.snapshot();
    let video = best_of(15, &mut || {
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
    let mut c2 = cache.snapshot();
    let action = best_of(15, &mut || {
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
    n.video_pass_ms = Some(video * 1e3);
    n.action_pass_ms = Some(action * 1e3);

    // FLOPs executed against plain matmul of the linears' shapes
    let rows = 2 * run.video_tokens_per_chunk(&cfg);
    let mut best = 0f64;
    for (m, k, nn) in [
        (rows, cfg.dim(), cfg.dim()),
        (rows, cfg.dim(), cfg.ffn_dim),
        (rows, cfg.ffn_dim, cfg.dim()),
    ] {
        best = best.max(matmul_gflops(m, k, nn, 20)?);
    }
    let gflops = median(flops) / 1e9;
    n.forward_gflops = Some(gflops);
    n.matmul_gflops = Some(best);
    n.forward_efficiency = Some(gflops / best);

    // snapshot, truncate and replay on a history built by cache construction alone
    let mut hist = ep.model.new_cache();
    let (mut at1, mut at20, mut at30) = (None, None, None);
    for c in 0..30 {
        let frames = run.frame_chunk_size;
        let real = ep
            .data
            .tensor(&[1, 48, frames, run.lat_h, run.lat_w], &dev)?;
        let steps = frames * run.action_per_frame;
        let ch = ep.model.codec().channels();
        let executed = ActionChunk::new(
            ep.data.normal(steps * ch).iter().map(|v| v * 0.1).collect(),
            steps,
            ch,
        )?;
        ep.model
            .construct_cache(&mut hist, &ep.text, &real, &executed)?;
        match c {
            0 => at1 = Some(hist.clone()),
            19 => at20 = Some(hist.clone()),
            29 => at30 = Some(hist.clone()),
            _ => {}
        }
    }
    let snapshot_us = |c: &KvCache| {
        let reps = 100_000;
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(c.snapshot());
        }
        t.elapsed().as_secs_f64() / reps as f64 * 1e6
    };
    let (at1, at20, at30) = (
        at1.expect("built"),
        at20.expect("built"),
        at30.expect("built"),
    );
    n.snapshot_us_1 = Some(snapshot_us(&at1));
    n.snapshot_us_30 = Some(snapshot_us(&at30));
    // Keep 10 of 20, or the fewest a short attention window still allows (a cache that
    // evicted chunks can be truncated exactly only after them); none: both stay null.
    if let Some(keep) = (10..20).find(|&k| at20.truncation_is_exact(k - 1)) {
        n.prefix_keep_20 = Some(keep);
        let trunc = best_of(5, &mut || {
            let mut tr = at20.snapshot();
            tr.keep_chunks(keep)?;
            std::hint::black_box(&tr);
            Ok(())
        })?;
        let replay = best_of(3, &mut || {
            std::hint::black_box(ep.model.replay(&ep.text, &at20.records()[..keep])?);
            Ok(())
        })?;
        n.prefix_truncate_us_20 = Some(trunc * 1e6);
        n.prefix_replay_ms_20 = Some(replay * 1e3);
    }
    n.kv_bytes_per_chunk = Some(at20.bytes() as f64 / at20.num_chunks() as f64);
    n.kv_bytes_theory = Some(ep.model.kv_bytes_per_chunk() as f64);
    Ok(n)
}
