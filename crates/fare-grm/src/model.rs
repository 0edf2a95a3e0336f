//! The hop-progress network: its config (`config.json`), the loader of its PyTorch-named
//! weights (`model.safetensors`) and the forward pass, on candle's CPU backend in f32.
//!
//! Φ̂(reference start, front, left wrist, right wrist) ∈ (0, 1):
//!
//! ```text
//! top   = concat_channels(reference start front, current front)   6 × top[0] × top[1]
//!         → [Conv2d(k3, s2, p1) + ReLU] × widths_top → flatten (C, H, W)
//! left  = left wrist view                                         3 × wrist[0] × wrist[1]
//! right = right wrist view                  (the same wrist weights for both views)
//!         → [Conv2d(k3, s2, p1) + ReLU] × widths_wrist → flatten (C, H, W)
//! Φ̂     = sigmoid(fc2(ReLU(fc1(concat[top, left, right]))))
//! ```
//!
//! Pixels are `u8 / 255` in RGB order; an image whose size differs from the branch's input
//! size is resized with `image`'s triangle filter first.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Linear, Module};
use image::imageops::FilterType;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::GrmError;

/// The `format` string of `config.json`.
pub const FORMAT: &str = "fare-grm-sim";
/// The `version` of `config.json` this crate reads.
pub const VERSION: u32 = 1;
/// The config file inside a model folder.
pub const CONFIG_FILE: &str = "config.json";
/// The weights file inside a model folder.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Views per observation: front, left wrist, right wrist.
pub const VIEWS: usize = 3;
/// Channels of the top branch's input: the reference start's front view, then the current
/// front view, each RGB.
pub const TOP_CHANNELS: usize = 6;
/// Channels of the wrist branch's input (RGB).
pub const WRIST_CHANNELS: usize = 3;

/// Largest accepted input side of a branch (`top`, `wrist`).
const MAX_SIDE: u32 = 4096;
/// Largest accepted channel count of a layer, and of `hidden`.
const MAX_WIDTH: usize = 65_536;
/// Most conv layers per branch.
const MAX_LAYERS: usize = 12;

/// `config.json` of a model folder.
///
/// ```json
/// {"format": "fare-grm-sim", "version": 1, "top": [64, 64], "wrist": [32, 32],
///  "widths_top": [16, 32, 64, 64], "widths_wrist": [16, 32, 32], "hidden": 128}
/// ```
///
/// Unknown keys (a trainer's metadata) are ignored. [`Default`] is the config above.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct GrmConfig {
    /// Must be [`FORMAT`].
    pub format: String,
    /// Must be [`VERSION`].
    pub version: u32,
    /// The top branch's input size, `[height, width]`.
    pub top: [u32; 2],
    /// The wrist branch's input size, `[height, width]`.
    pub wrist: [u32; 2],
    /// Output channels of the top branch's conv layers `top.conv0`, `top.conv1`, …
    pub widths_top: Vec<usize>,
    /// Output channels of the wrist branch's conv layers `wrist.conv0`, …
    pub widths_wrist: Vec<usize>,
    /// Width of `head.fc1`.
    pub hidden: usize,
}

impl Default for GrmConfig {
    fn default() -> Self {
        GrmConfig {
            format: FORMAT.to_owned(),
            version: VERSION,
            top: [64, 64],
            wrist: [32, 32],
            widths_top: vec![16, 32, 64, 64],
            widths_wrist: vec![16, 32, 32],
            hidden: 128,
        }
    }
}

