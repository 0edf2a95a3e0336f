//! Inputs the server hands to the controller: views at the working resolution, action
//! chunks in robot units, per-step inputs and per-hypothesis results, and the
//! [`Revision`] a hypothesis stands for.
//!
//! All of them are plain serde data so a trace can store them and [`crate::replay()`] can
//! feed them back.

use crate::error::Error;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Largest 8-bit pixel value; RGB8 bytes are divided by it to land in `[0, 1]`.
const RGB8_MAX: f32 = 255.0;
/// Channels of an RGB8 image.
const RGB_CHANNELS: usize = 3;

/// One camera view at the controller's working resolution.
///
/// Row-major, channel-last (`data[(y * width + x) * channels + c]`), values in `[0, 1]`
/// (the paper's pixel MSE is computed on this scale, so `tau_v = 0.06` refers to it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct View {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Channels per pixel (3 for RGB).
    pub channels: usize,
    /// `width * height * channels` values in `[0, 1]`.
    pub data: Vec<f32>,
}

impl View {
    /// Builds a view, checking the data length and that every value is finite and in `[0, 1]`.
    pub fn new(
        width: usize,
        height: usize,
        channels: usize,
        data: Vec<f32>,
    ) -> Result<Self, Error> {
        let view = Self {
            width,
            height,
            channels,
            data,
        };
        view.check_data("view")?;
        Ok(view)
    }

    /// A view with every value equal to `value` (handy for tests and synthetic scenes).
    pub fn filled(width: usize, height: usize, channels: usize, value: f32) -> Result<Self, Error> {
        Self::new(
            width,
            height,
            channels,
            vec![value; width.saturating_mul(height).saturating_mul(channels)],
        )
    }

    /// Converts packed RGB8 bytes (row-major, `width * height * 3`) to a `[0, 1]` view.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self, Error> {
        let expected = width
            .checked_mul(height)
            .and_then(|n| n.checked_mul(RGB_CHANNELS));
        if expected != Some(rgb.len()) {
            return Err(Error::ViewData {
                field: "view".into(),
                reason: format!(
                    "{} RGB8 bytes do not match {width}x{height}x{RGB_CHANNELS}",
                    rgb.len()
                ),
            });
        }
        let data = rgb.iter().map(|&b| f32::from(b) / RGB8_MAX).collect();
        Self::new(width, height, RGB_CHANNELS, data)
    }

    /// Area-average resampling to `width x height` (box filter for integer factors, exact
    /// pixel-coverage weights otherwise). This is how the server should bring camera
    /// images to the working resolution: averaging keeps the mean intensity, so the MSE
    /// thresholds keep their meaning.
    pub fn resize_area(&self, width: usize, height: usize) -> Result<Self, Error> {
        self.check_data("view")?;
        if width == 0 || height == 0 {
            return Err(Error::ViewData {
                field: "view".into(),
                reason: format!("target size {width}x{height} has a zero side"),
            });
        }
        let wx = area_weights(self.width, width);
        let wy = area_weights(self.height, height);
        let c = self.channels;
        // Horizontal pass: height x width' x c.
        let mut horiz = vec![0.0f64; self.height * width * c];
        for y in 0..self.height {
            for (ox, taps) in wx.iter().enumerate() {
                for &(sx, w) in taps {
                    let src = (y * self.width + sx) * c;
                    let dst = (y * width + ox) * c;
                    for ch in 0..c {
                        horiz[dst + ch] += w * f64::from(self.data[src + ch]);
                    }
                }
            }
        }
        // Vertical pass.
        let mut out = vec![0.0f64; height * width * c];
        for (oy, taps) in wy.iter().enumerate() {
            for &(sy, w) in taps {
                for x in 0..width {
                    let src = (sy * width + x) * c;
                    let dst = (oy * width + x) * c;
                    for ch in 0..c {
                        out[dst + ch] += w * horiz[src + ch];
                    }
                }
            }
        }
        // Weights sum to one up to rounding; clamp so the result is a valid view.
        let data = out
            .into_iter()
            .map(|v| (v as f32).clamp(0.0, 1.0))
            .collect();
        Self::new(width, height, c, data)
    }

    /// `WxHxC`, for messages.
    pub fn shape_string(&self) -> String {
        format!("{}x{}x{}", self.width, self.height, self.channels)
    }

    /// Checks sizes, data length and pixel range. `field` prefixes the error path.
    pub(crate) fn check_data(&self, field: &str) -> Result<(), Error> {
        if self.width == 0 || self.height == 0 || self.channels == 0 {
            return Err(Error::ViewData {
                field: field.into(),
                reason: format!("size {} has a zero dimension", self.shape_string()),
            });
        }
        let expected = self
            .width
            .checked_mul(self.height)
            .and_then(|n| n.checked_mul(self.channels));
        if expected != Some(self.data.len()) {
            return Err(Error::ViewData {
                field: field.into(),
                reason: format!(
                    "data has {} values, {} needs {}",
                    self.data.len(),
                    self.shape_string(),
                    expected.map_or_else(|| "more than usize::MAX".into(), |n| n.to_string())
                ),
            });
        }
        if let Some((index, &value)) = self
            .data
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && (0.0..=1.0).contains(*v)))
        {
            return Err(Error::PixelOutOfRange {
                field: field.into(),
                index,
                value,
            });
        }
        Ok(())
    }
}

