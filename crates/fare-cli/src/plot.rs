//! `fare plot TRACE.jsonl -o FILE.png|FILE.svg`: the paper's Fig. 4 for one traced episode.
//!
//! A trace written by `fare serve --trace-dir D` (`D/<session>/trace.jsonl`, see
//! `fare_server::trace`) holds per chunk the server's decision record, the observation's
//! keyframes (by SHA-256, stored as `D/<session>/images/<sha256>.png` with
//! `trace.images = "png"`) and the controller's replay record (o_t at the working resolution
//! and the hypotheses it scored, with their imagined first frames). The plot shows:
//!
//! - p_t as bars (the ±epsilon_p band dashed), then P_t and its peak P* over the chunks;
//! - a vertical line at every step where recovery ran, labelled with what fired it (s for
//!   s_t >= N_s, k for k_t >= N_k, s+k, or "all" without the trigger) and the committed
//!   hypothesis (C, P, R), coloured by the hypothesis; a triangle where stagnation was
//!   detected but recovery deferred, labelled grasp, budget or cool;
//! - one row per recovery: the J of every hypothesis with its terms stacked (p̂, -lambda_c
//!   e, motion penalty; the tick is J, the committed one is starred), and a strip of the top
//!   camera: the real o_t, then the imagined first frame of each hypothesis, when the trace
//!   holds them.
//!
//! Text is rasterised with plotters' `ab_glyph` backend and an embedded DejaVu Sans, so
//! nothing depends on system fonts. [`render`] returns a [`PlotSummary`] of what it drew.

use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{bail, Context, Result};
use base64::Engine as _;
use fare_controller::{RecordedStep, Revision};
use fare_proto::domain::{DecisionRecord, HypothesisKind, SkipReason, TriggerReason};
use image::{ImageEncoder as _, RgbImage};
use plotters::backend::RGBPixel;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// `fare plot` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct PlotArgs {
    /// A session's trace file (`<trace-dir>/<session>/trace.jsonl`).
    pub trace: PathBuf,
    /// Output file: `.png` or `.svg`.
    #[arg(short = 'o', long = "out")]
    pub out: PathBuf,
    /// Image width in pixels.
    #[arg(long, default_value_t = DEFAULT_WIDTH)]
    pub width: u32,
}

/// Default image width.
pub const DEFAULT_WIDTH: u32 = 1200;
const MIN_WIDTH: u32 = 600;
const MARGIN: u32 = 10;
const TITLE_H: u32 = 28;
const P_PANEL_H: u32 = 170;
const ACC_PANEL_H: u32 = 210;
const LEGEND_H: u32 = 46;
const ROW_H: u32 = 170;
const J_PANEL_W: u32 = 420;
const THUMB_H: u32 = 96;
pub(crate) const FONT: &str = "sans-serif";

/// What the plot shows, counted where it is drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotSummary {
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Chunks on the x axis.
    pub steps: usize,
    /// Steps that got a recovery marker.
    pub recoveries: Vec<u64>,
    /// Steps that got a deferral marker, with the reason shown.
    pub deferrals: Vec<(u64, String)>,
    /// Hypothesis bars drawn in the J panels.
    pub hypothesis_bars: usize,
    /// Camera thumbnails drawn (real o_t and imagined frames).
    pub thumbnails: usize,
}

