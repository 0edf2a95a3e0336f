//! The parity runner: runs every case of a fixture folder and reports the error per tensor.
//!
//! A fixture folder (see `crates/fare-wam/tests/fixtures/lingbot-va-tiny/README.md`) has `transformer/`
//! (config + weights), `case_config.json` (run settings) and `cases.safetensors` (inputs and
//! reference outputs): optional single forward passes `fwd.video_*` / `fwd.action_*`, and an
//! episode of chunks `chunkK.*` run closed-loop through the cache. Nothing about the fixture's
//! sizes, guidance or window is assumed: everything comes from its files.
//!
//! In f32 every tensor must agree to [`PARITY_REL_TOLERANCE`]. In bf16 ([`check_parity_as`]
//! with [`Dtype::Bf16`]) the error is judged against the precision itself: the fixture's
//! [`BF16_YARDSTICK_FILE`] holds, per tensor, the error PyTorch's own bf16 run makes against
//! the f32 reference (`scripts/lingbot_torch.py yardstick`), and ours may be at most
//! [`BF16_YARDSTICK_FACTOR`] times it.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::actions::ActionChunk;
use crate::cache::Modality;
use crate::config::{Dtype, RunConfig};
use crate::error::{Result, WamError};
use crate::sampler::ChunkRequest;
use crate::{Backend, ChunkNoise, WorldActionModel};

/// The agreement the fixtures ask for: max |ours − ref| / max |ref|.
pub const PARITY_REL_TOLERANCE: f64 = 1e-4;

/// The file of a fixture folder holding PyTorch's own bf16 error per output tensor.
pub const BF16_YARDSTICK_FILE: &str = "bf16_yardstick.json";

/// How many times PyTorch's bf16 error ours may be, per tensor, in bf16.
pub const BF16_YARDSTICK_FACTOR: f64 = 1.5;

/// `bf16_yardstick.json`: per output tensor, max |torch bf16 − ref| / max |ref|.
#[derive(Debug, Clone, Deserialize)]
pub struct Yardstick {
    /// By fixture tensor name.
    pub tensors: BTreeMap<String, f64>,
}

impl Yardstick {
    /// Reads `dir/bf16_yardstick.json`.
    pub fn load(dir: &Path) -> Result<Yardstick> {
        let path = dir.join(BF16_YARDSTICK_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| WamError::Checkpoint {
            path: path.display().to_string(),
            message: format!(
                "{e} (record it with `scripts/lingbot_torch.py yardstick --fixture {}`)",
                dir.display()
            ),
        })?;
        serde_json::from_str(&text).map_err(|e| {
            WamError::config(path.display().to_string(), "bf16_yardstick", e.to_string())
        })
    }
}

/// Error of one output tensor.
#[derive(Debug, Clone, Serialize)]
pub struct TensorError {
    /// Fixture name of the reference tensor.
    pub name: String,
    /// max |ours − ref|.
    pub max_abs: f64,
    /// max |ours − ref| / max |ref|.
    pub max_rel: f64,
    /// The largest `max_rel` that passes: [`PARITY_REL_TOLERANCE`] in f32,
    /// [`BF16_YARDSTICK_FACTOR`] × PyTorch's bf16 error in bf16.
    pub tolerance: f64,
}

impl TensorError {
    /// Whether the tensor is within its tolerance.
    pub fn passed(&self) -> bool {
        self.max_rel <= self.tolerance
    }
}

/// Errors of every output tensor of a fixture.
#[derive(Debug, Clone, Serialize)]
pub struct ParityReport {
    /// One entry per compared tensor, in run order.
    pub tensors: Vec<TensorError>,
}

impl ParityReport {
    /// The largest relative error.
    pub fn worst_rel(&self) -> f64 {
        self.tensors.iter().map(|t| t.max_rel).fold(0.0, f64::max)
    }

    /// Whether every tensor is within its tolerance.
    pub fn passed(&self) -> bool {
        self.tensors.iter().all(TensorError::passed)
    }
}

/// `case_config.json`: the run settings of a fixture (extra fields are informational).
#[derive(Debug, Clone, Deserialize)]
struct CaseConfig {
    lat_h: usize,
    lat_w: usize,
    frame_chunk_size: usize,
    action_per_frame: usize,
    video_steps: usize,
    action_steps: usize,
    guidance: f64,
    #[serde(default = "one")]
    action_guidance: f64,
    video_shift: f64,
    action_shift: f64,
    attn_window: usize,
    used_action_channel_ids: Vec<usize>,
    norm_q01: Vec<f32>,
    norm_q99: Vec<f32>,
    /// Informational here (the fixture's embeddings carry their length); older fixtures
    /// may leave it out.
    #[serde(default = "default_text_len")]
    text_len: usize,
    #[serde(default)]
    cache_capacity_tokens: Option<usize>,
}