/// Per output index, the source indices it covers and their normalised weights.
fn area_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f64)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            let lo = o as f64 * scale;
            let hi = (o + 1) as f64 * scale;
            let first = lo.floor() as usize;
            let last = (hi.ceil() as usize).min(src);
            (first..last)
                .filter_map(|s| {
                    let overlap = hi.min((s + 1) as f64) - lo.max(s as f64);
                    (overlap > 0.0).then_some((s, overlap / scale))
                })
                .collect()
        })
        .collect()
}

/// A multi-view observation in the configured camera order (RoboTwin: cam_high, left
/// wrist, right wrist).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// One view per configured camera, in config order.
    pub views: Vec<View>,
}

impl Observation {
    /// Wraps views.
    pub fn new(views: Vec<View>) -> Self {
        Self { views }
    }

    /// Bytes held by the pixel data.
    pub fn bytes(&self) -> usize {
        self.views
            .iter()
            .map(|v| v.data.len() * std::mem::size_of::<f32>())
            .sum()
    }
}

/// The expected shape of one camera view at the working resolution.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSpec {
    /// Camera name (for messages and records).
    pub name: String,
    /// Working width in pixels.
    pub width: usize,
    /// Working height in pixels.
    pub height: usize,
    /// Channels (3 for RGB).
    pub channels: usize,
}

/// Checks an observation against the configured views. `field` prefixes error paths.
pub(crate) fn check_observation(
    obs: &Observation,
    specs: &[ViewSpec],
    field: &str,
) -> Result<(), Error> {
    if obs.views.len() != specs.len() {
        return Err(Error::ViewCount {
            field: format!("{field}.views"),
            expected: specs.len(),
            got: obs.views.len(),
        });
    }
    for (i, (view, spec)) in obs.views.iter().zip(specs).enumerate() {
        let path = format!("{field}.views[{i}]");
        if (view.width, view.height, view.channels) != (spec.width, spec.height, spec.channels) {
            return Err(Error::ViewShape {
                field: path,
                expected_width: spec.width,
                expected_height: spec.height,
                expected_channels: spec.channels,
                width: view.width,
                height: view.height,
                channels: view.channels,
            });
        }
        view.check_data(&path)?;
    }
    Ok(())
}

/// An action chunk in robot units, time-major: `data[t * channels + c]`, shape `[steps, channels]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// Time steps `T` in the chunk.
    pub steps: usize,
    /// Channels `C` per step (16 for RoboTwin).
    pub channels: usize,
    /// `steps * channels` finite values.
    pub data: Vec<f32>,
}

impl ActionChunk {
    /// Wraps time-major `data` of `steps` x `channels` (the argument order of fare-wam's and
    /// the wire's action chunks); validation happens where the controller consumes it.
    pub fn new(data: Vec<f32>, steps: usize, channels: usize) -> Self {
        Self {
            steps,
            channels,
            data,
        }
    }

    /// The actions of step `t` (all channels). Panics only on an out-of-range `t`, which
    /// callers avoid by iterating `0..steps`.
    pub fn step(&self, t: usize) -> &[f32] {
        &self.data[t * self.channels..(t + 1) * self.channels]
    }

    /// Value of channel `c` at step `t`. Callers guarantee a validated chunk.
    pub(crate) fn at(&self, t: usize, c: usize) -> f64 {
        f64::from(self.data[t * self.channels + c])
    }

