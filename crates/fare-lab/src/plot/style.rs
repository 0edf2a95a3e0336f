//! Colours and labels: per hypothesis, per trigger cause, per deferral, and the colours of
//! the score terms and the p_t bars.

use fare_proto::domain::HypothesisKind;
use fare_proto::v1::{self, DecisionRecord, SkipReason, TriggerReason};
use plotters::style::RGBColor;

/// A wire hypothesis number as the plot draws it (an unknown one as Continue).
pub(super) fn kind(h: i32) -> HypothesisKind {
    match v1::Hypothesis::try_from(h) {
        Ok(v1::Hypothesis::Prefix) => HypothesisKind::Prefix,
        Ok(v1::Hypothesis::Reset) => HypothesisKind::Reset,
        _ => HypothesisKind::Continue,
    }
}

pub(super) fn letter(k: HypothesisKind) -> &'static str {
    match k {
        HypothesisKind::Continue => "C",
        HypothesisKind::Prefix => "P",
        HypothesisKind::Reset => "R",
    }
}

pub(super) fn name(k: HypothesisKind) -> &'static str {
    match k {
        HypothesisKind::Continue => "Continue",
        HypothesisKind::Prefix => "Prefix",
        HypothesisKind::Reset => "Reset",
    }
}

pub(super) fn hyp_color(k: HypothesisKind) -> RGBColor {
    match k {
        HypothesisKind::Continue => RGBColor(90, 90, 200),
        HypothesisKind::Prefix => RGBColor(30, 150, 60),
        HypothesisKind::Reset => RGBColor(210, 60, 40),
    }
}

pub(super) const P_POS: RGBColor = RGBColor(70, 130, 200);
pub(super) const P_LOW: RGBColor = RGBColor(230, 150, 40);
pub(super) const GREY: RGBColor = RGBColor(120, 120, 120);
pub(super) const TERM_PROGRESS: RGBColor = RGBColor(70, 130, 200);
pub(super) const TERM_VISUAL: RGBColor = RGBColor(160, 90, 190);
pub(super) const TERM_MOTION: RGBColor = RGBColor(230, 150, 40);

pub(super) fn trigger_label(r: i32) -> &'static str {
    match TriggerReason::try_from(r).unwrap_or(TriggerReason::None) {
        TriggerReason::None => "-",
        TriggerReason::Stagnation => "s",
        TriggerReason::PeakStall => "k",
        TriggerReason::Both => "s+k",
        TriggerReason::Always => "all",
    }
}

/// Why a detected stagnation did not recover (None: not a deferral).
pub(super) fn deferral(d: &DecisionRecord) -> Option<String> {
    if d.triggered || d.trigger_reason == TriggerReason::None as i32 {
        return None;
    }
    let why: Vec<&str> = d
        .skip_reasons
        .iter()
        .filter_map(|s| match SkipReason::try_from(*s).ok()? {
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

pub(super) fn committed_label(d: &DecisionRecord) -> String {
    match (kind(d.choice), d.anchor) {
        (HypothesisKind::Prefix, Some(a)) => format!("P(i*={a})"),
        (k, _) => letter(k).to_owned(),
    }
}