fn one() -> f64 {
    1.0
}

fn default_text_len() -> usize {
    RunConfig::default().text_len
}

impl CaseConfig {
    fn run_config(&self) -> RunConfig {
        RunConfig {
            lat_h: self.lat_h,
            lat_w: self.lat_w,
            frame_chunk_size: self.frame_chunk_size,
            action_per_frame: self.action_per_frame,
            video_steps: self.video_steps,
            video_shift: self.video_shift,
            action_steps: self.action_steps,
            action_shift: self.action_shift,
            guidance: self.guidance,
            action_guidance: self.action_guidance,
            attn_window: self.attn_window,
            used_action_channel_ids: self.used_action_channel_ids.clone(),
            norm_q01: self.norm_q01.clone(),
            norm_q99: self.norm_q99.clone(),
            text_len: self.text_len,
        }
    }
}

/// Relative and absolute max error of `ours` against `reference` (same element count).
pub fn compare(name: &str, ours: &Tensor, reference: &Tensor) -> Result<TensorError> {
    let a: Vec<f32> = ours.flatten_all()?.to_vec1()?;
    let b: Vec<f32> = reference.flatten_all()?.to_vec1()?;
    if a.len() != b.len() {
        return Err(WamError::invalid(
            name,
            format!(
                "ours has {} values ({:?}), the reference {} ({:?})",
                a.len(),
                ours.dims(),
                b.len(),
                reference.dims()
            ),
        ));
    }
    let mut max_abs = 0f64;
    let mut max_ref = 0f64;
    for (x, y) in a.iter().zip(&b) {
        let d = (*x as f64 - *y as f64).abs();
        // NaN must not hide: a NaN difference counts as infinite.
        max_abs = if d.is_nan() {
            f64::INFINITY
        } else {
            max_abs.max(d)
        };
        max_ref = max_ref.max((*y as f64).abs());
    }
    let max_rel = if max_ref > 0.0 {
        max_abs / max_ref
    } else if max_abs == 0.0 {
        0.0
    } else {
        f64::INFINITY
    };
    Ok(TensorError {
        name: name.to_string(),
        max_abs,
        max_rel,
        tolerance: PARITY_REL_TOLERANCE,
    })
}

/// Runs every case of the fixture folder `dir` on the CPU's default backend and reports the
/// error of every output tensor.
pub fn check_parity(dir: &Path) -> Result<ParityReport> {
    check_parity_with(dir, Backend::default_for(&Device::Cpu))
}

/// [`check_parity`] with the model loaded for `backend` (e.g. [`Backend::Candle`], candle's
/// generic ops, instead of the CPU kernels).
pub fn check_parity_with(dir: &Path, backend: Backend) -> Result<ParityReport> {
    check_parity_on(dir, &Device::Cpu, backend)
}

/// [`check_parity`] on `device` (a GPU: `Backend::Candle`, the only backend there), with the
/// fixture's inputs on that device and the comparison in f64 on the host.
pub fn check_parity_on(dir: &Path, device: &Device, backend: Backend) -> Result<ParityReport> {
    check_parity_as(dir, device, backend, Dtype::F32)
}

/// [`check_parity_on`] with the model's weights in `dtype`. In bf16 each tensor's tolerance
/// is [`BF16_YARDSTICK_FACTOR`] × the fixture's [`Yardstick`] (an error when the fixture has
/// none, or misses a tensor).
pub fn check_parity_as(
    dir: &Path,
    device: &Device,
    backend: Backend,
    dtype: Dtype,
) -> Result<ParityReport> {
    let yardstick = match dtype {
        Dtype::F32 => None,
        Dtype::Bf16 => Some(Yardstick::load(dir)?),
    };
    let mut report = run_cases(dir, device, backend, dtype)?;
    if let Some(y) = yardstick {
        for t in &mut report.tensors {
            let torch = y.tensors.get(&t.name).ok_or_else(|| {
                WamError::invalid(
                    BF16_YARDSTICK_FILE,
                    format!("has no entry for `{}`; record it again", t.name),
                )
            })?;
            t.tolerance = BF16_YARDSTICK_FACTOR * torch;
        }
    }
    Ok(report)
}

