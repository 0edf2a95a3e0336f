//! The training dataset: successful expert episodes on disk (format in `docs/dataset.md`).
//!
//! A directory with `meta.json` and one `ep_NNNNN.safetensors` per episode holding
//! `view_top`, `view_left`, `view_right` (u8 `[K, H, W, 3]`), `actions` (f32 `[T, 16]`),
//! `phase` (u8 `[T]`) and `progress` (f32 `[K]`). `meta.json` is rewritten (atomically)
//! after every episode, so an interrupted recording leaves a consistent dataset.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::episode::{Episode, EpisodeConfig};
use crate::render::CAMERA_NAMES;

/// The tensor names of the views, in camera order.
pub const VIEW_TENSORS: [&str; 3] = ["view_top", "view_left", "view_right"];
/// Version of this on-disk format (in `meta.json`'s `fare_sim.format`).
pub const FORMAT_VERSION: u32 = 1;
/// The one key of an episode file's safetensors metadata: [`EpisodeInfo`] as JSON.
pub const METADATA_KEY: &str = "fare_sim";

/// Per-episode facts in the safetensors metadata (key [`METADATA_KEY`], JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    /// `fare-sim/<FORMAT_VERSION>`.
    pub format: String,
    /// The episode seed.
    pub seed: u64,
    /// The step during which the block first came to rest on the pad.
    pub success_step: Option<u64>,
    /// The episode log: grasps, releases, injected failures, success, with their steps.
    pub events: Vec<crate::failure::Event>,
    /// Whether the working arm started from a displaced pose (absent in files written
    /// before the field existed: false).
    #[serde(default)]
    pub displaced_start: bool,
    /// The DART-style pushes of a perturbed episode (absent in files written before the
    /// field existed, and when there were none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pushes: Vec<crate::episode::Push>,
}

/// A camera in `meta.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraMeta {
    /// Server camera name (`cam_high`, `cam_left_wrist`, `cam_right_wrist`).
    pub name: String,
    /// Pixels.
    pub height: u32,
    /// Pixels.
    pub width: u32,
}

/// An episode in `meta.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// File name inside the directory.
    pub file: String,
    /// Executed steps T.
    pub steps: u64,
    /// Keyframes K = 1 + T / keyframe_every.
    pub keyframes: u64,
    /// Always true (only successful episodes are recorded).
    pub success: bool,
    /// The episode seed.
    pub seed: u64,
}

/// What produced the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimMeta {
    /// fare-sim's crate version.
    pub version: String,
    /// [`FORMAT_VERSION`].
    pub format: u32,
    /// The episode configuration (cameras, cadence, failures, expert noise).
    pub config: EpisodeConfig,
    /// The first seed tried.
    pub first_seed: u64,
    /// Seeds tried so far (successful or not).
    pub attempted: u64,
}

/// `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    /// The task instruction.
    pub instruction: String,
    /// Cameras in view order (`view_top`, `view_left`, `view_right`).
    pub cameras: Vec<CameraMeta>,
    /// Channels per action step (16: the RoboTwin layout).
    pub action_channels: u32,
    /// Actions per latent frame.
    pub action_per_frame: u32,
    /// Executed steps per keyframe.
    pub keyframe_every: u32,
    /// The episodes, in recording order.
    pub episodes: Vec<EpisodeMeta>,
    /// Version and configuration of the simulator.
    pub fare_sim: SimMeta,
}

/// A dataset error.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// File-system trouble.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A malformed file.
    #[error("{path}: {msg}")]
    Format {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A value the dataset does not take (nothing was written).
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_owned(),
        source,
    }
}