impl GrmConfig {
    /// Parse and [validate](Self::validate) the JSON text of a config; `file` names it in
    /// errors.
    pub fn from_json(text: &str, file: &str) -> Result<Self, GrmError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let cfg: GrmConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            GrmError::Config {
                file: file.to_owned(),
                field: if field == "." {
                    "(top level)".to_owned()
                } else {
                    field
                },
                detail: e.into_inner().to_string(),
            }
        })?;
        cfg.validate_in(file)?;
        Ok(cfg)
    }

    /// Check the format string, the version, that every size is positive, and that each
    /// branch's input sides are divisible by 2^(its number of layers) (each layer halves
    /// them exactly).
    pub fn validate(&self) -> Result<(), GrmError> {
        self.validate_in("config")
    }

    fn validate_in(&self, file: &str) -> Result<(), GrmError> {
        let err = |field: String, detail: String| GrmError::Config {
            file: file.to_owned(),
            field,
            detail,
        };
        if self.format != FORMAT {
            return Err(err(
                "format".into(),
                format!("expected {FORMAT:?}, found {:?}", self.format),
            ));
        }
        if self.version != VERSION {
            return Err(err(
                "version".into(),
                format!("expected {VERSION}, found {}", self.version),
            ));
        }
        for (name, sides, widths) in [
            ("top", self.top, &self.widths_top),
            ("wrist", self.wrist, &self.widths_wrist),
        ] {
            let wname = format!("widths_{name}");
            if widths.is_empty() {
                return Err(err(wname, "needs at least one layer".into()));
            }
            if widths.len() > MAX_LAYERS {
                return Err(err(
                    wname,
                    format!("{} layers; at most {MAX_LAYERS}", widths.len()),
                ));
            }
            for (i, &w) in widths.iter().enumerate() {
                if w == 0 || w > MAX_WIDTH {
                    return Err(err(
                        format!("{wname}[{i}]"),
                        format!("{w} channels; must be in 1..={MAX_WIDTH}"),
                    ));
                }
            }
            let step = 1u32 << widths.len();
            for (i, (&side, what)) in sides.iter().zip(["height", "width"]).enumerate() {
                if side == 0 || side > MAX_SIDE {
                    return Err(err(
                        format!("{name}[{i}]"),
                        format!("{what} {side}; must be in 1..={MAX_SIDE}"),
                    ));
                }
                if side % step != 0 {
                    return Err(err(
                        format!("{name}[{i}]"),
                        format!(
                            "{what} {side} is not divisible by 2^{} = {step} (each of the {} \
                             layers of {wname} halves it)",
                            widths.len(),
                            widths.len()
                        ),
                    ));
                }
            }
        }
        if self.hidden == 0 || self.hidden > MAX_WIDTH {
            return Err(err(
                "hidden".into(),
                format!("{}; must be in 1..={MAX_WIDTH}", self.hidden),
            ));
        }
        Ok(())
    }

    /// Length of the top branch's flattened output.
    pub fn top_features(&self) -> usize {
        branch_features(self.top, &self.widths_top)
    }

    /// Length of one wrist view's flattened output.
    pub fn wrist_features(&self) -> usize {
        branch_features(self.wrist, &self.widths_wrist)
    }

    /// Input length of `head.fc1`: the top branch's features, then the left and the right
    /// wrist view's.
    pub fn feature_dim(&self) -> usize {
        self.top_features() + 2 * self.wrist_features()
    }

    /// Every tensor of `model.safetensors` with its shape, in PyTorch's names and layouts
    /// (`[out, in, 3, 3]` conv kernels, `[out, in]` linear weights).
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        for (name, in_channels, widths) in [
            ("top", TOP_CHANNELS, &self.widths_top),
            ("wrist", WRIST_CHANNELS, &self.widths_wrist),
        ] {
            let mut cin = in_channels;
            for (i, &w) in widths.iter().enumerate() {
                out.push((format!("{name}.conv{i}.weight"), vec![w, cin, 3, 3]));
                out.push((format!("{name}.conv{i}.bias"), vec![w]));
                cin = w;
            }
        }
        out.push((
            "head.fc1.weight".into(),
            vec![self.hidden, self.feature_dim()],
        ));
        out.push(("head.fc1.bias".into(), vec![self.hidden]));
        out.push(("head.fc2.weight".into(), vec![1, self.hidden]));
        out.push(("head.fc2.bias".into(), vec![1]));
        out
    }
}