    /// Checks the shape against the layout's channel count and the optional fixed length.
    pub(crate) fn check(
        &self,
        channels: usize,
        steps: Option<usize>,
        field: &str,
    ) -> Result<(), Error> {
        if self.channels != channels {
            return Err(Error::ActionShape {
                field: field.into(),
                reason: format!("expected {channels} channels, got {}", self.channels),
            });
        }
        match steps {
            Some(t) if self.steps != t => {
                return Err(Error::ActionShape {
                    field: field.into(),
                    reason: format!("expected {t} steps, got {}", self.steps),
                })
            }
            _ if self.steps == 0 => {
                return Err(Error::ActionShape {
                    field: field.into(),
                    reason: "expected at least 1 step, got 0".into(),
                })
            }
            _ => {}
        }
        if self.steps.checked_mul(self.channels) != Some(self.data.len()) {
            return Err(Error::ActionShape {
                field: field.into(),
                reason: format!(
                    "data has {} values, shape [{}, {}] needs {}",
                    self.data.len(),
                    self.steps,
                    self.channels,
                    self.steps.saturating_mul(self.channels)
                ),
            });
        }
        if let Some((index, &value)) = self.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::ActionValue {
                field: field.into(),
                index,
                value,
            });
        }
        Ok(())
    }
}

/// Checks a progress value: finite and in `[-1, 1]` (Eq. 2).
pub(crate) fn check_progress(value: Option<f32>, field: &str) -> Result<Option<f64>, Error> {
    match value {
        None => Ok(None),
        Some(v) if v.is_finite() && (-1.0..=1.0).contains(&v) => Ok(Some(f64::from(v))),
        Some(v) => Err(Error::ProgressOutOfRange {
            field: field.into(),
            value: v,
        }),
    }
}

/// What the server hands over at a chunk boundary, after `n` executed chunks.
///
/// See the crate docs for the indexing: this is `(a_{n-1}, o_n, p_{n-1})`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepInput {
    /// `a_{n-1}`: the chunk the robot just executed, in robot units, `[T, C]`.
    pub executed_actions: ActionChunk,
    /// The measured robot state over that chunk (proprioception), one row per executed
    /// step in the action layout, `[T, C]`; `None` when the robot does not report it.
    /// When present, the admissibility gate's `M_b`, `G_b` are measured on it (the paper's
    /// "recent proprioceptive dynamics of the arm and gripper", §III-A) and `m_q` measures
    /// each predicted chunk from its last row (where the arm is); when absent,
    /// `executed_actions` stands in for both.
    #[serde(default)]
    pub robot_state: Option<ActionChunk>,
    /// `o_n`: the new real observation (its last keyframe) at the working resolution.
    pub observation: Observation,
    /// `p_{n-1} = R(o_{n-1}, o_n, l)` in `[-1, 1]`; `None` when the progress model
    /// failed or is off.
    pub progress: Option<f32>,
}

/// A history revision, i.e. one cache hypothesis (paper §III-C).
///
/// Positions are logical chunk indices of the server's KV cache counted since the episode
/// start or the last committed Reset: chunk position `j` holds `a_j` and the real
/// observation that followed it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Revision {
    /// Keep the full cache (no revision).
    Continue,
    /// Keep cache chunks `0..=anchor` (history through `o_{anchor+1}` and `a_anchor`),
    /// drop the rest, then condition on the current observation.
    Prefix {
        /// Cache position `i*` of the last kept chunk.
        anchor: usize,
    },
    /// Empty cache; the current observation becomes the first frame.
    Reset,
}

impl Revision {
    /// How much history the revision discards: 0 Continue, 1 Prefix, 2 Reset.
    /// Ties between scores go to the smaller degree (see [`crate::score::select`]).
    pub fn degree(&self) -> u8 {
        match self {
            Revision::Continue => 0,
            Revision::Prefix { .. } => 1,
            Revision::Reset => 2,
        }
    }

    /// Whether the revision changes the history (Prefix or Reset).
    pub fn revises(&self) -> bool {
        self.degree() > 0
    }
}

impl fmt::Display for Revision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Revision::Continue => f.write_str("continue"),
            Revision::Prefix { anchor } => write!(f, "prefix(anchor={anchor})"),
            Revision::Reset => f.write_str("reset"),
        }
    }
}