/// One chunk line of a trace.
#[derive(Debug, Clone)]
pub struct TracedStep {
    /// Chunk index (= decision step t).
    pub chunk: u64,
    /// The server's decision record.
    pub decision: DecisionRecord,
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
                let decision: DecisionRecord = serde_json::from_value(line["decision"].clone())
                    .with_context(|| format!("{}: decision", at()))?;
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

pub(crate) fn register_fonts() {
    static FONTS: Once = Once::new();
    FONTS.call_once(|| {
        // The embedded fonts are valid TrueType; a failure would only lose the text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

fn letter(k: HypothesisKind) -> &'static str {
    match k {
        HypothesisKind::Continue => "C",
        HypothesisKind::Prefix => "P",
        HypothesisKind::Reset => "R",
    }
}

fn name(k: HypothesisKind) -> &'static str {
    match k {
        HypothesisKind::Continue => "Continue",
        HypothesisKind::Prefix => "Prefix",
        HypothesisKind::Reset => "Reset",
    }
}

fn hyp_color(k: HypothesisKind) -> RGBColor {
    match k {
        HypothesisKind::Continue => RGBColor(90, 90, 200),
        HypothesisKind::Prefix => RGBColor(30, 150, 60),
        HypothesisKind::Reset => RGBColor(210, 60, 40),
    }
}

const P_POS: RGBColor = RGBColor(70, 130, 200);
const P_LOW: RGBColor = RGBColor(230, 150, 40);
const GREY: RGBColor = RGBColor(120, 120, 120);
const TERM_PROGRESS: RGBColor = RGBColor(70, 130, 200);
const TERM_VISUAL: RGBColor = RGBColor(160, 90, 190);
const TERM_MOTION: RGBColor = RGBColor(230, 150, 40);

fn trigger_label(r: TriggerReason) -> &'static str {
    match r {
        TriggerReason::None => "-",
        TriggerReason::Stagnation => "s",
        TriggerReason::PeakStall => "k",
        TriggerReason::Both => "s+k",
        TriggerReason::Always => "all",
    }
}

/// Why a detected stagnation did not recover (None: not a deferral).
fn deferral(d: &DecisionRecord) -> Option<String> {
    if d.triggered || d.trigger_reason == TriggerReason::None {
        return None;
    }
    let why: Vec<&str> = d
        .skip_reasons
        .iter()
        .filter_map(|s| match s {
            SkipReason::Inadmissible => Some("grasp"),
            SkipReason::BudgetSpent => Some("budget"),
            SkipReason::Cooldown => Some("cool"),
            _ => None,
        })
        .collect();
    Some(if why.is_empty() {
        "?".to_owned()
    } else {
        why.join("+")
    })
}

fn committed_label(d: &DecisionRecord) -> String {
    match (d.choice, d.anchor) {
        (HypothesisKind::Prefix, Some(a)) => format!("P(i*={a})"),
        (k, _) => letter(k).to_owned(),
    }
}

/// Where a thumbnail goes: its top-left pixel and its place in the thumbnail rows.
type Slot = (i32, i32, usize, usize);

/// Draws the plot onto `root` (any plotters backend); returns what it drew and where each
/// thumbnail goes (the caller blits them: the backends differ in how).
fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    ep: &TracedEpisode,
    thumbs: &[Vec<(String, RgbImage)>],
) -> Result<(PlotSummary, Vec<Slot>)> {
    let de = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing: {e:?}");
    let (width, height) = root.dim_in_pixel();
    root.fill(&WHITE).map_err(de)?;
    let text = |size: u32| TextStyle::from((FONT, size).into_font()).color(&BLACK);
    let bold = |size: u32| TextStyle::from((FONT, size, FontStyle::Bold).into_font()).color(&BLACK);
    let n = ep.steps.len();
    let recoveries: Vec<&TracedStep> = ep.steps.iter().filter(|s| s.decision.triggered).collect();
    let mut summary = PlotSummary {
        width,
        height,
        steps: n,
        recoveries: Vec::new(),
        deferrals: Vec::new(),
        hypothesis_bars: 0,
        thumbnails: 0,
    };

    let title = format!(
        "session {}: \"{}\", {} chunks, {} recoveries",
        ep.session_id,
        ep.instruction,
        n,
        recoveries.len()
    );
    root.draw(&Text::new(title, (MARGIN as i32, MARGIN as i32), bold(16)))
        .map_err(de)?;

    let inner_w = width - 2 * MARGIN;
    let x_range = -0.5f64..(n as f64 - 0.5);
    let x_fmt = |x: &f64| format!("{x:.0}");
    let y_fmt = |y: &f64| format!("{:.2}", if y.abs() < 1e-9 { 0.0 } else { *y });
    let grid = RGBColor(228, 228, 228);
    let eps = ep.epsilon_p;

    // Panel 1: p_t bars.
    let top = MARGIN + TITLE_H;
    let area = root.clone().shrink((MARGIN, top), (inner_w, P_PANEL_H));
    let pmax = ep
        .steps
        .iter()
        .filter_map(|s| s.decision.progress)
        .map(|p| f64::from(p).abs())
        .fold(0.1f64, f64::max)
        * 1.15;
    let mut chart = ChartBuilder::on(&area)
        .margin_right(10)
        .x_label_area_size(18)
        .y_label_area_size(48)
        .caption("local progress p_t (dashed: ±ε_p)", text(13))
        .build_cartesian_2d(x_range.clone(), -pmax..pmax)
        .map_err(de)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n.min(25))
        .x_label_formatter(&x_fmt)
        .y_labels(5)
        .y_label_formatter(&y_fmt)
        .bold_line_style(grid)
        .light_line_style(TRANSPARENT)
        .label_style(text(11))
        .draw()
        .map_err(de)?;
    for y in [eps, -eps] {
        chart
            .draw_series(std::iter::once(DashedPathElement::new(
                vec![(x_range.start, y), (x_range.end, y)],
                4,
                4,
                GREY.stroke_width(1),
            )))
            .map_err(de)?;
    }
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(x_range.start, 0.0), (x_range.end, 0.0)],
            BLACK.stroke_width(1),
        )))
        .map_err(de)?;
    for s in &ep.steps {
        let x = s.chunk as f64;
        match s.decision.progress {
            Some(p) => {
                let p = f64::from(p);
                let color = if p > eps { P_POS } else { P_LOW };
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x - 0.35, 0.0), (x + 0.35, p)],
                        color.filled(),
                    )))
                    .map_err(de)?;
            }
            None => {
                chart
                    .draw_series(std::iter::once(Text::new(
                        "n/a",
                        (x, 0.0),
                        text(10).pos(Pos::new(HPos::Center, VPos::Bottom)),
                    )))
                    .map_err(de)?;
            }
        }
    }
    for s in &recoveries {
        let x = s.chunk as f64;
        chart
            .draw_series(std::iter::once(DashedPathElement::new(
                vec![(x, -pmax), (x, pmax)],
                5,
                3,
                hyp_color(s.decision.choice).stroke_width(2),
            )))
            .map_err(de)?;
    }

    // Panel 2: P_t and P*, recovery and deferral markers.
    let top2 = top + P_PANEL_H;
    let area = root.clone().shrink((MARGIN, top2), (inner_w, ACC_PANEL_H));
    let amax = ep
        .steps
        .iter()
        .map(|s| {
            f64::from(
                s.decision
                    .peak_progress
                    .max(s.decision.accumulated_progress),
            )
        })
        .fold(0.1f64, f64::max)
        .min(1.0)
        * 1.25;
    let mut chart = ChartBuilder::on(&area)
        .margin_right(10)
        .x_label_area_size(30)
        .y_label_area_size(48)
        .caption(
            "accumulated progress P_t (solid) and peak P* (dashed); | recovery: cause → committed, ▲ deferred",
            text(13),
        )
        .build_cartesian_2d(x_range.clone(), -0.12 * amax..amax)
        .map_err(de)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n.min(25))
        .x_label_formatter(&x_fmt)
        .x_desc("chunk (decision step t)")
        .y_labels(5)
        .y_label_formatter(&y_fmt)
        .bold_line_style(grid)
        .light_line_style(TRANSPARENT)
        .label_style(text(11))
        .draw()
        .map_err(de)?;
    let acc: Vec<(f64, f64)> = ep
        .steps
        .iter()
        .map(|s| (s.chunk as f64, f64::from(s.decision.accumulated_progress)))
        .collect();
    let peak: Vec<(f64, f64)> = ep
        .steps
        .iter()
        .map(|s| (s.chunk as f64, f64::from(s.decision.peak_progress)))
        .collect();
    chart
        .draw_series(std::iter::once(DashedPathElement::new(
            peak,
            6,
            4,
            BLACK.stroke_width(1),
        )))
        .map_err(de)?;
    chart
        .draw_series(std::iter::once(PathElement::new(
            acc.clone(),
            P_POS.stroke_width(2),
        )))
        .map_err(de)?;
    chart
        .draw_series(
            acc.iter()
                .map(|&(x, y)| Circle::new((x, y), 3, P_POS.filled())),
        )
        .map_err(de)?;
    for s in &recoveries {
        let d = &s.decision;
        let x = s.chunk as f64;
        let c = hyp_color(d.choice);
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x, -0.12 * amax), (x, amax)],
                c.stroke_width(2),
            )))
            .map_err(de)?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("{}→{}", trigger_label(d.trigger_reason), committed_label(d)),
                (x + 0.06, amax * 0.97),
                bold(11).color(&c).pos(Pos::new(HPos::Left, VPos::Top)),
            )))
            .map_err(de)?;
        summary.recoveries.push(s.chunk);
    }
    // Full reasons where they fit, their initials (see the legend) where chunks are dense.
    let short = inner_w / (n as u32).max(1) < 48;
    for s in &ep.steps {
        if let Some(why) = deferral(&s.decision) {
            let shown = if short {
                why.split('+').filter_map(|w| w.chars().next()).collect()
            } else {
                why.clone()
            };
            let x = s.chunk as f64;
            let y = -0.06 * amax;
            chart
                .draw_series(std::iter::once(TriangleMarker::new(
                    (x, y),
                    6,
                    GREY.filled(),
                )))
                .map_err(de)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    shown,
                    (x + 0.12, y),
                    text(10).pos(Pos::new(HPos::Left, VPos::Center)),
                )))
                .map_err(de)?;
            summary.deferrals.push((s.chunk, why));
        }
    }

    // Legend.
    let top3 = top2 + ACC_PANEL_H;
    let mut x = MARGIN as i32 + 4;
    let ly = (top3 + 6) as i32;
    for (label, color) in [
        ("Continue", hyp_color(HypothesisKind::Continue)),
        ("Prefix", hyp_color(HypothesisKind::Prefix)),
        ("Reset", hyp_color(HypothesisKind::Reset)),
        ("p̂ (progress)", TERM_PROGRESS),
        ("−λ_c e (visual)", TERM_VISUAL),
        ("−λ_m [τ_m−m]_+/τ_m (motion)", TERM_MOTION),
    ] {
        root.draw(&Rectangle::new(
            [(x, ly), (x + 12, ly + 12)],
            color.filled(),
        ))
        .map_err(de)?;
        root.draw(&Text::new(label, (x + 16, ly), text(12)))
            .map_err(de)?;
        x += 30 + 8 * label.chars().count() as i32;
    }
    root.draw(&Text::new(
        "cause: s = s_t≥N_s, k = k_t≥N_k, all = no trigger (every step); deferred (▲): g(rasp) \
         = g_t = 0, an arm moves while its gripper changes; b(udget) = interventions spent; \
         c(ool) = cool-down",
        (MARGIN as i32 + 4, ly + 20),
        text(12),
    ))
    .map_err(de)?;

    // One row per recovery: the J panel and the camera strip.
    let mut slots = Vec::new();
    let row_top = top3 + LEGEND_H;
    for (r, s) in recoveries.iter().enumerate() {
        let d = &s.decision;
        let y0 = row_top + r as u32 * ROW_H;
        let area = root
            .clone()
            .shrink((MARGIN, y0), (J_PANEL_W.min(inner_w), ROW_H));
        let caption = format!(
            "t = {}: {} fired, committed {} ({:?})",
            s.chunk,
            trigger_label(d.trigger_reason),
            committed_label(d),
            d.choice_basis
        );
        if d.hypotheses.is_empty() {
            area.draw(&Text::new(caption, (4, 4), text(12)))
                .map_err(de)?;
            area.draw(&Text::new(
                "nothing generated or scored at this step",
                (4, 24),
                text(11),
            ))
            .map_err(de)?;
        } else {
            let mut lo = 0.0f64;
            let mut hi = 0.0f64;
            for h in &d.hypotheses {
                let parts = [h.progress_term, h.visual_term, h.motion_term];
                let pos: f64 = parts.iter().flatten().map(|&v| f64::from(v).max(0.0)).sum();
                let neg: f64 = parts.iter().flatten().map(|&v| f64::from(v).min(0.0)).sum();
                hi = hi.max(pos).max(f64::from(h.score));
                lo = lo.min(neg).min(f64::from(h.score));
            }
            let span = (hi - lo).max(0.05);
            let (lo, hi) = (lo - 0.15 * span, hi + 0.3 * span);
            let k = d.hypotheses.len();
            let mut chart = ChartBuilder::on(&area)
                .margin_right(6)
                .margin_top(4)
                .x_label_area_size(18)
                .y_label_area_size(44)
                .caption(caption, text(12))
                .build_cartesian_2d(-0.5f64..(k as f64 - 0.5), lo..hi)
                .map_err(de)?;
            let labels: Vec<String> = d
                .hypotheses
                .iter()
                .map(|h| name(h.hypothesis).to_owned())
                .collect();
            let label_of = move |x: &f64| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    labels.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            };
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(k)
                .x_label_formatter(&label_of)
                .y_labels(4)
                .y_label_formatter(&y_fmt)
                .bold_line_style(grid)
                .light_line_style(TRANSPARENT)
                .label_style(text(11))
                .draw()
                .map_err(de)?;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(-0.5, 0.0), (k as f64 - 0.5, 0.0)],
                    BLACK.stroke_width(1),
                )))
                .map_err(de)?;
            for (i, h) in d.hypotheses.iter().enumerate() {
                let x = i as f64;
                let (mut up, mut down) = (0.0f64, 0.0f64);
                for (v, color) in [
                    (h.progress_term, TERM_PROGRESS),
                    (h.visual_term, TERM_VISUAL),
                    (h.motion_term, TERM_MOTION),
                ] {
                    let Some(v) = v.map(f64::from) else { continue };
                    let (a, b) = if v >= 0.0 {
                        let a = up;
                        up += v;
                        (a, up)
                    } else {
                        let a = down;
                        down += v;
                        (a, down)
                    };
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(x - 0.3, a), (x + 0.3, b)],
                            color.filled(),
                        )))
                        .map_err(de)?;
                }
                let j = f64::from(h.score);
                let chosen = h.hypothesis == d.choice;
                let c = hyp_color(h.hypothesis);
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x - 0.38, j), (x + 0.38, j)],
                        c.stroke_width(if chosen { 4 } else { 2 }),
                    )))
                    .map_err(de)?;
                let label = format!("J={j:.2}{}", if chosen { " *" } else { "" });
                let style = if chosen { bold(11) } else { text(11) };
                chart
                    .draw_series(std::iter::once(Text::new(
                        label,
                        (x, hi - 0.05 * span),
                        style.color(&c).pos(Pos::new(HPos::Center, VPos::Top)),
                    )))
                    .map_err(de)?;
                summary.hypothesis_bars += 1;
            }
        }

        // The camera strip: o_t, then each hypothesis' imagined first frame.
        let mut tx = (MARGIN + J_PANEL_W + 16) as i32;
        let ty = (y0 + 22) as i32;
        for (j, (label, img)) in thumbs[r].iter().enumerate() {
            let w = img.width() as i32;
            if tx + w > (width - MARGIN) as i32 {
                break;
            }
            root.draw(&Text::new(label.clone(), (tx, ty - 16), text(12)))
                .map_err(de)?;
            root.draw(&Rectangle::new(
                [(tx - 1, ty - 1), (tx + w, ty + img.height() as i32)],
                GREY.stroke_width(1),
            ))
            .map_err(de)?;
            slots.push((tx, ty, r, j));
            summary.thumbnails += 1;
            tx += w + 12;
        }
        if thumbs[r].is_empty() {
            root.draw(&Text::new(
                "(no camera views in the trace)",
                ((MARGIN + J_PANEL_W + 16) as i32, ty),
                text(11),
            ))
            .map_err(de)?;
        }
    }
    Ok((summary, slots))
}

