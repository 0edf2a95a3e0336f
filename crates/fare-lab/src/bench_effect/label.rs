//! Counterfactual labels of a recovery (`--label-hypotheses`): which hypothesis, committed
//! at an episode's first recovery, would have led to success.
//!
//! The episode is run again from its seed once per hypothesis, through the same server and
//! session code, with the variant's settings plus four overrides that make the controller
//! commit that hypothesis at its first triggered step without scoring anything, and recover
//! no more after it:
//!
//! | forced | overrides |
//! |---|---|
//! | Continue | `verification = false`, hypotheses {C} |
//! | Prefix | `verification = false`, `prefix = true`, hypotheses {C, P} (Continue when no anchor qualifies) |
//! | Reset | `verification = false`, hypotheses {C, R} |
//!
//! and `max_interventions = 1`, `budget_without_trigger = true` in all three. Nothing that
//! decides the steps before the first trigger depends on these settings (the trigger, the
//! gate and the noise of Continue are the variant's), and the noise of each hypothesis is
//! keyed by its kind, so each forced run reproduces the variant's episode up to that step and
//! commits the very candidate the variant generated there for that hypothesis. Each label
//! records the chunk at which its forced run recovered, so a run that diverged earlier shows
//! as such instead of being counted.
//!
//! All three labels share one definition (the forced hypothesis, then the base policy to the
//! end of the episode), so they compare with each other; the variant's own outcome may differ
//! from its chosen hypothesis' label when it recovered again later.

use std::collections::BTreeMap;

use fare_proto::v1::{self, Hypothesis};
use serde::Serialize;

use crate::closed_loop::{hypothesis_name, EpisodeOutcome};

/// The hypotheses a label forces, in order.
pub const FORCED: [Hypothesis; 3] = [Hypothesis::Continue, Hypothesis::Prefix, Hypothesis::Reset];

/// The variant's session settings with the overrides that force `h` at the first recovery.
pub fn forced_settings(variant: &v1::FareSettings, h: Hypothesis) -> v1::FareSettings {
    let mut s = variant.clone();
    s.verification = Some(false);
    s.max_interventions = Some(1);
    s.budget_without_trigger = Some(true);
    let (prefix, set) = match h {
        Hypothesis::Prefix => (true, vec![Hypothesis::Continue, Hypothesis::Prefix]),
        Hypothesis::Reset => (false, vec![Hypothesis::Continue, Hypothesis::Reset]),
        _ => (false, vec![Hypothesis::Continue]),
    };
    s.prefix = Some(prefix);
    s.hypotheses = set.into_iter().map(|h| h as i32).collect();
    s
}

/// The chunk of an episode's first committed recovery, and what it committed.
pub fn first_recovery(ep: &EpisodeOutcome) -> Option<(u64, &'static str)> {
    ep.chunks
        .iter()
        .find(|c| c.decision.triggered)
        .map(|c| (c.chunk, hypothesis_name(c.decision.choice)))
}

/// What one forced run did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Forced {
    /// The chunk of the forced run's first recovery (the label counts only when it equals
    /// the variant's).
    pub chunk: Option<u64>,
    /// What it committed there (`continue` for a forced Prefix without an anchor).
    pub committed: String,
    /// Whether the task then succeeded.
    pub success: bool,
    /// Oracle progress Φ at its end.
    pub final_phi: f32,
}

impl Forced {
    /// The forced run `ep`'s record.
    pub fn of(ep: &EpisodeOutcome) -> Self {
        let first = first_recovery(ep);
        Forced {
            chunk: first.map(|f| f.0),
            committed: first.map_or("-", |f| f.1).to_owned(),
            success: ep.success(),
            final_phi: ep.final_phi,
        }
    }
}

/// The labels of one episode's first recovery.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HypothesisLabel {
    /// The chunk of the variant's first recovery.
    pub chunk: u64,
    /// What the variant committed there.
    pub chosen: String,
    /// Per forced hypothesis (`continue`, `prefix`, `reset`).
    pub forced: BTreeMap<String, Forced>,
}

impl HypothesisLabel {
    /// Whether every forced run recovered first at the variant's chunk.
    pub fn consistent(&self) -> bool {
        self.forced.values().all(|f| f.chunk == Some(self.chunk))
    }

    /// Whether forcing `name` succeeded (and really committed it).
    pub fn succeeds(&self, name: &str) -> bool {
        self.forced
            .get(name)
            .is_some_and(|f| f.success && f.committed == name)
    }

    /// Whether some forced hypothesis succeeded (on a consistent label).
    pub fn some_succeeds(&self) -> bool {
        self.consistent() && self.forced.keys().any(|name| self.succeeds(name))
    }
}

