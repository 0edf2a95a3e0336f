//! `fare bench`: what one chunk, one step and one recovery cost on this machine, in one run,
//! as a table or as JSON (`--json`, the keys of `docs/results/performance.md`).
//!
//! Two halves, each on the real path:
//! - [`model`]: fare-wam alone on a preset with random weights (seed 0): a closed-loop chunk,
//!   single passes, FLOPs against plain matmul, KV snapshot, Prefix by truncation against
//!   replay, KV bytes;
//! - [`session`]: `fare serve`'s engine, controller, progress sources and session actors in
//!   this process: steps with FaRe off, on, over gRPC, and a recovery step against its parts
//!   timed alone.
//!
//! Then the machine (cores, CPU, the ISA extensions found, threads) and the process's
//! resident memory at the end.

pub mod model;
pub mod session;

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use fare_server::config::{Config, ServeArgs};
use serde::Serialize;

use crate::tools::{BENCH_TOML, TINY_TOML};

/// `fare bench`'s arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Model preset (random weights): tiny, small (the embedded default) or bench. On a GPU,
    /// also full (the released LingBot-VA's sizes; chunk latency only).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// The transformer's number format (model.dtype): f32 or bf16. On the CPU bf16 halves
    /// the weights' and the KV cache's memory and stream; the arithmetic stays f32 (no bf16
    /// dot-product kernels yet, see docs/results/performance.md).
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// `cpu` or `cuda:N` (a binary built with `--features cuda`). On a GPU the model half
    /// measures the chunk latency only (the rest compares against CPU matmul or reads the CPU
    /// path's counters); the server half runs as on the CPU.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Closed-loop chunks of the model half (the first is left out of the medians).
    #[arg(long, default_value_t = 6)]
    pub chunks: usize,
    /// Steps of each session of the server half (the first two are left out of the medians).
    #[arg(long, default_value_t = 12)]
    pub steps: usize,
    /// The server half's config instead of the preset's (e.g. a checkpoint's fare.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Skip the server half.
    #[arg(long)]
    pub model_only: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The machine the numbers come from.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// Logical cores this process may use.
    pub cores: usize,
    /// `model name` of /proc/cpuinfo.
    pub cpu: String,
    /// The SIMD and matrix extensions found (of avx2, fma, avx512f, avx512_bf16, amx_tile,
    /// amx_bf16), from /proc/cpuinfo's flags.
    pub isa: Vec<String>,
    /// The instruction set fare-kernels' CPU kernels run on (`scalar`, `avx2` or `avx512`): the
    /// best of `isa` they are built for, capped by `FARE_KERNELS_ISA` where that is set.
    pub kernels_isa: String,
    /// Threads of candle's and fare-kernels' pools.
    pub threads: usize,
}

impl Machine {
    /// This machine.
    pub fn here() -> Machine {
        let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |name: &str| {
            info.lines()
                .find(|l| l.starts_with(name))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
                .unwrap_or_default()
        };
        let flags = field("flags");
        let flags: Vec<&str> = flags.split_whitespace().collect();
        Machine {
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            cpu: field("model name"),
            isa: [
                "avx2",
                "fma",
                "avx512f",
                "avx512_bf16",
                "amx_tile",
                "amx_bf16",
            ]
            .into_iter()
            .filter(|f| flags.contains(f))
            .map(str::to_owned)
            .collect(),
            kernels_isa: fare_kernels::Isa::active().name().to_owned(),
            threads: candle_core::utils::get_num_threads(),
        }
    }
}

/// Everything `fare bench` measured: the JSON document of `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Where.
    pub machine: Machine,
    /// The preset.
    pub preset: String,
    /// The precision.
    pub dtype: String,
    /// The device.
    pub device: String,
    /// fare-wam alone.
    #[serde(flatten)]
    pub model: model::ModelNumbers,
    /// The server's path (absent with `--model-only`).
    #[serde(flatten)]
    pub session: Option<session::SessionNumbers>,
    /// Resident memory at the end (VmRSS), MiB.
    pub rss_mb: Option<f64>,
    /// Peak resident memory (VmHWM), MiB.
    pub peak_rss_mb: Option<f64>,
}