/// The thumbnails of each recovery row: o_t, then each scored hypothesis' first frame.
fn thumbnails(ep: &TracedEpisode) -> Vec<Vec<(String, RgbImage)>> {
    let scale = |img: &RgbImage| {
        let h = THUMB_H;
        let w = (img.width() * h / img.height().max(1)).max(1);
        image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle)
    };
    ep.steps
        .iter()
        .filter(|s| s.decision.triggered)
        .map(|s| {
            let mut row = Vec::new();
            if let Some(o) = &s.top_view {
                row.push((format!("o_{} (real)", s.chunk), scale(o)));
            }
            for (k, img) in &s.imagined {
                row.push((format!("{} imagined", name(*k)), scale(img)));
            }
            row
        })
        .collect()
}

fn image_height(ep: &TracedEpisode) -> u32 {
    let rows = ep.steps.iter().filter(|s| s.decision.triggered).count() as u32;
    MARGIN + TITLE_H + P_PANEL_H + ACC_PANEL_H + LEGEND_H + rows * ROW_H + MARGIN
}

/// Draws `ep` to `out` (`.png` or `.svg`, by extension) at `width` pixels.
pub fn render(ep: &TracedEpisode, out: &Path, width: u32) -> Result<PlotSummary> {
    if width < MIN_WIDTH {
        bail!("--width: at least {MIN_WIDTH} pixels, got {width}");
    }
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    register_fonts();
    let height = image_height(ep);
    let thumbs = thumbnails(ep);
    match ext.as_deref() {
        Some("png") => {
            let mut buf = vec![0u8; (width * height * 3) as usize];
            let summary = {
                let root =
                    BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
                let (summary, slots) = draw(&root, ep, &thumbs)?;
                for (x, y, r, j) in slots {
                    let img = &thumbs[r][j].1;
                    let elem = BitMapElement::<_, RGBPixel>::with_owned_buffer(
                        (x, y),
                        (img.width(), img.height()),
                        img.as_raw().clone(),
                    )
                    .context("thumbnail buffer")?;
                    root.draw(&elem)
                        .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                }
                root.present()
                    .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                summary
            };
            // Best compression with adaptive filters: the plot is mostly flat colour.
            let file = std::fs::File::create(out)
                .with_context(|| format!("cannot write {}", out.display()))?;
            image::codecs::png::PngEncoder::new_with_quality(
                std::io::BufWriter::new(file),
                image::codecs::png::CompressionType::Best,
                image::codecs::png::FilterType::Adaptive,
            )
            .write_image(&buf, width, height, image::ExtendedColorType::Rgb8)
            .with_context(|| format!("cannot write {}", out.display()))?;
            Ok(summary)
        }
        Some("svg") => {
            let mut svg = String::new();
            let (summary, slots) = {
                let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
                let drawn = draw(&root, ep, &thumbs)?;
                root.present()
                    .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                drawn
            };
            // plotters' SVG backend would blit pixel by pixel; embed PNGs instead.
            let mut images = String::new();
            for (x, y, r, j) in slots {
                let img = &thumbs[r][j].1;
                let mut png = Vec::new();
                img.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)?;
                images.push_str(&format!(
                    "<image x=\"{x}\" y=\"{y}\" width=\"{}\" height=\"{}\" href=\"data:image/png;base64,{}\"/>\n",
                    img.width(),
                    img.height(),
                    base64::engine::general_purpose::STANDARD.encode(&png)
                ));
            }
            let end = svg
                .rfind("</svg>")
                .context("the SVG backend wrote no </svg>")?;
            svg.insert_str(end, &images);
            std::fs::write(out, svg).with_context(|| format!("cannot write {}", out.display()))?;
            Ok(summary)
        }
        _ => bail!("-o {}: the output must end in .png or .svg", out.display()),
    }
}

