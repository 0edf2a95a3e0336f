//! What `fare progress-probe` runs: one GRM estimate against a user's endpoint, so they can
//! check their vLLM server before running a robot.
//!
//! For the CLI (about ten lines):
//!
//! ```no_run
//! # async fn cli() -> Result<(), Box<dyn std::error::Error>> {
//! use fare_progress::probe::{progress_probe, ProbeOptions};
//! let mut opts = ProbeOptions::new("http://127.0.0.1:8000/v1", "tanhuajie2001/Robo-Dopamine-GRM-2.0-8B-Preview");
//! opts.instruction = Some("put the cup on the plate".into());          // --instruction
//! opts.before = Some(vec!["b_front.png".into(), "b_left.png".into(), "b_right.png".into()]);
//! opts.after = Some(vec!["a_front.png".into(), "a_left.png".into(), "a_right.png".into()]);
//! let result = progress_probe(&opts).await?;   // Err only for bad arguments/files
//! println!("{}", serde_json::to_string(&result)?);
//! std::process::exit(if result.valid { 0 } else { 1 });
//! # }
//! ```
//!
//! Without `before`/`after` it sends [`synthetic_views`] (a block moving towards a target).

use std::path::PathBuf;
use std::time::Instant;

use image::{Rgb, RgbImage};
use serde::Serialize;

use crate::backend::ProgressBackend;
use crate::config::OpenAiConfig;
use crate::error::{ConfigError, ErrorKind, ProgressError};
use crate::observation::{EpisodeContext, Observation};
use crate::openai::OpenAiBackend;

/// Instruction used when none is given; it matches the synthetic images.
pub const DEFAULT_PROBE_INSTRUCTION: &str = "Push the red block onto the green target.";
/// Synthetic front camera size (RoboTwin `cam_high` after resizing), width × height.
pub const SYNTHETIC_FRONT: (u32, u32) = (320, 256);
/// Synthetic wrist camera size, width × height.
pub const SYNTHETIC_WRIST: (u32, u32) = (160, 128);
/// Where the synthetic block is at `t` = 0 and 1 of [`synthetic_views`] (before, after).
pub const SYNTHETIC_PROBE_TIMES: (f32, f32) = (0.2, 0.6);

/// Arguments of a probe.
#[derive(Debug, Clone)]
pub struct ProbeOptions {
    /// The endpoint settings (base URL, model, timeouts…). [`ProbeOptions::new`] sets
    /// `max_retries = 0` so the probe reports the endpoint's first answer.
    pub config: OpenAiConfig,
    /// The task; default [`DEFAULT_PROBE_INSTRUCTION`].
    pub instruction: Option<String>,
    /// BEFORE image files, one per view in camera order (front, left wrist, right wrist).
    /// Also used as the reference start. Give both `before` and `after`, or neither.
    pub before: Option<Vec<PathBuf>>,
    /// AFTER image files, same order and count as `before`.
    pub after: Option<Vec<PathBuf>>,
}

impl ProbeOptions {
    /// Default settings for `url` (including `/v1`) and `model`, no retries.
    pub fn new(url: impl Into<String>, model: impl Into<String>) -> Self {
        ProbeOptions {
            config: OpenAiConfig {
                max_retries: 0,
                ..OpenAiConfig::new(url, model)
            },
            instruction: None,
            before: None,
            after: None,
        }
    }
}

/// The probe's answer; the CLI prints it as one JSON line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbeResult {
    /// p ∈ [−1, 1] when the answer held a score.
    pub progress: Option<f32>,
    /// Whether the endpoint answered with a parsable score.
    pub valid: bool,
    /// Wall time of the estimate (encode, request, parse) in milliseconds.
    pub latency_ms: f64,
    /// The model's raw answer, when there was one.
    pub raw: Option<String>,
    /// What went wrong, when `valid` is false.
    pub error: Option<String>,
    /// The error's stable name (`timeout`, `connect`, `unparsable`…).
    pub error_kind: Option<ErrorKind>,
}

