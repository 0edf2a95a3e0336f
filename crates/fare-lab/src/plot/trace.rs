//! Reading a trace file (see the [module docs](super)) into a [`TracedEpisode`]: the
//! decision records, the top camera's o_t and the imagined first frames.

use std::path::Path;

use anyhow::{bail, Context, Result};
use fare_controller::{RecordedStep, Revision};
use fare_proto::domain::{HypothesisKind, StepDecision};
use fare_proto::v1;
use image::RgbImage;

/// One chunk line of a trace.
#[derive(Debug, Clone)]
pub struct TracedStep {
    /// Chunk index (= decision step t).
    pub chunk: u64,
    /// The decision record as a client received it (the trace's decision, converted).
    pub decision: v1::DecisionRecord,
    /// The top camera's o_t (the stored PNG, else the working-resolution view), if any.
    pub top_view: Option<RgbImage>,
    /// The imagined first frame of each scored hypothesis (top camera), if recorded.
    pub imagined: Vec<(HypothesisKind, RgbImage)>,
}

/// A traced episode.
#[derive(Debug, Clone)]
pub struct TracedEpisode {
    /// Session id.
    pub session_id: String,
    /// Instruction.
    pub instruction: String,
    /// The session's epsilon_p (the band around p_t = 0 drawn in the plot).
    pub epsilon_p: f64,
    /// Chunks in order.
    pub steps: Vec<TracedStep>,
}

fn kind_of(r: Revision) -> HypothesisKind {
    match r {
        Revision::Continue => HypothesisKind::Continue,
        Revision::Prefix { .. } => HypothesisKind::Prefix,
        Revision::Reset => HypothesisKind::Reset,
    }
}

/// A `[0, 1]` working-resolution view as RGB8.
fn view_rgb(v: &fare_controller::View) -> Option<RgbImage> {
    if v.channels != 3 {
        return None;
    }
    let data = v
        .data
        .iter()
        .map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    RgbImage::from_raw(v.width as u32, v.height as u32, data)
}

/// Reads a trace file (see the module docs). Images that are referenced but missing are
/// skipped; malformed lines are errors naming the line.
pub fn load(path: &Path) -> Result<TracedEpisode> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut session_id = None;
    let mut instruction = String::new();
    let mut epsilon_p = fare_controller::config::EPSILON_P;
    let mut steps = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        if raw.trim().is_empty() {
            continue;
        }
        let at = || format!("{} line {}", path.display(), i + 1);
        let line: serde_json::Value = serde_json::from_str(raw).with_context(at)?;
        match line["kind"].as_str() {
            Some("session") => {
                session_id = line["session_id"].as_str().map(str::to_owned);
                instruction = line["instruction"].as_str().unwrap_or_default().to_owned();
                if let Some(e) = line["fare"]["epsilon_p"].as_f64() {
                    epsilon_p = e;
                }
            }
            Some("chunk") => {
                let chunk = line["chunk_index"]
                    .as_u64()
                    .with_context(|| format!("{}: chunk_index", at()))?;
                let decision: StepDecision = serde_json::from_value(line["decision"].clone())
                    .with_context(|| format!("{}: decision", at()))?;
                let decision = v1::DecisionRecord::from(&decision);
                let recorded: Option<RecordedStep> =
                    match line.get("replay").and_then(|r| r.get("step")) {
                        Some(s) => Some(
                            serde_json::from_value(s.clone())
                                .with_context(|| format!("{}: replay.step", at()))?,
                        ),
                        None => None,
                    };
                let file = line["keyframes"]
                    .as_array()
                    .and_then(|k| k.last())
                    .and_then(|k| k["views"][0]["file"].as_str());
                let stored = file
                    .map(|f| dir.join(f))
                    .filter(|p| p.is_file())
                    .map(|p| {
                        image::open(&p)
                            .map(|i| i.into_rgb8())
                            .with_context(|| format!("{}: {}", at(), p.display()))
                    })
                    .transpose()?;
                let top_view = stored.or_else(|| {
                    recorded
                        .as_ref()
                        .and_then(|r| r.input.observation.views.first())
                        .and_then(view_rgb)
                });
                let imagined = recorded
                    .iter()
                    .flat_map(|r| &r.hypotheses)
                    .filter_map(|h| {
                        let frame = h.first_frame.as_ref()?.views.first()?;
                        Some((kind_of(h.revision), view_rgb(frame)?))
                    })
                    .collect();
                steps.push(TracedStep {
                    chunk,
                    decision,
                    top_view,
                    imagined,
                });
            }
            Some(_) => {}
            None => bail!("{}: no \"kind\"", at()),
        }
    }
    let Some(session_id) = session_id else {
        bail!("{}: no session line (not a fare trace?)", path.display());
    };
    if steps.is_empty() {
        bail!("{}: no chunk lines", path.display());
    }
    Ok(TracedEpisode {
        session_id,
        instruction,
        epsilon_p,
        steps,
    })
}