/// The labels of a variant, summed.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LabelSummary {
    /// Episodes with at least one recovery, hence labelled.
    pub episodes: usize,
    /// Of those, labels whose forced runs did not all recover first at the variant's chunk
    /// (left out of every count below).
    pub inconsistent: usize,
    /// Successes when the hypothesis was forced (Prefix: only where an anchor existed).
    pub success_if: BTreeMap<String, usize>,
    /// Episodes in which no anchor qualified, so a forced Prefix was a Continue.
    pub prefix_without_anchor: usize,
    /// Episodes in which some hypothesis succeeds.
    pub some_succeeds: usize,
    /// Episodes in which the hypothesis the variant chose succeeds when forced.
    pub chosen_succeeds: usize,
    /// Episodes in which the chosen hypothesis is among the best (it succeeds, or none does).
    pub chosen_is_best: usize,
    /// Episodes the variant itself completed.
    pub variant_successes: usize,
}

impl LabelSummary {
    /// Sums `labels`, each with the variant's own outcome.
    pub fn of<'a>(labels: impl IntoIterator<Item = (&'a HypothesisLabel, bool)>) -> Self {
        let mut s = LabelSummary::default();
        for h in FORCED {
            s.success_if.insert(hypothesis_name(h as i32).to_owned(), 0);
        }
        for (l, success) in labels {
            s.episodes += 1;
            if !l.consistent() {
                s.inconsistent += 1;
                continue;
            }
            for (name, n) in s.success_if.iter_mut() {
                *n += usize::from(l.succeeds(name));
            }
            let some = l.some_succeeds();
            if l.forced
                .get("prefix")
                .is_some_and(|f| f.committed != "prefix")
            {
                s.prefix_without_anchor += 1;
            }
            let chosen = l.succeeds(&l.chosen);
            s.some_succeeds += usize::from(some);
            s.chosen_succeeds += usize::from(chosen);
            s.chosen_is_best += usize::from(chosen || !some);
            s.variant_successes += usize::from(success);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn forced(chunk: u64, committed: &str, success: bool) -> Forced {
        Forced {
            chunk: Some(chunk),
            committed: committed.into(),
            success,
            final_phi: 0.5,
        }
    }

    #[test]
    fn forced_settings_leave_one_choice_and_one_recovery() {
        let variant = v1::FareSettings {
            trigger: Some(true),
            verification: Some(true),
            hypotheses: FORCED.iter().map(|h| *h as i32).collect(),
            tau_g: Some(0.05),
            ..Default::default()
        };
        for h in FORCED {
            let s = forced_settings(&variant, h);
            assert_eq!(s.verification, Some(false));
            assert_eq!(s.max_interventions, Some(1));
            assert_eq!(s.budget_without_trigger, Some(true));
            // The variant's trigger settings stay.
            assert_eq!((s.trigger, s.tau_g), (Some(true), Some(0.05)));
            assert_eq!(s.hypotheses[0], Hypothesis::Continue as i32);
        }
        let p = forced_settings(&variant, Hypothesis::Prefix);
        assert_eq!(p.prefix, Some(true));
        assert_eq!(p.hypotheses.len(), 2);
        let r = forced_settings(&variant, Hypothesis::Reset);
        assert_eq!(r.prefix, Some(false));
        assert_eq!(r.hypotheses[1], Hypothesis::Reset as i32);
        assert_eq!(
            forced_settings(&variant, Hypothesis::Continue).hypotheses,
            vec![Hypothesis::Continue as i32]
        );
    }

    #[test]
    fn summary_counts_consistent_labels_only() {
        let good = HypothesisLabel {
            chunk: 4,
            chosen: "reset".into(),
            forced: [
                ("continue".to_owned(), forced(4, "continue", false)),
                // No anchor: the forced Prefix committed Continue, and its success is not
                // Prefix's.
                ("prefix".to_owned(), forced(4, "continue", true)),
                ("reset".to_owned(), forced(4, "reset", true)),
            ]
            .into(),
        };
        let mut wrong_choice = good.clone();
        wrong_choice.chosen = "continue".into();
        let mut none = good.clone();
        none.chosen = "continue".into();
        none.forced.get_mut("reset").unwrap().success = false;
        let mut diverged = good.clone();
        diverged.forced.get_mut("reset").unwrap().chunk = Some(3);
        let s = LabelSummary::of([
            (&good, true),
            (&wrong_choice, false),
            (&none, false),
            (&diverged, true),
        ]);
        assert_eq!((s.episodes, s.inconsistent), (4, 1));
        assert_eq!(s.success_if["reset"], 2);
        assert_eq!(s.success_if["prefix"], 0);
        assert_eq!(s.success_if["continue"], 0);
        assert_eq!(s.prefix_without_anchor, 3);
        assert_eq!(s.some_succeeds, 2);
        assert_eq!(s.chosen_succeeds, 1);
        // `none`: nothing would have succeeded, so its choice is among the best.
        assert_eq!(s.chosen_is_best, 2);
        assert_eq!(s.variant_successes, 1);
    }
}
