//! The learned hop-progress model (`fare-grm`) from the command line: `fare-lab progress-serve`
//! serves it over the OpenAI-compatible API fare's `openai` progress backend calls (the way
//! vLLM serves Robo-Dopamine GRM), and `fare-lab progress-eval` measures it on a
//! `fare-lab progress-data` folder of held-out seeds.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use fare_grm::{GrmModel, ServeOptions};
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// The committed model, relative to the repository root.
pub const DEFAULT_GRM_DIR: &str = "models/grm-sim";

/// The committed model's folder in this source tree.
pub fn default_grm_dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/grm-sim"))
}

/// `fare-lab progress-serve` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ProgressServeArgs {
    /// The model folder (config.json, model.safetensors); default: the committed one.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8000")]
    pub bind: SocketAddr,
    /// The model id requests must name (the `model` of fare's `[progress.openai]`).
    #[arg(long, default_value = fare_grm::server::DEFAULT_MODEL_ID)]
    pub model_id: String,
    /// Largest request body accepted (bytes).
    #[arg(long, default_value_t = fare_grm::server::DEFAULT_MAX_REQUEST_BYTES)]
    pub max_request_bytes: usize,
    /// Inferences at once.
    #[arg(long, default_value_t = fare_grm::server::DEFAULT_MAX_CONCURRENCY)]
    pub max_concurrency: usize,
}

/// Serves the model until Ctrl-C.
pub async fn serve(args: &ProgressServeArgs) -> Result<()> {
    let dir = args.model.clone().unwrap_or_else(default_grm_dir);
    let model =
        Arc::new(GrmModel::load(&dir).with_context(|| format!("--model {}", dir.display()))?);
    let listener = tokio::net::TcpListener::bind(args.bind)
        .await
        .with_context(|| format!("--bind {}", args.bind))?;
    eprintln!(
        "serving {} as {:?} on http://{}/v1 (Ctrl-C stops)",
        dir.display(),
        args.model_id,
        listener.local_addr()?
    );
    let opts = ServeOptions {
        model_id: args.model_id.clone(),
        max_request_bytes: args.max_request_bytes,
        max_concurrency: args.max_concurrency,
    };
    fare_grm::serve(model, opts, listener, async {
        let _ = tokio::signal::ctrl_c().await;
    })
    .await
    .context("serving")
}

/// `fare-lab progress-eval` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ProgressEvalArgs {
    /// A `fare-lab progress-data` folder (held-out seeds).
    #[arg(long)]
    pub data: PathBuf,
    /// The model folder; default: the committed one.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Deserialize)]
struct Meta {
    views: Vec<[u32; 2]>,
    frame_bytes: usize,
    seeds: [u64; 2],
}

#[derive(Deserialize)]
struct FrameRec {
    reference: usize,
}

#[derive(Deserialize)]
struct HopRec {
    before: usize,
    after: usize,
    true_hop: f32,
    kind: String,
    source: String,
    #[serde(default)]
    revision: Option<String>,
}

/// Accuracy on one group of hops.
#[derive(Debug, Clone, Serialize)]
pub struct HopAccuracy {
    /// Hops.
    pub hops: usize,
    /// Pearson correlation of the predicted with the true hop.
    pub pearson_r: f64,
    /// Of the hops with |true hop| > 0.05, the share whose sign the model has right.
    pub sign_right: f64,
    /// How many hops that share is over.
    pub signed_hops: usize,
    /// Mean absolute error of the hop.
    pub mae: f64,
}

/// What `fare-lab progress-eval` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// The model folder.
    pub model: String,
    /// The data folder.
    pub data: String,
    /// Its seed range.
    pub seeds: [u64; 2],
    /// Per group: `real`, `imagined`, and `kind/source` or `imagined/revision` splits.
    pub groups: BTreeMap<String, HopAccuracy>,
    /// Mean wall time of one hop (batch-2 forward) in this process, in ms.
    pub ms_per_hop: f64,
}

/// Pearson's r (0 when a side has no variance).
pub fn pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len()) as f64;
    if n < 2.0 {
        return 0.0;
    }
    let mx = x.iter().sum::<f64>() / n;
    let my = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    if sxx <= 0.0 || syy <= 0.0 {
        0.0
    } else {
        sxy / (sxx * syy).sqrt()
    }
}

fn accuracy(pairs: &[(f64, f64)]) -> HopAccuracy {
    let (p, t): (Vec<f64>, Vec<f64>) = pairs.iter().copied().unzip();
    let signed: Vec<&(f64, f64)> = pairs.iter().filter(|(_, t)| t.abs() > 0.05).collect();
    let right = signed
        .iter()
        .filter(|(p, t)| p.signum() == t.signum() && *p != 0.0)
        .count();
    HopAccuracy {
        hops: pairs.len(),
        pearson_r: pearson(&p, &t),
        sign_right: if signed.is_empty() {
            f64::NAN
        } else {
            right as f64 / signed.len() as f64
        },
        signed_hops: signed.len(),
        mae: pairs.iter().map(|(p, t)| (p - t).abs()).sum::<f64>() / pairs.len().max(1) as f64,
    }
}

