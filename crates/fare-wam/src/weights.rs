//! Checkpoint access by the reference tensor names.
//!
//! A diffusers `transformer/` folder holds `config.json` and either one
//! `diffusion_pytorch_model.safetensors` or shards listed in a
//! `*.safetensors.index.json` (`weight_map`: tensor name → shard file). Tensors may be stored as
//! bf16, f16 or f32; they are converted to f32 on load (candle's CPU matmul has no bf16).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::safetensors::{Load, MmapedSafetensors};
use candle_core::{DType, Device, Tensor};

use crate::error::{Result, WamError};

/// Where tensors come from: memory-mapped safetensors files, or tensors generated in memory
/// (the embedded presets).
pub enum TensorSource {
    /// One or more memory-mapped safetensors files.
    Files {
        /// The mapped files.
        st: MmapedSafetensors,
        /// The folder, for error messages.
        dir: PathBuf,
    },
    /// Tensors already in memory, by reference name.
    Memory(HashMap<String, Tensor>),
    /// Deterministic random weights generated on demand from a seed (the presets); every
    /// generated tensor is also recorded so that a checkpoint can be written from it.
    Random {
        /// Seed of the whole checkpoint; each tensor's stream also depends on its name.
        seed: u64,
        /// Tensors generated so far, by name.
        recorded: Mutex<BTreeMap<String, Tensor>>,
    },
}

impl std::fmt::Debug for TensorSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TensorSource::Files { dir, .. } => write!(f, "TensorSource::Files({})", dir.display()),
            TensorSource::Memory(m) => write!(f, "TensorSource::Memory({} tensors)", m.len()),
            TensorSource::Random { seed, .. } => write!(f, "TensorSource::Random(seed {seed})"),
        }
    }
}

/// The safetensors files of a diffusers model folder: shards from an index when there is one,
/// else every `*.safetensors` file in the folder.
pub fn safetensors_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let ck = |message: String| WamError::Checkpoint {
        path: dir.display().to_string(),
        message,
    };
    let entries = std::fs::read_dir(dir).map_err(|e| ck(e.to_string()))?;
    let mut singles = Vec::new();
    let mut indexes = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| ck(e.to_string()))?.path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        if name.ends_with(".safetensors.index.json") {
            indexes.push(path);
        } else if name.ends_with(".safetensors") {
            singles.push(path);
        }
    }
    indexes.sort();
    singles.sort();
    if let Some(index) = indexes.first() {
        let text = std::fs::read_to_string(index).map_err(|e| ck(e.to_string()))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ck(format!("{}: {e}", index.display())))?;
        let map = json
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| ck(format!("{}: no `weight_map` object", index.display())))?;
        let files: BTreeSet<&str> = map.values().filter_map(|v| v.as_str()).collect();
        if files.is_empty() {
            return Err(ck(format!("{}: empty `weight_map`", index.display())));
        }
        return files
            .into_iter()
            .map(|f| {
                let p = dir.join(f);
                if p.is_file() {
                    Ok(p)
                } else {
                    Err(ck(format!(
                        "shard {f} listed in {} is missing",
                        index.display()
                    )))
                }
            })
            .collect();
    }
    if singles.is_empty() {
        return Err(ck("no *.safetensors file".into()));
    }
    Ok(singles)
}

/// 64-bit FNV-1a, to derive a per-tensor stream from its name (stable across versions).
fn fnv1a(text: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A deterministic random tensor for the presets, initialised the way PyTorch initialises the
/// corresponding module (so activations keep a sane scale through the layers):
/// linear weights `[out, in]` uniform in ±1/√in, biases small normal, norm weights 1 + small
/// normal, `scale_shift_table` normal / √width.
pub fn random_tensor(seed: u64, name: &str, shape: &[usize], device: &Device) -> Result<Tensor> {
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name));
    let n: usize = shape.iter().product();
    let normal = |rng: &mut rand_chacha::ChaCha8Rng, scale: f32, offset: f32| -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f32 = StandardNormal.sample(rng);
                offset + scale * z
            })
            .collect::<Vec<f32>>()
    };
    let data: Vec<f32> = if name.ends_with("scale_shift_table") {
        let width = *shape.last().unwrap_or(&1) as f32;
        normal(&mut rng, 1.0 / width.sqrt(), 0.0)
    } else if name.ends_with(".bias") {
        normal(&mut rng, 0.02, 0.0)
    } else if shape.len() == 1 {
        normal(&mut rng, 0.1, 1.0)
    } else {
        let fan_in = *shape.last().unwrap_or(&1) as f32;
        let bound = 1.0 / fan_in.sqrt();
        (0..n).map(|_| rng.random_range(-bound..bound)).collect()
    };
    Ok(Tensor::from_vec(data, shape, device)?)
}

