//! History-prefix recovery (§III-B): the per-chunk history the controller keeps, the
//! progress boundary `beta_t`, the `r_min` constraint, the visual discrepancy `d_i`
//! (Eq. 4) against the reference `ō_t`, the `tau_v` cut, and the choice of `i*`.

use crate::error::Error;
use crate::record::{AnchorCandidate, AnchorRecord, CandidateStatus};
use crate::types::Observation;
use crate::vision::max_view_mse;
use std::sync::Arc;

/// One executed chunk still in the cache.
#[derive(Debug, Clone, PartialEq)]
pub struct HistoryEntry {
    /// Cache position `i`.
    pub position: usize,
    /// Episode step at which the chunk was generated.
    pub step: u64,
    /// `p_i` of its transition (`None` = unavailable).
    pub progress: Option<f64>,
    /// `P` right after this transition (for [`crate::PrefixProgressPolicy::RollBackToAnchor`]).
    pub accumulated_after: f64,
    /// `o_{i+1}`, the real observation after executing `a_i` (working resolution).
    pub observation_after: Arc<Observation>,
}

/// Parameters of the anchor search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnchorParams {
    /// `epsilon_p` of `beta_t`.
    pub epsilon_p: f64,
    /// `r_min`.
    pub r_min: usize,
    /// `tau_v`.
    pub tau_v: f64,
}

