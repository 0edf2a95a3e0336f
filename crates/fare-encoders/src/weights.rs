//! Named-tensor sources: safetensors files (single or sharded, bf16/f16/f32) or an in-memory map
//! (the presets generated at start-up). Every lookup states the shape it expects, so a bad
//! checkpoint fails with the tensor's name and that shape.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};

use crate::error::{EncoderError, Result};

/// File name of a sharded checkpoint's index, relative to the folder (`weight_map` inside).
pub const SHARD_INDEX_SUFFIX: &str = ".safetensors.index.json";

enum Source {
    Files(MmapedSafetensors),
    Memory(HashMap<String, Tensor>),
    /// Random tensors made on first request (presets); see [`TensorStore::generating`].
    Generate {
        seed: u64,
        made: Mutex<HashMap<String, Tensor>>,
    },
}

/// A read-only set of named tensors, all returned as f32 on `device`.
pub struct TensorStore {
    source: Source,
    device: Device,
    origin: String,
}

impl std::fmt::Debug for TensorStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorStore")
            .field("origin", &self.origin)
            .finish()
    }
}

impl TensorStore {
    /// Wraps tensors generated in memory (presets). They are converted to f32 on load.
    pub fn from_map(map: HashMap<String, Tensor>, device: &Device) -> Self {
        Self {
            source: Source::Memory(map),
            device: device.clone(),
            origin: "<memory>".to_string(),
        }
    }

    /// Opens the weights of a model folder: `<dir>/<stem>.safetensors`, or the shards listed in
    /// `<dir>/<stem>.safetensors.index.json` when that index exists.
    pub fn open_dir(dir: &Path, stem: &str, device: &Device) -> Result<Self> {
        let index = dir.join(format!("{stem}{SHARD_INDEX_SUFFIX}"));
        let files: Vec<PathBuf> = if index.exists() {
            let text = std::fs::read_to_string(&index).map_err(|e| EncoderError::io(&index, e))?;
            let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
                EncoderError::config(&index.display().to_string(), "weight_map", e.to_string())
            })?;
            let map = json
                .get("weight_map")
                .and_then(|m| m.as_object())
                .ok_or_else(|| {
                    EncoderError::config(
                        &index.display().to_string(),
                        "weight_map",
                        "missing or not an object",
                    )
                })?;
            let mut files: Vec<PathBuf> = map
                .values()
                .filter_map(|v| v.as_str())
                .map(|f| dir.join(f))
                .collect();
            files.sort();
            files.dedup();
            files
        } else {
            vec![dir.join(format!("{stem}.safetensors"))]
        };
        Self::open_files(&files, device)
    }

    /// Opens one or more safetensors files (memory-mapped).
    pub fn open_files(files: &[PathBuf], device: &Device) -> Result<Self> {
        for f in files {
            if !f.exists() {
                return Err(EncoderError::io(
                    f,
                    std::io::Error::new(std::io::ErrorKind::NotFound, "file not found"),
                ));
            }
        }
        // SAFETY: the checkpoint files are memory-mapped read-only; like every loader of
        // safetensors we require that nobody truncates or rewrites them while the model is
        // loading. Tensors are copied out of the mapping (converted to f32) on `get`.
        let st =
            unsafe { MmapedSafetensors::multi(files) }.map_err(|e| EncoderError::Safetensors {
                path: files.first().cloned().unwrap_or_default(),
                reason: e.to_string(),
            })?;
        Ok(Self {
            source: Source::Files(st),
            device: device.clone(),
            origin: files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        })
    }

    /// A store that invents every tensor a model asks for, deterministically from `seed` and
    /// the tensor's name (so the order of requests does not matter), with a scale chosen by its
    /// role: norm gains near 1, small biases, weights of variance 1/fan_in. Building a model on
    /// it and then calling [`TensorStore::generated`] yields a complete checkpoint.
    pub fn generating(seed: u64, device: &Device) -> Self {
        Self {
            source: Source::Generate {
                seed,
                made: Mutex::new(HashMap::new()),
            },
            device: device.clone(),
            origin: format!("<generated seed {seed}>"),
        }
    }

    /// The tensors generated so far (empty for other sources).
    pub fn generated(&self) -> HashMap<String, Tensor> {
        match &self.source {
            Source::Generate { made, .. } => made.lock().unwrap_or_else(|p| p.into_inner()).clone(),
            _ => HashMap::new(),
        }
    }

    /// Whether a tensor of that name exists (a generating store has every name).
    pub fn contains(&self, name: &str) -> bool {
        match &self.source {
            Source::Files(st) => st.get(name).is_ok(),
            Source::Memory(m) => m.contains_key(name),
            Source::Generate { .. } => !name.ends_with(GENERATE_SKIP_SUFFIX),
        }
    }

    /// The tensor `name` as f32, checked against `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let tensor = match &self.source {
            Source::Files(st) => {
                let view = st.get(name).map_err(|_| EncoderError::MissingTensor {
                    name: name.to_string(),
                    expected: shape.to_vec(),
                })?;
                let dtype = view.dtype();
                use safetensors::Dtype as D;
                if !matches!(dtype, D::BF16 | D::F16 | D::F32) {
                    return Err(EncoderError::TensorDtype {
                        name: name.to_string(),
                        dtype: format!("{dtype:?}"),
                        expected: shape.to_vec(),
                    });
                }
                if view.shape() != shape {
                    return Err(EncoderError::TensorShape {
                        name: name.to_string(),
                        expected: shape.to_vec(),
                        actual: view.shape().to_vec(),
                    });
                }
                st.load(name, &self.device)?
            }
            Source::Generate { seed, made } => {
                let mut made = made.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(t) = made.get(name) {
                    if t.dims() != shape {
                        return Err(EncoderError::TensorShape {
                            name: name.to_string(),
                            expected: shape.to_vec(),
                            actual: t.dims().to_vec(),
                        });
                    }
                    t.clone()
                } else {
                    let t = generate_tensor(*seed, name, shape, &self.device)?;
                    made.insert(name.to_string(), t.clone());
                    t
                }
            }
            Source::Memory(m) => {
                let t = m.get(name).ok_or_else(|| EncoderError::MissingTensor {
                    name: name.to_string(),
                    expected: shape.to_vec(),
                })?;
                if t.dims() != shape {
                    return Err(EncoderError::TensorShape {
                        name: name.to_string(),
                        expected: shape.to_vec(),
                        actual: t.dims().to_vec(),
                    });
                }
                if !matches!(t.dtype(), DType::BF16 | DType::F16 | DType::F32) {
                    return Err(EncoderError::TensorDtype {
                        name: name.to_string(),
                        dtype: format!("{:?}", t.dtype()),
                        expected: shape.to_vec(),
                    });
                }
                t.to_device(&self.device)?
            }
        };
        Ok(tensor.to_dtype(DType::F32)?)
    }

    /// A prefixed view, mirroring `vb.pp(..)` of candle-nn.
    pub fn pp(&self, prefix: impl AsRef<str>) -> Scope<'_> {
        Scope {
            store: self,
            prefix: prefix.as_ref().to_string(),
        }
    }

    /// The device tensors are loaded onto.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