/// What the server generated for one requested hypothesis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HypothesisResult {
    /// Which requested hypothesis this is.
    pub revision: Revision,
    /// `ô_{t,1}`: the first imagined frame, decoded, at the working resolution. `None`
    /// when it was not decoded; then the visual term is dropped for the step.
    pub first_frame: Option<Observation>,
    /// `p̂_q = R(o_t, ô_{t,H}, l)`; `None` when the progress model was unavailable; then the
    /// progress term is dropped for the step.
    pub predicted_progress: Option<f32>,
    /// The predicted action chunk in robot units, `[T, C]` (for `m_q`).
    pub actions: ActionChunk,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_rgb8_scales_to_unit_range() {
        let v = View::from_rgb8(1, 1, &[0, 255, 51]).unwrap();
        assert_eq!(v.data, vec![0.0, 1.0, 0.2]);
        assert!(matches!(
            View::from_rgb8(2, 1, &[0, 1, 2]),
            Err(Error::ViewData { .. })
        ));
    }

    #[test]
    fn resize_area_box_filter_and_fractional() {
        // 4x2 single channel -> 2x1: each output averages a 2x2 block.
        let v = View::new(4, 2, 1, vec![0.0, 0.2, 0.4, 0.6, 0.2, 0.4, 0.6, 0.8]).unwrap();
        let r = v.resize_area(2, 1).unwrap();
        assert!((r.data[0] - 0.2).abs() < 1e-6, "{:?}", r.data);
        assert!((r.data[1] - 0.6).abs() < 1e-6, "{:?}", r.data);
        // 3 -> 2 (fractional): output 0 = (a + 0.5 b) / 1.5, output 1 = (0.5 b + c) / 1.5.
        let v = View::new(3, 1, 1, vec![0.0, 0.6, 0.9]).unwrap();
        let r = v.resize_area(2, 1).unwrap();
        assert!((r.data[0] - 0.2).abs() < 1e-6, "{:?}", r.data);
        assert!((r.data[1] - 0.8).abs() < 1e-6, "{:?}", r.data);
        // Mean intensity is preserved.
        let mean_in: f32 = v.data.iter().sum::<f32>() / 3.0;
        let mean_out: f32 = r.data.iter().sum::<f32>() / 2.0;
        assert!((mean_in - mean_out).abs() < 1e-6);
        assert!(v.resize_area(0, 1).is_err());
    }

    #[test]
    fn view_validation_names_the_problem() {
        assert!(matches!(
            View::new(2, 2, 1, vec![0.0; 3]),
            Err(Error::ViewData { .. })
        ));
        assert!(matches!(
            View::new(1, 1, 1, vec![f32::NAN]),
            Err(Error::PixelOutOfRange { index: 0, .. })
        ));
        assert!(matches!(
            View::new(1, 2, 1, vec![0.5, 1.5]),
            Err(Error::PixelOutOfRange { index: 1, .. })
        ));
        assert!(matches!(
            View::new(0, 2, 1, vec![]),
            Err(Error::ViewData { .. })
        ));
    }

    #[test]
    fn action_check() {
        let a = ActionChunk::new(vec![0.0; 4], 2, 2);
        assert!(a.check(2, None, "a").is_ok());
        assert!(a.check(2, Some(2), "a").is_ok());
        assert!(a.check(3, None, "a").is_err());
        assert!(a.check(2, Some(3), "a").is_err());
        let short = ActionChunk::new(vec![0.0; 3], 2, 2);
        assert!(matches!(
            short.check(2, None, "a"),
            Err(Error::ActionShape { .. })
        ));
        let empty = ActionChunk::new(vec![], 0, 2);
        assert!(empty.check(2, None, "a").is_err());
        let inf = ActionChunk::new(vec![0.0, f32::INFINITY], 1, 2);
        assert!(matches!(
            inf.check(2, None, "a"),
            Err(Error::ActionValue { index: 1, .. })
        ));
    }

    #[test]
    fn progress_check() {
        assert_eq!(check_progress(None, "p").unwrap(), None);
        assert_eq!(check_progress(Some(-1.0), "p").unwrap(), Some(-1.0));
        assert_eq!(check_progress(Some(1.0), "p").unwrap(), Some(1.0));
        for bad in [f32::NAN, f32::INFINITY, 1.0001, -1.5] {
            assert!(matches!(
                check_progress(Some(bad), "p"),
                Err(Error::ProgressOutOfRange { .. })
            ));
        }
    }

    #[test]
    fn revision_serde_is_tagged_and_stable() {
        let s = serde_json::to_string(&Revision::Prefix { anchor: 3 }).unwrap();
        assert_eq!(s, r#"{"kind":"prefix","anchor":3}"#);
        assert_eq!(
            serde_json::to_string(&Revision::Continue).unwrap(),
            r#"{"kind":"continue"}"#
        );
        let back: Revision = serde_json::from_str(r#"{"kind":"reset"}"#).unwrap();
        assert_eq!(back, Revision::Reset);
    }
}
