//! What a deployment writes about the model (`[model]` of a fare configuration file), as
//! fare-episode's own type: where the weights come from, the device, the number format, the
//! chunk procedure (fare-wam's [`RunConfig`], deserialised as it is). A server embeds it
//! in its configuration and hands it back here with the camera layout and the action
//! channels to get the [`ModelSpec`] that loads.

use std::path::PathBuf;

use fare_wam::{Dtype, RunConfig};
use serde::{Deserialize, Serialize};

use crate::model::{ModelSpec, Weights};
use crate::CameraLayout;

/// The presets whose random weights fare-wam and fare-encoders generate.
pub const PRESETS: [&str; 3] = ["tiny", "small", "bench"];

/// Where the model weights come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelSource {
    /// Generated in memory from a preset and a seed.
    Preset,
    /// Loaded from a checkpoint folder.
    Dir,
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Preset or folder.
    pub source: ModelSource,
    /// Preset name (`small`, `tiny` or `bench`).
    pub preset: String,
    /// Seed of the preset's weights.
    pub seed: u64,
    /// Checkpoint folder (for `source = "dir"`).
    pub dir: PathBuf,
    /// `cpu` or `cuda:N`.
    pub device: String,
    /// The number format of the transformer's linear-layer weights and KV cache (`f32` or
    /// `bf16`).
    pub dtype: Dtype,
    /// Precomputed instruction embeddings (safetensors keyed by instruction, `""` the
    /// negative prompt) used instead of the checkpoint's umT5; empty: umT5.
    pub text_embeddings: PathBuf,
    /// Run one chunk through encode, generate and decode before reporting SERVING.
    pub warm_up_chunk: bool,
    /// `[model.run]`: the chunk procedure, fare-wam's own type (canvas, chunk shape,
    /// sampler steps, shifts and guidance, cache window, action channels and quantiles,
    /// instruction length); it checks itself under `model.run`.
    pub run: RunConfig,
}

impl ModelConfig {
    /// "preset:small", "dir:bench-v3": how a server names the model source to clients. A
    /// folder is named by its last component only: where the server keeps its checkpoints
    /// is none of a client's business (the log and [`Self::source_detail`] have the whole
    /// path).
    pub fn source_label(&self) -> String {
        match self.source {
            ModelSource::Preset => format!("preset:{}", self.preset),
            ModelSource::Dir => {
                let name = self
                    .dir
                    .file_name()
                    .map_or_else(|| "checkpoint".into(), |n| n.to_string_lossy());
                format!("dir:{name}")
            }
        }
    }

    /// The source with the folder's whole path, for the operator (logs, reports).
    pub fn source_detail(&self) -> String {
        match self.source {
            ModelSource::Preset => format!("preset:{}", self.preset),
            ModelSource::Dir => format!("dir:{}", self.dir.display()),
        }
    }

    /// The weights this names.
    pub fn weights(&self) -> Weights {
        match self.source {
            ModelSource::Preset => Weights::Preset {
                name: self.preset.clone(),
                seed: self.seed,
            },
            ModelSource::Dir => Weights::Dir {
                dir: self.dir.clone(),
                text_embeddings: (!self.text_embeddings.as_os_str().is_empty())
                    .then(|| self.text_embeddings.clone()),
            },
        }
    }

    /// What loads: these settings with the cameras' `layout` on the canvas, the action
    /// channels' names (for error messages) and the bound on executed actions' |x_norm|.
    pub fn spec(
        &self,
        layout: CameraLayout,
        channel_names: Vec<String>,
        max_normalized_abs: f32,
    ) -> ModelSpec {
        ModelSpec {
            weights: self.weights(),
            device: self.device.clone(),
            dtype: self.dtype,
            run: self.run.clone(),
            layout,
            channel_names,
            max_normalized_abs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(source: ModelSource) -> ModelConfig {
        ModelConfig {
            source,
            preset: "tiny".into(),
            seed: 3,
            dir: PathBuf::from("/srv/models/bench-v3"),
            device: "cpu".into(),
            dtype: Dtype::F32,
            text_embeddings: PathBuf::new(),
            warm_up_chunk: false,
            run: fare_wam::Preset::Tiny.run_config(),
        }
    }

    #[test]
    fn labels_hide_the_folder_and_weights_follow_the_source() {
        let dir = config(ModelSource::Dir);
        assert_eq!(dir.source_label(), "dir:bench-v3");
        assert_eq!(dir.source_detail(), "dir:/srv/models/bench-v3");
        assert_eq!(
            dir.weights(),
            Weights::Dir {
                dir: "/srv/models/bench-v3".into(),
                text_embeddings: None
            }
        );
        let preset = config(ModelSource::Preset);
        assert_eq!(preset.source_label(), "preset:tiny");
        assert_eq!(
            preset.weights(),
            Weights::Preset {
                name: "tiny".into(),
                seed: 3
            }
        );
        let with_text = ModelConfig {
            text_embeddings: "/srv/emb.safetensors".into(),
            ..dir
        };
        assert!(matches!(
            with_text.weights(),
            Weights::Dir { text_embeddings: Some(p), .. } if p == std::path::Path::new("/srv/emb.safetensors")
        ));
    }
}