fn branch_features(sides: [u32; 2], widths: &[usize]) -> usize {
    let shift = widths.len() as u32;
    let last = widths.last().copied().unwrap_or(0);
    last * (sides[0] >> shift) as usize * (sides[1] >> shift) as usize
}

/// Φ̂ before and after one hop, and the hop itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HopEstimate {
    /// Φ̂ of the BEFORE observation, in (0, 1).
    pub phi_before: f32,
    /// Φ̂ of the AFTER observation, in (0, 1).
    pub phi_after: f32,
    /// The relative progress of the hop, `fare_progress::goal::hop(Φ̂_before, Φ̂_after)` ∈
    /// [−1, 1]: the change as a share of what was left to do (a gain) or of what had been
    /// done (a loss).
    pub hop: f64,
}

/// A loaded model. Immutable and `Send + Sync`: share it with an `Arc`.
pub struct GrmModel {
    config: GrmConfig,
    top: Vec<Conv2d>,
    wrist: Vec<Conv2d>,
    fc1: Linear,
    fc2: Linear,
    source: PathBuf,
}

impl std::fmt::Debug for GrmModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrmModel")
            .field("source", &self.source)
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// One observation to score: the episode's reference start (front view) and the three
/// views (front, left wrist, right wrist) of the observation.
pub type PhiInput<'a> = (&'a RgbImage, &'a [RgbImage; VIEWS]);

