//! `fare-lab plot TRACE.jsonl -o FILE.png|FILE.svg`: the paper's Fig. 4 for one traced episode.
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
//!
//! # Layout
//! - this file: the command ([`PlotArgs`], [`run`]), the image layout and [`PlotSummary`];
//! - `trace`: reading a trace file into a [`TracedEpisode`] ([`load`]);
//! - `style`: colours and labels of hypotheses, causes and deferrals;
//! - `draw`: the panels, the legend and the recovery rows, on any plotters backend;
//! - `output`: the PNG and SVG files, with the camera thumbnails blitted or embedded
//!   ([`render`]).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Once;

use anyhow::Result;
use plotters::style::FontStyle;

mod draw;
mod output;
mod style;
#[cfg(test)]
mod tests;
mod trace;

pub use output::render;
pub use trace::{load, TracedEpisode, TracedStep};

/// `fare-lab plot` arguments.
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

pub(crate) fn register_fonts() {
    static FONTS: Once = Once::new();
    FONTS.call_once(|| {
        // The embedded fonts are valid TrueType; a failure would only lose the text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

/// `fare-lab plot`: loads the trace, draws it and says what it drew.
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