/// The training seeds a model folder records (`stats.json`: `data.seeds`, a half-open range).
fn trained_seeds(dir: &Path) -> Option<[u64; 2]> {
    let text = std::fs::read_to_string(dir.join("stats.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let s = v.get("data")?.get("seeds")?.as_array()?;
    Some([s.first()?.as_u64()?, s.get(1)?.as_u64()?])
}

/// Scores every hop of the data folder.
pub fn eval(args: &ProgressEvalArgs) -> Result<EvalReport> {
    let dir = args.model.clone().unwrap_or_else(default_grm_dir);
    let model = GrmModel::load(&dir).with_context(|| format!("--model {}", dir.display()))?;
    let read = |name: &str| -> Result<String> {
        let p = args.data.join(name);
        std::fs::read_to_string(&p).with_context(|| format!("--data: reading {}", p.display()))
    };
    let meta: Meta = serde_json::from_str(&read("meta.json")?).context("--data: meta.json")?;
    if let Some([lo, hi]) = trained_seeds(&dir) {
        if meta.seeds[0] < hi && lo < meta.seeds[1] {
            bail!(
                "--data: seeds {}..{} overlap the model's training seeds {lo}..{hi}",
                meta.seeds[0],
                meta.seeds[1]
            );
        }
    }
    if meta.views.len() != 3 {
        bail!(
            "--data: meta.json has {} views, expected 3",
            meta.views.len()
        );
    }
    let bin_path = args.data.join("frames.bin");
    let bin =
        std::fs::read(&bin_path).with_context(|| format!("reading {}", bin_path.display()))?;
    let frames: Vec<FrameRec> = read("frames.jsonl")?
        .lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("frames.jsonl line {}", i + 1))
        })
        .collect::<Result<_>>()?;
    if bin.len() != frames.len() * meta.frame_bytes {
        bail!(
            "--data: frames.bin holds {} bytes, {} frames of {} expected",
            bin.len(),
            frames.len(),
            meta.frame_bytes
        );
    }
    let views_of = |i: usize| -> Result<[RgbImage; 3]> {
        let mut off = i * meta.frame_bytes;
        let mut out = Vec::with_capacity(3);
        for [h, w] in &meta.views {
            let n = (h * w * 3) as usize;
            let img = RgbImage::from_raw(*w, *h, bin[off..off + n].to_vec())
                .context("a frame of the wrong size")?;
            out.push(img);
            off += n;
        }
        out.try_into()
            .map_err(|_| anyhow::anyhow!("three views expected"))
    };
    let hops: Vec<HopRec> = read("hops.jsonl")?
        .lines()
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("hops.jsonl line {}", i + 1)))
        .collect::<Result<_>>()?;
    let mut groups: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let mut spent = 0.0;
    for (i, h) in hops.iter().enumerate() {
        let (Some(b), Some(a)) = (frames.get(h.before), frames.get(h.after)) else {
            bail!("hops.jsonl line {}: a frame index out of range", i + 1);
        };
        debug_assert_eq!(b.reference, a.reference);
        let reference = views_of(b.reference)?;
        let before = views_of(h.before)?;
        let after = views_of(h.after)?;
        let t0 = Instant::now();
        let est = model.hop(&reference[0], &before, &after)?;
        spent += t0.elapsed().as_secs_f64();
        let pair = (est.hop, f64::from(h.true_hop));
        groups.entry(h.kind.clone()).or_default().push(pair);
        groups
            .entry(format!("{}/{}", h.kind, h.source))
            .or_default()
            .push(pair);
        if let Some(r) = &h.revision {
            groups
                .entry(format!("{}/{r}", h.kind))
                .or_default()
                .push(pair);
        }
    }
    if hops.is_empty() {
        bail!("--data: no hops");
    }
    Ok(EvalReport {
        model: dir.display().to_string(),
        data: args.data.display().to_string(),
        seeds: meta.seeds,
        groups: groups
            .iter()
            .map(|(k, v)| (k.clone(), accuracy(v)))
            .collect(),
        ms_per_hop: spent * 1e3 / hops.len() as f64,
    })
}

/// The report as a table.
pub fn table(r: &EvalReport) -> String {
    let mut s = format!(
        "model {} on {} (seeds {}..{}), {:.2} ms per hop\n\n| hops | n | Pearson r | sign right (|hop| > 0.05) | MAE |\n|---|---|---|---|---|\n",
        r.model, r.data, r.seeds[0], r.seeds[1], r.ms_per_hop
    );
    for (k, a) in &r.groups {
        s.push_str(&format!(
            "| {k} | {} | {:.3} | {:.1}% of {} | {:.3} |\n",
            a.hops,
            a.pearson_r,
            100.0 * a.sign_right,
            a.signed_hops,
            a.mae
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pearson_and_signs() {
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]) - 1.0).abs() < 1e-12);
        assert!((pearson(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        assert_eq!(pearson(&[1.0, 1.0], &[1.0, 2.0]), 0.0);
        let a = accuracy(&[(0.1, 0.2), (-0.1, 0.3), (0.0, 0.01), (-0.2, -0.4)]);
        assert_eq!(a.signed_hops, 3);
        assert!((a.sign_right - 2.0 / 3.0).abs() < 1e-12);
    }
}