impl GrmModel {
    /// Load `dir/config.json` and `dir/model.safetensors`. Errors name the file and the
    /// field or tensor at fault (a missing tensor, a wrong shape, an unexpected tensor, a
    /// non-float dtype, a non-finite value). Float weights of other widths (f16, bf16, f64)
    /// are converted to f32.
    pub fn load(dir: &Path) -> Result<Self, GrmError> {
        let config_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&config_path).map_err(|source| GrmError::Read {
            path: config_path.clone(),
            source,
        })?;
        let config = GrmConfig::from_json(&text, &config_path.display().to_string())?;
        let weights_path = dir.join(WEIGHTS_FILE);
        let bytes = std::fs::read(&weights_path).map_err(|source| GrmError::Read {
            path: weights_path.clone(),
            source,
        })?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
            GrmError::Weights {
                file: weights_path.display().to_string(),
                detail: format!("not a readable safetensors file: {e}"),
            }
        })?;
        Self::build(config, tensors, weights_path)
    }

    /// A model from a validated config and tensors named as in `model.safetensors`
    /// (see [`GrmConfig::tensor_shapes`]); checked like [`Self::load`] checks the file.
    pub fn from_tensors(
        config: GrmConfig,
        tensors: HashMap<String, Tensor>,
    ) -> Result<Self, GrmError> {
        config.validate()?;
        Self::build(config, tensors, PathBuf::from("tensors"))
    }

    fn build(
        config: GrmConfig,
        mut tensors: HashMap<String, Tensor>,
        source: PathBuf,
    ) -> Result<Self, GrmError> {
        let file = source.display().to_string();
        let mut take = |name: &str, shape: &[usize]| -> Result<Tensor, GrmError> {
            let err = |detail: String| GrmError::Tensor {
                file: file.clone(),
                tensor: name.to_owned(),
                detail,
            };
            let t = tensors
                .remove(name)
                .ok_or_else(|| err(format!("missing (expected shape {shape:?})")))?;
            if t.dims() != shape {
                return Err(err(format!(
                    "expected shape {shape:?}, found {:?}",
                    t.dims()
                )));
            }
            let t = match t.dtype() {
                DType::F32 => t,
                DType::F16 | DType::BF16 | DType::F64 => t
                    .to_dtype(DType::F32)
                    .map_err(|e| err(format!("cannot convert to f32: {e}")))?,
                other => return Err(err(format!("dtype {other:?}; expected a float type (f32)"))),
            };
            let values: Vec<f32> = t
                .flatten_all()
                .and_then(|v| v.to_vec1())
                .map_err(|e| err(e.to_string()))?;
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(err(format!(
                    "holds a non-finite value ({}) at flat index {i}",
                    values[i]
                )));
            }
            Ok(t)
        };
        let conv_cfg = Conv2dConfig {
            padding: 1,
            stride: 2,
            dilation: 1,
            groups: 1,
            cudnn_fwd_algo: None,
        };
        let mut branch = |name: &str, cin: usize, widths: &[usize]| {
            let mut layers = Vec::with_capacity(widths.len());
            let mut cin = cin;
            for (i, &w) in widths.iter().enumerate() {
                let weight = take(&format!("{name}.conv{i}.weight"), &[w, cin, 3, 3])?;
                let bias = take(&format!("{name}.conv{i}.bias"), &[w])?;
                layers.push(Conv2d::new(weight, Some(bias), conv_cfg));
                cin = w;
            }
            Ok::<_, GrmError>(layers)
        };
        let top = branch("top", TOP_CHANNELS, &config.widths_top)?;
        let wrist = branch("wrist", WRIST_CHANNELS, &config.widths_wrist)?;
        let (hidden, feat) = (config.hidden, config.feature_dim());
        let fc1 = Linear::new(
            take("head.fc1.weight", &[hidden, feat])?,
            Some(take("head.fc1.bias", &[hidden])?),
        );
        let fc2 = Linear::new(
            take("head.fc2.weight", &[1, hidden])?,
            Some(take("head.fc2.bias", &[1])?),
        );
        let mut extra: Vec<&String> = tensors.keys().collect();
        extra.sort();
        if let Some(name) = extra.first() {
            return Err(GrmError::Tensor {
                file: source.display().to_string(),
                tensor: (*name).clone(),
                detail: format!(
                    "unexpected: the config describes {} top and {} wrist conv layers and the \
                     head, which have no such tensor ({} unexpected in all)",
                    config.widths_top.len(),
                    config.widths_wrist.len(),
                    extra.len()
                ),
            });
        }
        Ok(GrmModel {
            config,
            top,
            wrist,
            fc1,
            fc2,
            source,
        })
    }

    /// The config it was built with.
    pub fn config(&self) -> &GrmConfig {
        &self.config
    }

    /// The weights file it was loaded from (`tensors` for [`Self::from_tensors`]).
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// Φ̂ of one observation: `views` are its front, left wrist and right wrist images.
    pub fn phi(
        &self,
        reference_start: &RgbImage,
        views: &[RgbImage; VIEWS],
    ) -> Result<f32, GrmError> {
        let phis = self.phi_batch(&[(reference_start, views)])?;
        phis.first().copied().ok_or_else(|| GrmError::Inference {
            detail: "the batch gave no output".into(),
        })
    }

    /// Φ̂ of each observation, in one forward pass of batch `items.len()`.
    pub fn phi_batch(&self, items: &[PhiInput<'_>]) -> Result<Vec<f32>, GrmError> {
        if items.is_empty() {
            return Ok(Vec::new());
        }
        let b = items.len();
        let [th, tw] = self.config.top;
        let [wh, ww] = self.config.wrist;
        let (th, tw, wh, ww) = (th as usize, tw as usize, wh as usize, ww as usize);
        let mut top = Vec::with_capacity(b * TOP_CHANNELS * th * tw);
        let mut wrist = Vec::with_capacity(2 * b * WRIST_CHANNELS * wh * ww);
        let start_len = 3 * th * tw;
        // Where each distinct reference start's planes went: items of one episode share it
        // (a hop's BEFORE and AFTER always do), so it is resized once.
        let mut starts: Vec<(*const RgbImage, usize)> = Vec::new();
        for (i, (start, views)) in items.iter().enumerate() {
            check_image(start, || format!("items[{i}].reference_start"))?;
            for (v, img) in views.iter().enumerate() {
                check_image(img, || format!("items[{i}].views[{v}]"))?;
            }
            let key: *const RgbImage = *start;
            match starts.iter().find(|(k, _)| std::ptr::eq(*k, key)) {
                Some(&(_, at)) => top.extend_from_within(at..at + start_len),
                None => {
                    starts.push((key, top.len()));
                    push_planes(start, self.config.top, &mut top);
                }
            }
            push_planes(&views[0], self.config.top, &mut top);
            push_planes(&views[1], self.config.wrist, &mut wrist);
            push_planes(&views[2], self.config.wrist, &mut wrist);
        }
        let logits = self
            .forward(b, top, wrist)
            .map_err(|e| GrmError::Inference {
                detail: e.to_string(),
            })?;
        logits
            .into_iter()
            .enumerate()
            .map(|(i, z)| {
                let phi = 1.0 / (1.0 + (-z).exp());
                if phi.is_finite() {
                    Ok(phi)
                } else {
                    Err(GrmError::Inference {
                        detail: format!("item {i}: non-finite output (logit {z})"),
                    })
                }
            })
            .collect()
    }

    /// The logits of a batch: `top` holds `b` items of 6 planes, `wrist` `2b` views (each
    /// item's left then right) of 3 planes.
    fn forward(&self, b: usize, top: Vec<f32>, wrist: Vec<f32>) -> candle_core::Result<Vec<f32>> {
        let [th, tw] = self.config.top;
        let [wh, ww] = self.config.wrist;
        let mut x = Tensor::from_vec(
            top,
            (b, TOP_CHANNELS, th as usize, tw as usize),
            &Device::Cpu,
        )?;
        for conv in &self.top {
            x = conv.forward(&x)?.relu()?;
        }
        let top = x.flatten_from(1)?;
        let mut y = Tensor::from_vec(
            wrist,
            (2 * b, WRIST_CHANNELS, wh as usize, ww as usize),
            &Device::Cpu,
        )?;
        for conv in &self.wrist {
            y = conv.forward(&y)?.relu()?;
        }
        // Rows are item 0 left, item 0 right, item 1 left, …: two rows per item side by side.
        let wrist = y.flatten_from(1)?.reshape((b, ()))?;
        let feat = Tensor::cat(&[&top, &wrist], 1)?;
        let h = self.fc1.forward(&feat)?.relu()?;
        self.fc2.forward(&h)?.flatten_all()?.to_vec1()
    }

    /// Φ̂ before and after a hop (one forward pass of batch 2) and the hop's relative
    /// progress, by `fare_progress::goal::hop`.
    pub fn hop(
        &self,
        reference_start: &RgbImage,
        before: &[RgbImage; VIEWS],
        after: &[RgbImage; VIEWS],
    ) -> Result<HopEstimate, GrmError> {
        let phis = self.phi_batch(&[(reference_start, before), (reference_start, after)])?;
        let [phi_before, phi_after] = phis[..] else {
            return Err(GrmError::Inference {
                detail: format!("a batch of 2 gave {} outputs", phis.len()),
            });
        };
        Ok(HopEstimate {
            phi_before,
            phi_after,
            hop: fare_progress::goal::hop(f64::from(phi_before), f64::from(phi_after)),
        })
    }
}

