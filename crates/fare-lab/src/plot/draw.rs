//! The drawing on any plotters backend: the p_t panel, the P_t and P* panel with the
//! recovery and deferral markers, the legend, and one row per recovery (the J panel and
//! where its camera strip goes), with the image height and the thumbnails they need.

use anyhow::Result;
use fare_proto::domain::HypothesisKind;
use image::RgbImage;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::style::{
    committed_label, deferral, hyp_color, kind, name, trigger_label, GREY, P_LOW, P_POS,
    TERM_MOTION, TERM_PROGRESS, TERM_VISUAL,
};
use super::{
    PlotSummary, TracedEpisode, TracedStep, ACC_PANEL_H, FONT, J_PANEL_W, LEGEND_H, MARGIN,
    P_PANEL_H, ROW_H, THUMB_H, TITLE_H,
};

/// Where a thumbnail goes: its top-left pixel and its place in the thumbnail rows.
pub(super) type Slot = (i32, i32, usize, usize);

/// The plot's text in `size` px.
fn text(size: u32) -> TextStyle<'static> {
    TextStyle::from((FONT, size).into_font()).color(&BLACK)
}

/// A y label: two decimals, and no "-0.00".
fn y_label(y: &f64) -> String {
    format!("{:.2}", if y.abs() < 1e-9 { 0.0 } else { *y })
}

/// A panel's axes, the same in every panel: no vertical grid lines, light grey ones at the
/// `y_labels` labelled values (no minor lines), 11 px labels; `x` is how many x labels and
/// how each reads, `x_desc` names the x axis where there is one.
fn draw_mesh<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    x: (usize, &dyn Fn(&f64) -> String),
    y_labels: usize,
    x_desc: Option<&str>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mut mesh = chart.configure_mesh();
    mesh.disable_x_mesh()
        .x_labels(x.0)
        .x_label_formatter(x.1)
        .y_labels(y_labels)
        .y_label_formatter(&y_label)
        .bold_line_style(RGBColor(228, 228, 228))
        .light_line_style(TRANSPARENT)
        .label_style(text(11));
    if let Some(desc) = x_desc {
        mesh.x_desc(desc);
    }
    mesh.draw()
}

/// Draws the plot onto `root` (any plotters backend); returns what it drew and where each
/// thumbnail goes (the caller blits them: the backends differ in how).
pub(super) fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    ep: &TracedEpisode,
    thumbs: &[Vec<(String, RgbImage)>],
) -> Result<(PlotSummary, Vec<Slot>)> {
    let de = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing: {e:?}");
    let (width, height) = root.dim_in_pixel();
    root.fill(&WHITE).map_err(de)?;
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
    draw_mesh(&mut chart, (n.min(25), &x_fmt), 5, None).map_err(de)?;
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
                hyp_color(kind(s.decision.choice)).stroke_width(2),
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
    draw_mesh(
        &mut chart,
        (n.min(25), &x_fmt),
        5,
        Some("chunk (decision step t)"),
    )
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
        let c = hyp_color(kind(d.choice));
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
            d.choice_basis()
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
                .map(|h| name(kind(h.hypothesis)).to_owned())
                .collect();
            let label_of = move |x: &f64| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    labels.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            };
            draw_mesh(&mut chart, (k, &label_of), 4, None).map_err(de)?;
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
                let c = hyp_color(kind(h.hypothesis));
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
pub(super) fn thumbnails(ep: &TracedEpisode) -> Vec<Vec<(String, RgbImage)>> {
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

pub(super) fn image_height(ep: &TracedEpisode) -> u32 {
    let rows = ep.steps.iter().filter(|s| s.decision.triggered).count() as u32;
    MARGIN + TITLE_H + P_PANEL_H + ACC_PANEL_H + LEGEND_H + rows * ROW_H + MARGIN
}