/// A name prefix into a [`TensorStore`].
#[derive(Clone, Debug)]
pub struct Scope<'a> {
    store: &'a TensorStore,
    prefix: String,
}

impl<'a> Scope<'a> {
    /// A sub-scope `prefix.name`.
    pub fn pp(&self, name: impl AsRef<str>) -> Scope<'a> {
        Scope {
            store: self.store,
            prefix: self.join(name.as_ref()),
        }
    }

    fn join(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{}", self.prefix, name)
        }
    }

    /// The tensor `prefix.name`, checked against `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.store.get(&self.join(name), shape)
    }

    /// Whether `prefix.name` exists.
    pub fn contains(&self, name: &str) -> bool {
        self.store.contains(&self.join(name))
    }

    /// The device of the store.
    pub fn device(&self) -> &Device {
        self.store.device()
    }
}

/// Names a generating store reports as absent: umT5 checkpoints store the embedding once, as
/// `shared.weight`, so `encoder.embed_tokens.weight` is not invented.
const GENERATE_SKIP_SUFFIX: &str = "embed_tokens.weight";

/// 64-bit FNV-1a, to derive a per-tensor seed from its name.
fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Scale of the perturbation of norm gains around 1.
const GEN_GAIN_SPREAD: f32 = 0.1;
/// Scale of generated biases.
const GEN_BIAS_SCALE: f32 = 0.02;
/// Scale of generated relative-position biases.
const GEN_REL_BIAS_SCALE: f32 = 0.5;

fn generate_tensor(seed: u64, name: &str, shape: &[usize], device: &Device) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name));
    let n: usize = shape.iter().product();
    let mut uni = |scale: f32, offset: f32| -> Vec<f32> {
        (0..n)
            .map(|_| offset + scale * rng.random_range(-1.0f32..1.0))
            .collect()
    };
    let data = if name.ends_with("gamma") || name.ends_with("layer_norm.weight") {
        uni(GEN_GAIN_SPREAD, 1.0)
    } else if name.ends_with("bias") {
        uni(GEN_BIAS_SCALE, 0.0)
    } else if name.ends_with("relative_attention_bias.weight") {
        uni(GEN_REL_BIAS_SCALE, 0.0)
    } else if name == "shared.weight" {
        // Embedding rows of unit variance, as T5's init.
        uni(3f32.sqrt(), 0.0)
    } else {
        let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
        // Uniform with variance 1/fan_in.
        uni((3.0 / fan_in as f32).sqrt(), 0.0)
    };
    Ok(Tensor::from_vec(data, shape, device)?)
}