/// Retrieves the anchor `i*`.
///
/// `entries` are the retained history chunks oldest first (cache positions increasing),
/// `current_position` is the cache position of the chunk about to be generated, and
/// `reference` is `ō_t`. In order:
/// 1. `beta_t = max{i < current : p_i > epsilon_p}`;
/// 2. candidates are `i <= beta_t` with `current - i >= r_min`;
/// 3. `d_i = max_v MSE(ō_t^v, o_{i+1}^v)` (Eq. 4), dropped if `d_i > tau_v`;
/// 4. `i*` = smallest `d_i`, ties to the larger (more recent) `i`.
///
/// A candidate that fails several tests is recorded with the first failing one, in the
/// order above.
pub fn retrieve_anchor(
    entries: &[&HistoryEntry],
    current_position: usize,
    reference: &Observation,
    reference_observations: usize,
    params: AnchorParams,
) -> Result<AnchorRecord, Error> {
    let beta = entries
        .iter()
        .filter(|e| e.position < current_position)
        .filter(|e| e.progress.is_some_and(|p| p > params.epsilon_p))
        .map(|e| e.position)
        .max();
    let mut candidates = Vec::with_capacity(entries.len());
    let mut best: Option<(usize, f64)> = None; // (index into candidates, d)
    for e in entries {
        let mut distance = None;
        let status = match beta {
            None => CandidateStatus::NoProgressBoundary,
            Some(b) if e.position > b => CandidateStatus::AfterProgressBoundary,
            Some(_) if current_position.saturating_sub(e.position) < params.r_min => {
                CandidateStatus::TooRecent
            }
            Some(_) => {
                let d = max_view_mse(reference, &e.observation_after)?;
                distance = Some(d);
                if d > params.tau_v {
                    CandidateStatus::TooDissimilar
                } else {
                    // Entries come oldest first, so `<=` hands ties to the more recent one.
                    if best.is_none_or(|(_, bd)| d <= bd) {
                        best = Some((candidates.len(), d));
                    }
                    CandidateStatus::Outranked
                }
            }
        };
        candidates.push(AnchorCandidate {
            position: e.position,
            step: e.step,
            progress: e.progress,
            distance,
            status,
        });
    }
    let anchor = best.map(|(i, _)| {
        candidates[i].status = CandidateStatus::Chosen;
        candidates[i].position
    });
    Ok(AnchorRecord {
        beta,
        current_position,
        reference_observations,
        candidates,
        anchor,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::View;
    use CandidateStatus::*;

    const PARAMS: AnchorParams = AnchorParams {
        epsilon_p: 0.03,
        r_min: 2,
        tau_v: 0.06,
    };

    fn obs(v: f32) -> Arc<Observation> {
        Arc::new(Observation::new(vec![
            View::filled(2, 2, 3, v).unwrap(),
            View::filled(1, 1, 3, v).unwrap(),
        ]))
    }

    fn entry(position: usize, p: Option<f64>, o: f32) -> HistoryEntry {
        HistoryEntry {
            position,
            step: position as u64 + 100,
            progress: p,
            accumulated_after: 0.0,
            observation_after: obs(o),
        }
    }

    fn run(entries: &[HistoryEntry], current: usize, reference: f32) -> AnchorRecord {
        let refs: Vec<&HistoryEntry> = entries.iter().collect();
        retrieve_anchor(&refs, current, &obs(reference), 2, PARAMS).unwrap()
    }

    #[test]
    fn picks_smallest_distance_within_progress_boundary() {
        // Reference 0.5. Distances: (0.5-o)^2 per pixel.
        let h = vec![
            entry(0, Some(0.2), 0.4),  // d = 0.01
            entry(1, Some(0.1), 0.45), // d = 0.0025 -> best
            entry(2, Some(0.0), 0.5),  // after beta = 1 (p <= eps)
            entry(3, Some(-0.1), 0.5), // after beta
        ];
        let r = run(&h, 4, 0.5);
        assert_eq!(r.beta, Some(1));
        assert_eq!(r.anchor, Some(1));
        assert_eq!(
            r.statuses(),
            [
                Outranked,
                Chosen,
                AfterProgressBoundary,
                AfterProgressBoundary
            ]
        );
        assert!((r.candidates[0].distance.unwrap() - 0.01).abs() < 1e-7);
        assert!((r.candidates[1].distance.unwrap() - 0.0025).abs() < 1e-7);
        assert_eq!(r.candidates[1].step, 101);
    }

    #[test]
    fn no_boundary_means_no_anchor() {
        let h = vec![entry(0, Some(0.03), 0.5), entry(1, None, 0.5)];
        let r = run(&h, 4, 0.5);
        assert_eq!(r.beta, None);
        assert_eq!(r.anchor, None);
        assert!(r
            .candidates
            .iter()
            .all(|c| c.status == NoProgressBoundary && c.distance.is_none()));
    }

    #[test]
    fn r_min_boundary() {
        // beta = 2 (the latest positive), current = 4: 4 - 2 = 2 >= r_min -> admissible.
        let h = vec![entry(2, Some(0.5), 0.5), entry(3, Some(0.0), 0.5)];
        let r = run(&h, 4, 0.5);
        assert_eq!(r.anchor, Some(2));
        // current = 3: 3 - 2 = 1 < r_min -> too recent, no anchor.
        let h = vec![entry(2, Some(0.5), 0.5)];
        let r = run(&h, 3, 0.5);
        assert_eq!(r.beta, Some(2));
        assert_eq!(r.anchor, None);
        assert_eq!(r.candidates[0].status, TooRecent);
    }

    #[test]
    fn tau_v_boundary_is_inclusive() {
        // d = 0.25^2 = 0.0625 exactly; keep when tau_v = 0.0625, drop just below.
        let h = [entry(0, Some(0.5), 0.25)];
        let refs: Vec<&HistoryEntry> = h.iter().collect();
        let at = AnchorParams {
            tau_v: 0.0625,
            ..PARAMS
        };
        let r = retrieve_anchor(&refs, 2, &obs(0.5), 2, at).unwrap();
        assert_eq!(r.anchor, Some(0));
        let below = AnchorParams {
            tau_v: 0.0624,
            ..PARAMS
        };
        let r = retrieve_anchor(&refs, 2, &obs(0.5), 2, below).unwrap();
        assert_eq!(r.anchor, None);
        assert_eq!(r.candidates[0].status, TooDissimilar);
        assert_eq!(r.candidates[0].distance, Some(0.0625));
    }

    #[test]
    fn ties_go_to_the_more_recent() {
        // Reference 0.5: 0.375 and 0.625 are both 0.125 away, d = 0.015625 exactly (binary
        // fractions, so the tie is exact); 0.3125 is farther (d = 0.03515625) and the most
        // recent. The tie between positions 0 and 1 goes to 1; recency never beats distance.
        let h = vec![
            entry(0, Some(0.5), 0.375),
            entry(1, Some(0.5), 0.625),
            entry(2, Some(0.5), 0.3125),
        ];
        let r = run(&h, 5, 0.5);
        let d: Vec<_> = r.candidates.iter().map(|c| c.distance).collect();
        assert_eq!(d, vec![Some(0.015625), Some(0.015625), Some(0.03515625)]);
        assert_eq!(r.anchor, Some(1));
        assert_eq!(r.statuses(), [Outranked, Chosen, Outranked]);
        // The older candidate wins when it is closer by any margin.
        let h = vec![
            entry(0, Some(0.5), 0.5),
            entry(1, Some(0.5), 0.5 + 1.0 / 1024.0),
        ];
        let r = run(&h, 3, 0.5);
        assert_eq!(r.anchor, Some(0));
        // Pure tie: identical observations everywhere.
        let h = vec![entry(0, Some(0.5), 0.3), entry(1, Some(0.5), 0.3)];
        let r = run(&h, 3, 0.5);
        assert_eq!(r.anchor, Some(1));
        assert_eq!(r.candidates[0].status, Outranked);
    }
}