impl TensorSource {
    /// A random source for the presets.
    pub fn random(seed: u64) -> Self {
        TensorSource::Random {
            seed,
            recorded: Mutex::new(BTreeMap::new()),
        }
    }

    /// The tensors a [`TensorSource::Random`] generated so far (empty for other sources).
    pub fn take_recorded(&self) -> BTreeMap<String, Tensor> {
        match self {
            TensorSource::Random { recorded, .. } => {
                std::mem::take(&mut *recorded.lock().expect("recorder lock"))
            }
            _ => BTreeMap::new(),
        }
    }

    /// Maps the safetensors of a model folder.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let files = safetensors_files(dir)?;
        // SAFETY: the files are mapped read-only; like every mmap-based loader we assume that no
        // other process truncates or rewrites them while the model is being loaded (tensors are
        // copied into owned f32 buffers before this source is dropped).
        let st = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| WamError::Checkpoint {
            path: dir.display().to_string(),
            message: e.to_string(),
        })?;
        Ok(TensorSource::Files {
            st,
            dir: dir.to_path_buf(),
        })
    }

    /// Loads tensor `name`, checking that it exists, has `shape` and a supported dtype, and
    /// returns it as f32 on `device`.
    pub fn get(&self, name: &str, shape: &[usize], device: &Device) -> Result<Tensor> {
        let missing = || WamError::MissingTensor {
            name: name.to_string(),
            expected: shape.to_vec(),
        };
        let t = match self {
            TensorSource::Files { st, .. } => {
                let view = st.get(name).map_err(|_| missing())?;
                let dtype = format!("{:?}", view.dtype());
                if !matches!(dtype.as_str(), "BF16" | "F16" | "F32") {
                    return Err(WamError::TensorDtype {
                        name: name.to_string(),
                        dtype,
                    });
                }
                if view.shape() != shape {
                    return Err(WamError::TensorShape {
                        name: name.to_string(),
                        expected: shape.to_vec(),
                        found: view.shape().to_vec(),
                    });
                }
                view.load(device)?
            }
            TensorSource::Memory(map) => {
                let t = map.get(name).ok_or_else(missing)?;
                if !matches!(t.dtype(), DType::BF16 | DType::F16 | DType::F32) {
                    return Err(WamError::TensorDtype {
                        name: name.to_string(),
                        dtype: format!("{:?}", t.dtype()),
                    });
                }
                if t.dims() != shape {
                    return Err(WamError::TensorShape {
                        name: name.to_string(),
                        expected: shape.to_vec(),
                        found: t.dims().to_vec(),
                    });
                }
                t.to_device(device)?
            }
            TensorSource::Random { seed, recorded } => {
                let t = random_tensor(*seed, name, shape, device)?;
                recorded
                    .lock()
                    .expect("recorder lock")
                    .insert(name.to_string(), t.clone());
                t
            }
        };
        Ok(t.to_dtype(DType::F32)?.contiguous()?)
    }

    /// [`TensorSource::get`] in `dtype`: a tensor stored in that dtype is returned as stored;
    /// another is converted (f32 to bf16 rounds to nearest, ties to even).
    pub fn get_as(
        &self,
        name: &str,
        shape: &[usize],
        device: &Device,
        dtype: DType,
    ) -> Result<Tensor> {
        if dtype == DType::F32 {
            return self.get(name, shape, device);
        }
        let stored = match self {
            TensorSource::Files { st, .. } => st
                .get(name)
                .ok()
                .filter(|v| format!("{:?}", v.dtype()) == format!("{dtype:?}"))
                .map(|v| v.load(device))
                .transpose()?
                .filter(|t| t.dims() == shape),
            TensorSource::Memory(map) => map
                .get(name)
                .filter(|t| t.dtype() == dtype && t.dims() == shape)
                .map(|t| t.to_device(device))
                .transpose()?,
            TensorSource::Random { .. } => None,
        };
        match stored {
            Some(t) => Ok(t.contiguous()?),
            None => Ok(self.get(name, shape, device)?.to_dtype(dtype)?),
        }
    }
}