fn format_err(path: &Path, msg: impl Into<String>) -> DatasetError {
    DatasetError::Format {
        path: path.to_owned(),
        msg: msg.into(),
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Records episodes into a directory.
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    meta: Meta,
}

impl DatasetWriter {
    /// Starts a dataset in `dir` (created if missing; it must be empty).
    pub fn create(
        dir: &Path,
        instruction: &str,
        config: &EpisodeConfig,
        first_seed: u64,
    ) -> Result<Self, DatasetError> {
        config.validate().map_err(DatasetError::Invalid)?;
        let cams = config.cameras.ok_or_else(|| {
            DatasetError::Invalid("cameras: a dataset needs rendered views".into())
        })?;
        if let Ok(mut entries) = std::fs::read_dir(dir) {
            if entries.next().is_some() {
                return Err(DatasetError::Invalid(format!(
                    "{} is not empty; a dataset goes into a new or empty directory",
                    dir.display()
                )));
            }
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let meta = Meta {
            instruction: instruction.to_owned(),
            cameras: CAMERA_NAMES
                .iter()
                .zip(cams.sizes())
                .map(|(n, (h, w))| CameraMeta {
                    name: (*n).to_owned(),
                    height: h,
                    width: w,
                })
                .collect(),
            action_channels: crate::world::ROBOTWIN_CHANNELS as u32,
            action_per_frame: config.action_per_frame,
            keyframe_every: config.keyframe_every,
            episodes: Vec::new(),
            fare_sim: SimMeta {
                version: env!("CARGO_PKG_VERSION").to_owned(),
                format: FORMAT_VERSION,
                config: config.clone(),
                first_seed,
                attempted: 0,
            },
        };
        let w = Self {
            dir: dir.to_owned(),
            meta,
        };
        w.write_meta()?;
        Ok(w)
    }

    /// The metadata so far.
    pub fn meta(&self) -> &Meta {
        &self.meta
    }

    fn write_meta(&self) -> Result<(), DatasetError> {
        let json = serde_json::to_vec_pretty(&self.meta)
            .map_err(|e| DatasetError::Invalid(format!("meta.json cannot be serialised: {e}")))?;
        write_atomic(&self.dir.join("meta.json"), &json)
    }

    /// Counts a seed tried that produced no episode (an unsuccessful one).
    pub fn skip(&mut self) -> Result<(), DatasetError> {
        self.meta.fare_sim.attempted += 1;
        self.write_meta()
    }

    /// Writes one successful episode; an unsuccessful one, or one whose shapes do not
    /// match the dataset, is refused and nothing is written.
    pub fn add(&mut self, ep: &Episode) -> Result<&EpisodeMeta, DatasetError> {
        let seed = ep.seed;
        if !ep.success() {
            return Err(DatasetError::Invalid(format!(
                "episode {seed}: not successful; the dataset holds successful episodes only"
            )));
        }
        let (t, k) = (ep.steps(), ep.keyframes());
        let ke = self.meta.keyframe_every as usize;
        let ch = self.meta.action_channels as usize;
        if ep.channels != ch || ep.actions.len() != t * ch {
            return Err(DatasetError::Invalid(format!(
                "episode {seed}: actions: expected [{t}, {ch}], got {} values of {} channels",
                ep.actions.len(),
                ep.channels
            )));
        }
        if k != 1 + t / ke {
            return Err(DatasetError::Invalid(format!(
                "episode {seed}: progress: expected {} keyframes for {t} steps, got {k}",
                1 + t / ke
            )));
        }
        if ep.views.len() != VIEW_TENSORS.len() {
            return Err(DatasetError::Invalid(format!(
                "episode {seed}: views: expected {} cameras, got {}",
                VIEW_TENSORS.len(),
                ep.views.len()
            )));
        }
        let mut view_bytes = Vec::new();
        for ((frames, cam), name) in ep.views.iter().zip(&self.meta.cameras).zip(VIEW_TENSORS) {
            if frames.len() != k {
                return Err(DatasetError::Invalid(format!(
                    "episode {seed}: {name}: expected {k} keyframes, got {}",
                    frames.len()
                )));
            }
            let mut bytes = Vec::with_capacity(k * (cam.height * cam.width * 3) as usize);
            for f in frames {
                if f.dimensions() != (cam.width, cam.height) {
                    return Err(DatasetError::Invalid(format!(
                        "episode {seed}: {name}: expected {}x{} frames, got {}x{}",
                        cam.height,
                        cam.width,
                        f.height(),
                        f.width()
                    )));
                }
                bytes.extend_from_slice(f.as_raw());
            }
            view_bytes.push((
                name,
                vec![k, cam.height as usize, cam.width as usize, 3],
                bytes,
            ));
        }
        let actions: Vec<u8> = ep.actions.iter().flat_map(|v| v.to_le_bytes()).collect();
        let phase: Vec<u8> = ep.phase.iter().map(|p| *p as u8).collect();
        let progress: Vec<u8> = ep.progress.iter().flat_map(|v| v.to_le_bytes()).collect();
        let bad = |e: safetensors::SafeTensorError| {
            DatasetError::Invalid(format!("episode {seed}: safetensors: {e}"))
        };
        let mut tensors: Vec<(&str, TensorView<'_>)> = Vec::new();
        for (name, shape, bytes) in &view_bytes {
            tensors.push((
                name,
                TensorView::new(Dtype::U8, shape.clone(), bytes).map_err(bad)?,
            ));
        }
        tensors.push((
            "actions",
            TensorView::new(Dtype::F32, vec![t, ch], &actions).map_err(bad)?,
        ));
        tensors.push((
            "phase",
            TensorView::new(Dtype::U8, vec![t], &phase).map_err(bad)?,
        ));
        tensors.push((
            "progress",
            TensorView::new(Dtype::F32, vec![k], &progress).map_err(bad)?,
        ));
        // (one key: safetensors writes its metadata map in hash order, so several keys would
        // make the files differ from run to run)
        let info = EpisodeInfo {
            format: format!("fare-sim/{FORMAT_VERSION}"),
            seed,
            success_step: ep.success_step,
            events: ep.log.clone(),
            displaced_start: ep.displaced_start,
            pushes: ep.pushes.clone(),
        };
        let info = serde_json::to_string(&info)
            .map_err(|e| DatasetError::Invalid(format!("episode {seed}: metadata: {e}")))?;
        let info = HashMap::from([(METADATA_KEY.to_owned(), info)]);
        let bytes = safetensors::serialize(tensors, Some(info)).map_err(bad)?;
        let file = format!("ep_{:05}.safetensors", self.meta.episodes.len());
        write_atomic(&self.dir.join(&file), &bytes)?;
        self.meta.episodes.push(EpisodeMeta {
            file,
            steps: t as u64,
            keyframes: k as u64,
            success: true,
            seed,
        });
        self.meta.fare_sim.attempted += 1;
        self.write_meta()?;
        Ok(self.meta.episodes.last().expect("just pushed"))
    }
}

/// Reads `meta.json`.
pub fn read_meta(dir: &Path) -> Result<Meta, DatasetError> {
    let path = dir.join("meta.json");
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    serde_json::from_slice(&bytes).map_err(|e| format_err(&path, e.to_string()))
}

/// One episode read back.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeData {
    /// Per view tensor (in [`VIEW_TENSORS`] order): shape `[K, H, W, 3]` and bytes.
    pub views: Vec<(Vec<usize>, Vec<u8>)>,
    /// `[T, 16]`.
    pub actions_shape: Vec<usize>,
    /// Row-major actions.
    pub actions: Vec<f32>,
    /// Phase per step.
    pub phase: Vec<u8>,
    /// Φ per keyframe.
    pub progress: Vec<f32>,
    /// The per-episode facts of the safetensors metadata.
    pub info: EpisodeInfo,
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Reads one episode file of a dataset.
pub fn read_episode(dir: &Path, ep: &EpisodeMeta) -> Result<EpisodeData, DatasetError> {
    let path = dir.join(&ep.file);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format_err(&path, e.to_string()))?;
    let (_, header) =
        SafeTensors::read_metadata(&bytes).map_err(|e| format_err(&path, e.to_string()))?;
    let get = |name: &str, dtype: Dtype| {
        let t = st
            .tensor(name)
            .map_err(|e| format_err(&path, format!("{name}: {e}")))?;
        if t.dtype() != dtype {
            return Err(format_err(
                &path,
                format!("{name}: expected {dtype:?}, got {:?}", t.dtype()),
            ));
        }
        Ok((t.shape().to_vec(), t.data().to_vec()))
    };
    let views = VIEW_TENSORS
        .iter()
        .map(|n| get(n, Dtype::U8))
        .collect::<Result<Vec<_>, _>>()?;
    let (actions_shape, actions) = get("actions", Dtype::F32)?;
    let (_, phase) = get("phase", Dtype::U8)?;
    let (_, progress) = get("progress", Dtype::F32)?;
    let info = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .ok_or_else(|| format_err(&path, format!("metadata: no {METADATA_KEY:?} entry")))?;
    let info: EpisodeInfo = serde_json::from_str(info)
        .map_err(|e| format_err(&path, format!("metadata {METADATA_KEY:?}: {e}")))?;
    Ok(EpisodeData {
        views,
        actions_shape,
        actions: f32s(&actions),
        phase,
        progress: f32s(&progress),
        info,
    })
}