fn run_cases(dir: &Path, device: &Device, backend: Backend, dtype: Dtype) -> Result<ParityReport> {
    let dev = device.clone();
    let case_path = dir.join("case_config.json");
    let text = std::fs::read_to_string(&case_path).map_err(|e| WamError::Checkpoint {
        path: case_path.display().to_string(),
        message: e.to_string(),
    })?;
    let case: CaseConfig = serde_json::from_str(&text).map_err(|e| {
        WamError::config(
            case_path.display().to_string(),
            "case_config",
            e.to_string(),
        )
    })?;
    let model = WorldActionModel::load_as(
        &dir.join("transformer"),
        case.run_config(),
        &dev,
        backend,
        dtype,
    )?;
    if let Some(cap) = case.cache_capacity_tokens {
        let ours = model.new_cache().capacity();
        if cap != ours {
            return Err(WamError::invalid(
                "cache_capacity_tokens",
                format!("fixture says {cap}, the run config gives {ours}"),
            ));
        }
    }
    let cases_path = dir.join("cases.safetensors");
    let t: HashMap<String, Tensor> = candle_core::safetensors::load(&cases_path, &dev)?;
    let get = |name: &str| -> Result<&Tensor> {
        t.get(name).ok_or_else(|| WamError::MissingTensor {
            name: name.to_string(),
            expected: vec![],
        })
    };
    let scalar = |name: &str| -> Result<f32> { Ok(get(name)?.flatten_all()?.to_vec1::<f32>()?[0]) };
    let uncond = t.get("negative_text_emb");
    let text = model.prepare_text(get("text_emb")?, uncond)?;
    let mut report = ParityReport { tensors: vec![] };

    for (mode, prefix) in [
        (Modality::Video, "fwd.video"),
        (Modality::Action, "fwd.action"),
    ] {
        if !t.contains_key(&format!("{prefix}_in")) {
            continue;
        }
        let mut cache = model.new_cache();
        let out = model.forward(
            &mut cache,
            &text,
            mode,
            get(&format!("{prefix}_in"))?,
            scalar(&format!("{prefix}_t"))?,
            0,
        )?;
        report.tensors.push(compare(
            &format!("{prefix}_out"),
            &out,
            get(&format!("{prefix}_out"))?,
        )?);
    }

    let mut cache = model.new_cache();
    let mut k = 0;
    while t.contains_key(&format!("chunk{k}.noise_video")) {
        let p = format!("chunk{k}.");
        if let Some(fs) = t.get(&format!("{p}frame_st_id")) {
            let fs = fs.flatten_all()?.to_vec1::<f32>()?[0] as usize;
            if fs != cache.frame_st_id() {
                return Err(WamError::invalid(
                    format!("{p}frame_st_id"),
                    format!("fixture says {fs}, the cache is at {}", cache.frame_st_id()),
                ));
            }
        }
        let noise = ChunkNoise {
            video: get(&format!("{p}noise_video"))?.clone(),
            action: get(&format!("{p}noise_action"))?.clone(),
        };
        let init = if cache.frame_st_id() == 0 {
            Some(get("chunk0.init_latent")?)
        } else {
            None
        };
        let out = model.generate_chunk(
            &mut cache,
            &text,
            ChunkRequest {
                first_frame: init,
                noise: &noise,
            },
        )?;
        report.tensors.push(compare(
            &format!("{p}pred_latents"),
            &out.pred_latents,
            get(&format!("{p}pred_latents"))?,
        )?);
        let reference = get(&format!("{p}pred_actions"))?;
        let ours = Tensor::from_vec(out.actions.to_channel_major(), reference.dims(), &dev)?;
        report
            .tensors
            .push(compare(&format!("{p}pred_actions"), &ours, reference)?);

        let executed = get(&format!("{p}executed_actions"))?;
        let dims = executed.dims();
        let channels = dims[0];
        let steps = executed.elem_count() / channels.max(1);
        let executed = ActionChunk::from_channel_major(
            &executed.flatten_all()?.to_vec1::<f32>()?,
            channels,
            steps,
        );
        model.construct_cache(
            &mut cache,
            &text,
            get(&format!("{p}real_latents"))?,
            &executed,
        )?;
        k += 1;
    }
    if report.tensors.is_empty() {
        return Err(WamError::invalid(
            "fixture",
            format!("{} has no fwd.* or chunkK.* cases", cases_path.display()),
        ));
    }
    Ok(report)
}