fn check_image(img: &RgbImage, field: impl FnOnce() -> String) -> Result<(), GrmError> {
    if img.width() == 0 || img.height() == 0 {
        return Err(GrmError::Input {
            field: field(),
            detail: format!("empty image ({}x{})", img.width(), img.height()),
        });
    }
    Ok(())
}

/// Append the R, G and B planes of `img` (resized to `[height, width]` when it is not that
/// size already) as `u8 / 255`.
fn push_planes(img: &RgbImage, [h, w]: [u32; 2], out: &mut Vec<f32>) {
    let resized;
    let src = if img.dimensions() == (w, h) {
        img
    } else {
        resized = image::imageops::resize(img, w, h, FilterType::Triangle);
        &resized
    };
    let n = (w as usize) * (h as usize);
    let start = out.len();
    out.resize(start + 3 * n, 0.0);
    let (r, rest) = out[start..].split_at_mut(n);
    let (g, b) = rest.split_at_mut(n);
    for (i, px) in src.as_raw().chunks_exact(3).enumerate() {
        r[i] = f32::from(px[0]) / 255.0;
        g[i] = f32::from(px[1]) / 255.0;
        b[i] = f32::from(px[2]) / 255.0;
    }
}

/// Deterministic random weights for `cfg` (xorshift64 from `seed`, uniform in ±sqrt(3/fan_in)):
/// an untrained model of the right shapes, for tests and benchmarks.
pub fn random_tensors(cfg: &GrmConfig, seed: u64) -> HashMap<String, Tensor> {
    let mut s = seed.max(1);
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
    };
    cfg.tensor_shapes()
        .into_iter()
        .map(|(name, shape)| {
            let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
            let scale = (3.0 / fan_in as f32).sqrt();
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n).map(|_| next() * scale).collect();
            let t = Tensor::from_vec(v, shape, &Device::Cpu);
            (
                name,
                t.unwrap_or_else(|e| unreachable!("a tensor of its own shape: {e}")),
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn tensors(cfg: &GrmConfig, seed: u64) -> HashMap<String, Tensor> {
        random_tensors(cfg, seed)
    }

    fn views(c: u8) -> [RgbImage; VIEWS] {
        [
            RgbImage::from_fn(64, 64, |x, y| Rgb([c, (x * 4) as u8, (y * 4) as u8])),
            RgbImage::from_pixel(32, 32, Rgb([c, 10, 200])),
            RgbImage::from_pixel(40, 30, Rgb([200, c, 10])),
        ]
    }

    #[test]
    fn default_config_is_valid_and_sized() {
        let cfg = GrmConfig::default();
        cfg.validate().unwrap();
        assert_eq!(cfg.top_features(), 64 * 4 * 4);
        assert_eq!(cfg.wrist_features(), 32 * 4 * 4);
        assert_eq!(cfg.feature_dim(), 1024 + 2 * 512);
        let shapes = cfg.tensor_shapes();
        assert_eq!(shapes.len(), 2 * (4 + 3) + 4);
        assert_eq!(shapes[0], ("top.conv0.weight".into(), vec![16, 6, 3, 3]));
        assert!(shapes.contains(&("wrist.conv1.weight".into(), vec![32, 16, 3, 3])));
        assert!(shapes.contains(&("head.fc1.weight".into(), vec![128, 2048])));
    }

    #[test]
    fn config_errors_name_the_field() {
        let bad = |edit: fn(&mut GrmConfig), field: &str| {
            let mut c = GrmConfig::default();
            edit(&mut c);
            match c.validate() {
                Err(GrmError::Config { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{other:?}"),
            }
        };
        bad(|c| c.format = "x".into(), "format");
        bad(|c| c.version = 2, "version");
        bad(|c| c.top = [60, 64], "top[0]");
        bad(|c| c.wrist = [32, 0], "wrist[1]");
        bad(|c| c.widths_top.clear(), "widths_top");
        bad(|c| c.widths_wrist[1] = 0, "widths_wrist[1]");
        bad(|c| c.hidden = 0, "hidden");
        let e = GrmConfig::from_json(
            r#"{"format": "fare-grm-sim", "version": 1, "top": [64]}"#,
            "c.json",
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("c.json: top: "), "{e}");
        let e = GrmConfig::from_json(r#"{"format": "fare-grm-sim"}"#, "c.json").unwrap_err();
        assert!(e.to_string().contains("version"), "{e}");
    }

    #[test]
    fn batch_matches_single_and_hop_uses_the_formula() {
        let cfg = GrmConfig::default();
        let m = GrmModel::from_tensors(cfg.clone(), tensors(&cfg, 7)).unwrap();
        let start = RgbImage::from_pixel(80, 64, Rgb([30, 60, 90]));
        let (b, a) = (views(20), views(220));
        let pb = m.phi(&start, &b).unwrap();
        let pa = m.phi(&start, &a).unwrap();
        assert!(pb > 0.0 && pb < 1.0 && pa > 0.0 && pa < 1.0);
        assert_ne!(pb, pa);
        let batch = m.phi_batch(&[(&start, &b), (&start, &a)]).unwrap();
        assert!((batch[0] - pb).abs() < 1e-6 && (batch[1] - pa).abs() < 1e-6);
        let h = m.hop(&start, &b, &a).unwrap();
        assert_eq!(
            h.hop,
            fare_progress::goal::hop(f64::from(h.phi_before), f64::from(h.phi_after))
        );
        assert!((h.phi_before - pb).abs() < 1e-6);
        assert!(m.phi_batch(&[]).unwrap().is_empty());
    }

    #[test]
    fn the_wrist_weights_are_shared_and_the_views_ordered() {
        let cfg = GrmConfig::default();
        let m = GrmModel::from_tensors(cfg.clone(), tensors(&cfg, 3)).unwrap();
        let start = RgbImage::from_pixel(64, 64, Rgb([0, 0, 0]));
        let v = views(90);
        let swapped = [v[0].clone(), v[2].clone(), v[1].clone()];
        // Swapping the wrist views changes the feature order, so (almost surely) Φ̂.
        assert_ne!(m.phi(&start, &v).unwrap(), m.phi(&start, &swapped).unwrap());
    }

    #[test]
    fn empty_images_are_refused() {
        let cfg = GrmConfig::default();
        let m = GrmModel::from_tensors(cfg.clone(), tensors(&cfg, 1)).unwrap();
        let mut v = views(1);
        v[2] = RgbImage::new(0, 0);
        let e = m.phi(&RgbImage::new(4, 4), &v).unwrap_err();
        assert!(e.to_string().contains("items[0].views[2]"), "{e}");
    }

    #[test]
    fn tensor_checks() {
        let cfg = GrmConfig::default();
        let mut t = tensors(&cfg, 5);
        t.insert(
            "head.fc3.weight".into(),
            Tensor::zeros((1, 1), DType::F32, &Device::Cpu).unwrap(),
        );
        let e = GrmModel::from_tensors(cfg.clone(), t).unwrap_err();
        assert!(
            e.to_string().contains("`head.fc3.weight`: unexpected"),
            "{e}"
        );
        let mut t = tensors(&cfg, 5);
        t.insert(
            "head.fc2.bias".into(),
            Tensor::new(&[f32::NAN], &Device::Cpu).unwrap(),
        );
        let e = GrmModel::from_tensors(cfg.clone(), t).unwrap_err();
        assert!(
            e.to_string()
                .contains("`head.fc2.bias`: holds a non-finite"),
            "{e}"
        );
        let mut t = tensors(&cfg, 5);
        t.insert(
            "head.fc2.bias".into(),
            Tensor::new(&[1u32], &Device::Cpu).unwrap(),
        );
        let e = GrmModel::from_tensors(cfg.clone(), t).unwrap_err();
        assert!(e.to_string().contains("dtype U32"), "{e}");
        // Half-precision weights are widened.
        let t: HashMap<String, Tensor> = tensors(&cfg, 5)
            .into_iter()
            .map(|(k, v)| (k, v.to_dtype(DType::BF16).unwrap()))
            .collect();
        GrmModel::from_tensors(cfg, t).unwrap();
    }
}
