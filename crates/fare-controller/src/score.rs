//! Hypothesis verification score (Eq. 6) and the committed choice `q* = argmax_q J_q`.

use crate::types::Revision;

/// Weights and threshold of Eq. 6.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreParams {
    /// `lambda_c`.
    pub lambda_c: f64,
    /// `lambda_m`.
    pub lambda_m: f64,
    /// `tau_m` (> 0).
    pub tau_m: f64,
}

/// Which terms enter `J` (after dropping unavailable ones).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActiveTerms {
    /// `p̂_q`.
    pub progress: bool,
    /// `-lambda_c e_q`.
    pub visual: bool,
    /// `-lambda_m [tau_m - m_q]_+ / tau_m`.
    pub motion: bool,
}

/// `[tau_m - m]_+ / tau_m`, in `[0, 1]` for `m >= 0`: 1 for a static chunk, 0 once the
/// chunk moves at least `tau_m`.
pub fn motion_shortfall(m: f64, tau_m: f64) -> f64 {
    (tau_m - m).max(0.0) / tau_m
}

/// The contributions of Eq. 6 for one hypothesis and their sum `J_q`:
/// `J_q = p̂_q - lambda_c e_q - lambda_m [tau_m - m_q]_+ / tau_m`.
///
/// Inactive terms contribute nothing and are `None`. An active term needs its input:
/// the caller only activates `progress` / `visual` when `p_hat` / `e` exist.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreParts {
    /// `p̂_q` if active.
    pub progress_term: Option<f64>,
    /// `-lambda_c e_q` if active.
    pub visual_term: Option<f64>,
    /// `-lambda_m [tau_m - m_q]_+ / tau_m` if active.
    pub motion_term: Option<f64>,
    /// `J_q`.
    pub score: f64,
}

/// Computes [`ScoreParts`] (Eq. 6).
pub fn score(
    p_hat: Option<f64>,
    e: Option<f64>,
    m: f64,
    terms: ActiveTerms,
    params: ScoreParams,
) -> ScoreParts {
    let progress_term = p_hat.filter(|_| terms.progress);
    let visual_term = e.filter(|_| terms.visual).map(|e| -params.lambda_c * e);
    let motion_term = terms
        .motion
        .then(|| -params.lambda_m * motion_shortfall(m, params.tau_m));
    let score =
        progress_term.unwrap_or(0.0) + visual_term.unwrap_or(0.0) + motion_term.unwrap_or(0.0);
    ScoreParts {
        progress_term,
        visual_term,
        motion_term,
        score,
    }
}

/// `argmax_q J_q`. Exact ties go to the hypothesis that revises less (Continue, then
/// Prefix, then Reset): when the scores cannot tell the hypotheses apart, keeping more of
/// the executed history is the conservative choice. Returns the index of the winner, or
/// `None` for an empty list.
pub fn select(scored: &[(Revision, f64)]) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, (rev, j)) in scored.iter().enumerate() {
        best = match best {
            None => Some(i),
            Some(b) => {
                let (brev, bj) = scored[b];
                if *j > bj || (*j == bj && rev.degree() < brev.degree()) {
                    Some(i)
                } else {
                    Some(b)
                }
            }
        };
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    const PARAMS: ScoreParams = ScoreParams {
        lambda_c: 2.0,
        lambda_m: 0.10,
        tau_m: 0.01,
    };
    const ALL: ActiveTerms = ActiveTerms {
        progress: true,
        visual: true,
        motion: true,
    };

    #[test]
    fn eq5_hand_computed() {
        // p̂ = 0.6, e = 0.05, m = 0.004:
        // J = 0.6 - 2.0 * 0.05 - 0.10 * (0.01 - 0.004) / 0.01 = 0.6 - 0.1 - 0.06 = 0.44.
        let s = score(Some(0.6), Some(0.05), 0.004, ALL, PARAMS);
        assert!((s.score - 0.44).abs() < 1e-12, "{}", s.score);
        assert!((s.visual_term.unwrap() + 0.1).abs() < 1e-12);
        assert!((s.motion_term.unwrap() + 0.06).abs() < 1e-12);
        // Enough motion: no motion penalty.
        let s = score(Some(0.6), Some(0.05), 0.02, ALL, PARAMS);
        assert!((s.score - 0.5).abs() < 1e-12);
        assert_eq!(s.motion_term, Some(0.0));
        // Static chunk: full penalty lambda_m.
        let s = score(Some(0.0), Some(0.0), 0.0, ALL, PARAMS);
        assert!((s.score + 0.1).abs() < 1e-12);
        // m = tau_m exactly: no penalty.
        assert_eq!(motion_shortfall(0.01, 0.01), 0.0);
    }

    #[test]
    fn terms_can_be_switched_off() {
        let only_p = ActiveTerms {
            progress: true,
            visual: false,
            motion: false,
        };
        let s = score(Some(0.3), Some(0.5), 0.0, only_p, PARAMS);
        assert_eq!(s.score, 0.3);
        assert_eq!((s.visual_term, s.motion_term), (None, None));
        let no_p = ActiveTerms {
            progress: false,
            ..ALL
        };
        let s = score(Some(0.3), Some(0.1), 0.02, no_p, PARAMS);
        assert!((s.score + 0.2).abs() < 1e-12);
        assert_eq!(s.progress_term, None);
    }

    #[test]
    fn select_argmax_and_ties() {
        let p = Revision::Prefix { anchor: 1 };
        assert_eq!(
            select(&[
                (Revision::Continue, 0.25),
                (p, 0.5),
                (Revision::Reset, 0.33)
            ]),
            Some(1)
        );
        assert_eq!(
            select(&[(Revision::Reset, 0.5), (p, 0.5), (Revision::Continue, 0.5)]),
            Some(2)
        );
        assert_eq!(select(&[(Revision::Reset, 0.5), (p, 0.5)]), Some(1));
        assert_eq!(select(&[]), None);
    }
}