/// `fare plot`: loads the trace, draws it and says what it drew.
pub fn run(args: &PlotArgs, out: &mut dyn Write) -> Result<PlotSummary> {
    let ep = load(&args.trace)?;
    let s = render(&ep, &args.out, args.width)?;
    writeln!(
        out,
        "{}: {}x{}, {} chunks, {} recoveries (steps {}), {} deferrals, {} hypotheses scored, {} camera views",
        args.out.display(),
        s.width,
        s.height,
        s.steps,
        s.recoveries.len(),
        s.recoveries
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        s.deferrals.len(),
        s.hypothesis_bars,
        s.thumbnails
    )?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    use fare_server::auth::ApiKeyAuth;
    use fare_server::config::{Config, ServeArgs, TraceImages};
    use fare_server::progress::ModelProgressFactory;
    use fare_server::server::{self, ServerParts};
    use fare_server::trace::{read_trace, JsonlTraceSink};
    use fare_server::wam::WamEngine;

    /// Records a real episode: the tiny random-weight model served in-process with a PNG
    /// trace, driven by the demo robot (which stalls: its oracle progress stays ~0, and a
    /// large tau_g lifts the grasp gate, so FaRe recovers). Returns the trace file.
    async fn record_episode(dir: &Path, chunks: u32) -> PathBuf {
        let mut cfg = Config::from_layers(
            Some(("tiny.toml", include_str!("../../../config/tiny.toml"))),
            &ServeArgs::default(),
        )
        .unwrap();
        cfg.server.bind = "127.0.0.1:0".parse().unwrap();
        cfg.server.shutdown_grace_s = 1;
        let engine = Arc::new(WamEngine::new(&cfg, None).unwrap());
        let progress = Arc::new(ModelProgressFactory::from_config(&cfg).unwrap());
        let sink = Arc::new(JsonlTraceSink::new(dir, TraceImages::Png).unwrap());
        let running = server::start(
            engine,
            ServerParts {
                config: cfg,
                progress,
                auth: ApiKeyAuth::new(None),
                trace: Some(sink),
                activity: None,
            },
        )
        .await
        .unwrap();
        running.manager.wait_ready().await;
        let opts = crate::demo::DemoOptions {
            failures: fare_sim::FailureConfig::none(),
            server: running.addr.to_string(),
            chunks,
            seed: 3,
            instruction: "put the red block on the green pad".into(),
            trace_dir: None,
            api_key: None,
            encoding: crate::demo::WireEncoding::Rgb8,
            progress_bar: false,
            fare: crate::demo::fare_overrides(&["tau_g=10".into()]).unwrap(),
            fare_enabled: None,
        };
        let mut out = Vec::new();
        crate::demo::run(&opts, &mut out).await.unwrap();
        running.shutdown().await.unwrap();
        let sessions: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(sessions.len(), 1, "{sessions:?}");
        let trace = sessions[0].join("trace.jsonl");
        // The trace writer is a thread of its own: wait for its closing line.
        for _ in 0..200 {
            let closed = read_trace(&trace)
                .map(|l| l.iter().any(|l| l["kind"] == "closed"))
                .unwrap_or(false);
            if closed {
                return trace;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        panic!("{} has no closed line after 10 s", trace.display());
    }

    /// Vertical runs (columns, merged when adjacent) in rows `y0..y1` holding at least
    /// `min` pixels of one of `colors`.
    fn vertical_markers(img: &RgbImage, y0: u32, y1: u32, colors: &[RGBColor], min: u32) -> usize {
        let mut runs = 0;
        let mut inside = false;
        for x in 0..img.width() {
            let count = (y0..y1)
                .filter(|&y| {
                    let p = img.get_pixel(x, y).0;
                    colors.iter().any(|c| p == [c.0, c.1, c.2])
                })
                .count() as u32;
            let hit = count >= min;
            if hit && !inside {
                runs += 1;
            }
            inside = hit;
        }
        runs
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_recorded_trace_renders_as_fig4() {
        let dir = tempfile::tempdir().unwrap();
        let trace = record_episode(&dir.path().join("traces"), 8).await;

        // What the trace holds, read independently of the plot's loader.
        let lines = read_trace(&trace).unwrap();
        let chunks: Vec<&serde_json::Value> =
            lines.iter().filter(|l| l["kind"] == "chunk").collect();
        assert_eq!(chunks.len(), 8);
        let triggered: Vec<u64> = chunks
            .iter()
            .filter(|l| l["decision"]["triggered"] == true)
            .map(|l| l["chunk_index"].as_u64().unwrap())
            .collect();
        assert!(!triggered.is_empty(), "the stalled demo episode recovers");
        let deferred: Vec<u64> = chunks
            .iter()
            .filter(|l| {
                l["decision"]["triggered"] == false && l["decision"]["trigger_reason"] != "none"
            })
            .map(|l| l["chunk_index"].as_u64().unwrap())
            .collect();
        let scored: usize = chunks
            .iter()
            .map(|l| l["decision"]["hypotheses"].as_array().unwrap().len())
            .sum();

        let png = dir.path().join("fig4.png");
        let mut out = Vec::new();
        let args = PlotArgs {
            trace: trace.clone(),
            out: png.clone(),
            width: 1000,
        };
        let s = run(&args, &mut out).unwrap();
        assert_eq!(s.steps, 8);
        assert_eq!(s.recoveries, triggered);
        assert_eq!(
            s.deferrals.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
            deferred
        );
        assert_eq!(s.hypothesis_bars, scored);
        // Per recovery: the real o_t and the imagined first frame of every hypothesis.
        assert_eq!(s.thumbnails, triggered.len() + scored);
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains(&format!("{} recoveries", triggered.len())),
            "{text}"
        );

        // The PNG decodes at the expected size and is not blank.
        let img = image::open(&png).unwrap().into_rgb8();
        assert_eq!((img.width(), img.height()), (1000, s.height));
        assert_eq!(
            s.height,
            MARGIN
                + TITLE_H
                + P_PANEL_H
                + ACC_PANEL_H
                + LEGEND_H
                + ROW_H * triggered.len() as u32
                + MARGIN
        );
        let white = img.pixels().filter(|p| p.0 == [255, 255, 255]).count();
        let total = (img.width() * img.height()) as usize;
        assert!(white < total * 95 / 100, "{white} of {total} pixels white");
        let mut colors: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        colors.sort_unstable();
        colors.dedup();
        assert!(colors.len() > 50, "{} colours", colors.len());
        // One tall vertical line per recovery in the P_t panel, in its hypothesis' colour.
        let top2 = MARGIN + TITLE_H + P_PANEL_H;
        let hyp = [
            hyp_color(HypothesisKind::Continue),
            hyp_color(HypothesisKind::Prefix),
            hyp_color(HypothesisKind::Reset),
        ];
        assert_eq!(
            vertical_markers(&img, top2, top2 + ACC_PANEL_H, &hyp, ACC_PANEL_H / 2),
            triggered.len()
        );

        // SVG: the same drawing, the camera views embedded as PNGs.
        let svg = dir.path().join("fig4.svg");
        let s2 = render(&load(&trace).unwrap(), &svg, 1000).unwrap();
        assert_eq!(s2, s);
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg"), "{}", &text[..text.len().min(80)]);
        assert_eq!(
            text.matches("<image ").count(),
            s.thumbnails,
            "one embedded image per thumbnail"
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.jsonl");
        std::fs::write(&p, "{\"kind\":\"closed\"}\n").unwrap();
        let e = load(&p).unwrap_err().to_string();
        assert!(e.contains("no session line"), "{e}");
        std::fs::write(
            &p,
            "{\"kind\":\"session\",\"session_id\":\"s\"}\nnot json\n",
        )
        .unwrap();
        let e = format!("{:#}", load(&p).unwrap_err());
        assert!(e.contains("line 2"), "{e}");
        std::fs::write(
            &p,
            "{\"kind\":\"session\",\"session_id\":\"s\"}\n{\"kind\":\"chunk\",\"chunk_index\":0,\"decision\":{}}\n",
        )
        .unwrap();
        let e = format!("{:#}", load(&p).unwrap_err());
        assert!(e.contains("line 2: decision"), "{e}");
        let ep = TracedEpisode {
            session_id: "s".into(),
            instruction: String::new(),
            epsilon_p: 0.03,
            steps: Vec::new(),
        };
        let e = render(&ep, &dir.path().join("x.jpg"), 1000)
            .unwrap_err()
            .to_string();
        assert!(e.contains("must end in .png or .svg"), "{e}");
        let e = render(&ep, &dir.path().join("x.png"), 100)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--width"), "{e}");
    }
}