/// `value kB` of a /proc/self/status line, in MiB.
fn status_mib(key: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The median (nearest rank, as bench-effect's statistics); 0 for none.
pub(crate) fn median(v: Vec<f64>) -> f64 {
    crate::stats::quantile(&v, 0.5)
}

/// The server half's config: `--config`, else the preset's own run settings (the embedded
/// default for small, `config/tiny.toml`, `config/bench.toml`).
fn session_config(a: &BenchArgs, dtype: fare_wam::Dtype) -> Result<Config> {
    let args = ServeArgs::default();
    let mut cfg = match (&a.config, a.preset.as_str()) {
        (Some(path), _) => Config::layered(Some(path), &args)?,
        (None, "small") => Config::embedded()?,
        (None, "tiny") => Config::from_layers(Some(("tiny.toml", TINY_TOML)), &args)?,
        (None, "bench") => Config::from_layers(Some(("bench.toml", BENCH_TOML)), &args)?,
        (None, other) => bail!("--preset {other}: the server half runs tiny, small or bench"),
    };
    cfg.model.device = a.device.clone();
    cfg.model.dtype = dtype;
    Ok(cfg)
}

/// Runs the benchmark.
pub async fn run(a: &BenchArgs) -> Result<Report> {
    let dtype: fare_wam::Dtype = a.dtype.parse().context("--dtype")?;
    let preset: fare_wam::Preset = a.preset.parse().map_err(anyhow::Error::msg)?;
    let device = fare_episode::device(&a.device).context("--device")?;
    let session_cfg = if a.model_only {
        None
    } else {
        Some(session_config(a, dtype)?)
    };
    let chunks = a.chunks;
    let model = tokio::task::spawn_blocking(move || model::measure(preset, &device, chunks, dtype))
        .await
        .context("the model half panicked")??;
    let session = match session_cfg {
        Some(cfg) => Some(session::measure(cfg, a.steps).await?),
        None => None,
    };
    Ok(Report {
        machine: Machine::here(),
        preset: a.preset.clone(),
        dtype: a.dtype.clone(),
        device: a.device.clone(),
        model,
        session,
        rss_mb: status_mib("VmRSS"),
        peak_rss_mb: status_mib("VmHWM"),
    })
}

/// The report as a two-column table.
pub fn table(r: &Report) -> String {
    let mut out = format!(
        "fare bench: preset {}, {} on {}, {} cores ({}), {} threads, ISA [{}], kernels {}\n",
        r.preset,
        r.dtype,
        r.device,
        r.machine.cores,
        r.machine.cpu,
        r.machine.threads,
        r.machine.isa.join(" "),
        r.machine.kernels_isa
    );
    let value = serde_json::to_value(r).unwrap_or_default();
    let Some(map) = value.as_object() else {
        return out;
    };
    for (k, v) in map {
        if matches!(k.as_str(), "machine" | "preset" | "dtype" | "device") {
            continue;
        }
        let shown = match v {
            serde_json::Value::Number(n) => match n.as_f64() {
                Some(x) if x.fract() != 0.0 => format!("{x:.3}"),
                _ => n.to_string(),
            },
            serde_json::Value::Null => "-".into(),
            other => other.to_string(),
        };
        out.push_str(&format!("{k:<24} {shown}\n"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The whole benchmark on the bench preset (random weights): every key of the JSON is there, the ratios
    /// are positive and finite, and the recovery session did trigger.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn bench_preset_measures_every_key() {
        let args = BenchArgs {
            preset: "bench".into(),
            dtype: "f32".into(),
            device: "cpu".into(),
            chunks: 3,
            steps: 8,
            config: None,
            model_only: false,
            json: true,
        };
        let r = run(&args).await.unwrap();
        let v = serde_json::to_value(&r).unwrap();
        for key in [
            "chunk_ms",
            "fare_step_ms",
            "base_step_ms",
            "fare_overhead_ratio",
            "recovery_step_ms",
            "recovery_work_ratio",
            "prefix_truncate_us_20",
            "prefix_replay_ms_20",
            "snapshot_us_1",
            "snapshot_us_30",
            "forward_gflops",
            "matmul_gflops",
            "forward_efficiency",
            "kv_bytes_per_chunk",
            "kv_bytes_theory",
            "grpc_overhead_ratio",
            "rss_mb",
        ] {
            let x = v[key]
                .as_f64()
                .unwrap_or_else(|| panic!("{key} missing: {v}"));
            assert!(x.is_finite() && x > 0.0, "{key} = {x}");
        }
        assert!(v["machine"]["cores"].as_u64().unwrap() >= 1);
        let kernels = v["machine"]["kernels_isa"].as_str().unwrap();
        assert_eq!(
            fare_kernels::Isa::parse(kernels),
            Some(fare_kernels::Isa::active()),
            "{kernels}"
        );
        let s = r.session.as_ref().unwrap();
        assert!(s.recovery_steps > 0, "the stalling session never triggered");
        assert!(!s.recovery_hypotheses.is_empty());
        // The cache holds at least what the formula says, and little more (the packed K/V
        // layout's padding: 5% on this preset's short rows, under 0.1% on small's).
        let (kv, theory) = (
            r.model.kv_bytes_per_chunk.unwrap(),
            r.model.kv_bytes_theory.unwrap(),
        );
        assert!(kv >= theory && kv < 1.1 * theory, "{kv} against {theory}");
        assert_eq!(r.model.prefix_keep_20, Some(10));
        assert!(table(&r).contains("recovery_work_ratio"));
    }

    /// The model half in bf16 holds its linear layers in half the bytes of f32; an unknown
    /// dtype is refused by name.
    #[tokio::test]
    async fn bf16_halves_the_weights_and_unknown_dtypes_are_refused() {
        let args = |dtype: &str| BenchArgs {
            preset: "tiny".into(),
            dtype: dtype.into(),
            device: "cpu".into(),
            chunks: 2,
            steps: 4,
            config: None,
            model_only: true,
            json: false,
        };
        let f32 = run(&args("f32")).await.unwrap().model.weight_bytes;
        let bf16 = run(&args("bf16")).await.unwrap();
        assert_eq!(bf16.dtype, "bf16");
        let ratio = bf16.model.weight_bytes as f64 / f32 as f64;
        assert!(
            ratio > 0.45 && ratio < 0.6,
            "bf16 / f32 weight bytes {ratio}"
        );
        assert!(bf16.model.chunk_ms > 0.0);
        let e = format!("{:#}", run(&args("f16")).await.unwrap_err());
        assert!(e.contains("--dtype") && e.contains("f16"), "{e}");
    }
}
