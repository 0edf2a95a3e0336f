//! Named-tensor sources: safetensors files (single or sharded, bf16/f16/f32) or an in-memory map
//! (the presets generated at start-up). Every lookup states the shape it expects, so a bad
//! checkpoint fails with the tensor's name and that shape.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};

use crate::error::{EncoderError, Result};

/// File name of a sharded checkpoint's index, relative to the folder (`weight_map` inside).
pub const SHARD_INDEX_SUFFIX: &str = ".safetensors.index.json";

enum Source {
    Files(MmapedSafetensors),
    Memory(HashMap<String, Tensor>),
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

    /// Whether a tensor of that name exists.
    pub fn contains(&self, name: &str) -> bool {
        match &self.source {
            Source::Files(st) => st.get(name).is_ok(),
            Source::Memory(m) => m.contains_key(name),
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