/// Bad probe arguments (the endpoint's own failures are reported in [`ProbeResult`]).
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// The endpoint settings are invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// An image file could not be read or decoded.
    #[error("`{field}`: cannot read image {path}: {detail}")]
    Image {
        /// The argument, e.g. `--before[1]`.
        field: String,
        /// The file.
        path: String,
        /// The decoder's message.
        detail: String,
    },
    /// Arguments do not fit together.
    #[error("`{field}`: {reason}")]
    Input {
        /// The argument.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

/// Deterministic three-view test images of a red block pushed along a table towards a
/// green target: `t` = 0 at the start, 1 with the block on the target. Front view
/// [`SYNTHETIC_FRONT`], wrist views [`SYNTHETIC_WRIST`].
pub fn synthetic_views(t: f32) -> Vec<RgbImage> {
    let t = t.clamp(0.0, 1.0);
    let front = scene(SYNTHETIC_FRONT, t, 1.0, 0.0);
    let left = scene(SYNTHETIC_WRIST, t, 2.0, -0.25);
    let right = scene(SYNTHETIC_WRIST, t, 2.0, 0.25);
    vec![front, left, right]
}

/// One camera of the synthetic scene: `zoom` magnifies around the block, `pan` shifts the
/// view horizontally (fractions of the width).
fn scene((w, h): (u32, u32), t: f32, zoom: f32, pan: f32) -> RgbImage {
    // Scene coordinates in [0, 1]²: target at (0.75, 0.6), block from (0.2, 0.6) to it.
    let (tx, ty, half_target) = (0.75f32, 0.6f32, 0.08f32);
    let (bx, by, half_block) = (0.2 + (tx - 0.2) * t, ty, 0.05f32);
    let (cx, cy) = if zoom > 1.0 { (bx, by) } else { (0.5, 0.5) };
    RgbImage::from_fn(w, h, |px, py| {
        let u = (px as f32 + 0.5) / w as f32;
        let v = (py as f32 + 0.5) / h as f32;
        let x = cx + (u - 0.5 + pan) / zoom;
        let y = cy + (v - 0.5) / zoom;
        let inside = |ox: f32, oy: f32, r: f32| (x - ox).abs() <= r && (y - oy).abs() <= r;
        if inside(bx, by, half_block) {
            Rgb([200, 30, 30])
        } else if inside(tx, ty, half_target) {
            Rgb([40, 170, 60])
        } else if y < 0.35 {
            // Wall, with a soft vertical gradient.
            let g = (150.0 + 60.0 * y) as u8;
            Rgb([g, g, (g as f32 * 1.05).min(255.0) as u8])
        } else {
            // Wooden table with a faint grain.
            let grain = ((x * 90.0).sin() * 8.0) as i32;
            Rgb([
                (150 + grain).clamp(0, 255) as u8,
                (110 + grain).clamp(0, 255) as u8,
                (70 + grain / 2).clamp(0, 255) as u8,
            ])
        }
    })
}

fn load_views(paths: &[PathBuf], flag: &str) -> Result<Vec<RgbImage>, ProbeError> {
    paths
        .iter()
        .enumerate()
        .map(|(i, p)| {
            image::open(p)
                .map(|img| img.to_rgb8())
                .map_err(|e| ProbeError::Image {
                    field: format!("{flag}[{i}]"),
                    path: p.display().to_string(),
                    detail: e.to_string(),
                })
        })
        .collect()
}

fn observation(views: Vec<RgbImage>, flag: &str) -> Result<Observation, ProbeError> {
    Observation::new(views).map_err(|e| ProbeError::Input {
        field: flag.to_owned(),
        reason: e.to_string(),
    })
}

/// Run one estimate against `opts.config`'s endpoint.
///
/// Returns `Err` only for bad arguments (config, unreadable images, mismatched view counts);
/// an endpoint that fails or answers without a score gives `Ok` with `valid: false`.
pub async fn progress_probe(opts: &ProbeOptions) -> Result<ProbeResult, ProbeError> {
    let (before, after) = match (&opts.before, &opts.after) {
        (Some(b), Some(a)) => {
            if b.len() != a.len() {
                return Err(ProbeError::Input {
                    field: "--after".into(),
                    reason: format!(
                        "{} AFTER images for {} BEFORE images; give one per view for both",
                        a.len(),
                        b.len()
                    ),
                });
            }
            (load_views(b, "--before")?, load_views(a, "--after")?)
        }
        (None, None) => (
            synthetic_views(SYNTHETIC_PROBE_TIMES.0),
            synthetic_views(SYNTHETIC_PROBE_TIMES.1),
        ),
        (Some(_), None) => {
            return Err(ProbeError::Input {
                field: "--after".into(),
                reason: "--before was given without --after".into(),
            })
        }
        (None, Some(_)) => {
            return Err(ProbeError::Input {
                field: "--before".into(),
                reason: "--after was given without --before".into(),
            })
        }
    };
    let backend = OpenAiBackend::new(opts.config.clone())?;
    let views = before.len();
    if views != backend.template().views() {
        return Err(ProbeError::Input {
            field: "--before".into(),
            reason: format!(
                "the prompt template expects {} views per set, got {views}",
                backend.template().views()
            ),
        });
    }
    let before = observation(before, "--before")?;
    let after = observation(after, "--after")?;
    let instruction = opts
        .instruction
        .clone()
        .unwrap_or_else(|| DEFAULT_PROBE_INSTRUCTION.to_owned());
    let ctx =
        EpisodeContext::new(instruction, before.clone(), None).map_err(|e| ProbeError::Input {
            field: "--instruction".into(),
            reason: e.to_string(),
        })?;
    let started = Instant::now();
    let outcome = async { backend.estimate(ctx.hop(&before, &after)?).await }.await;
    let latency_ms = started.elapsed().as_secs_f64() * 1e3;
    Ok(match outcome {
        Ok(est) => ProbeResult {
            progress: Some(est.value),
            valid: true,
            latency_ms,
            raw: est.raw,
            error: None,
            error_kind: None,
        },
        Err(e) => ProbeResult {
            progress: None,
            valid: false,
            latency_ms,
            raw: match &e {
                ProgressError::Unparsable { raw } => Some(raw.clone()),
                _ => None,
            },
            error_kind: Some(e.kind()),
            error: Some(e.to_string()),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_views_are_deterministic_and_move() {
        let a = synthetic_views(0.2);
        assert_eq!(a.len(), 3);
        assert_eq!(a[0].dimensions(), SYNTHETIC_FRONT);
        assert_eq!(a[1].dimensions(), SYNTHETIC_WRIST);
        assert_eq!(a[2].dimensions(), SYNTHETIC_WRIST);
        assert_eq!(a[0], synthetic_views(0.2)[0]);
        assert_ne!(a[0], synthetic_views(0.6)[0]);
        // The red block is visible in every view.
        for v in &a {
            assert!(v.pixels().any(|p| p.0 == [200, 30, 30]));
        }
    }

    #[tokio::test]
    async fn argument_errors() {
        let mut o = ProbeOptions::new("http://127.0.0.1:9/v1", "m");
        o.before = Some(vec!["a.png".into()]);
        assert!(matches!(
            progress_probe(&o).await,
            Err(ProbeError::Input { ref field, .. }) if field == "--after"
        ));
        o.after = Some(vec!["a.png".into(), "b.png".into()]);
        assert!(matches!(
            progress_probe(&o).await,
            Err(ProbeError::Input { ref field, .. }) if field == "--after"
        ));
        o.after = Some(vec!["/nonexistent/a.png".into()]);
        o.before = Some(vec!["/nonexistent/b.png".into()]);
        assert!(matches!(
            progress_probe(&o).await,
            Err(ProbeError::Image { ref field, .. }) if field == "--before[0]"
        ));
        let mut o = ProbeOptions::new("not a url", "m");
        o.config.max_retries = 0;
        assert!(matches!(
            progress_probe(&o).await,
            Err(ProbeError::Config(_))
        ));
    }
}
