//! The statistics of the benchmarks (`fare bench`, `fare-lab bench-effect`): means and
//! quantiles, Wilson intervals for success rates, and for the paired difference against
//! `base` a seeded bootstrap over episodes plus the exact McNemar test on the discordant
//! pairs. Pure functions, no I/O.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// z of a two-sided 95% interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Bootstrap resamples of the paired difference.
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;

/// The 95% Wilson score interval of `successes` out of `n` (`[0, 1]` when `n` is 0).
pub fn wilson(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (k, n) = (successes as f64, n as f64);
    let p = k / n;
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The paired comparison of a variant against `base` on the same seeds.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Paired {
    /// Mean of (variant success − base success) over the episodes.
    pub diff: f64,
    /// 95% percentile-bootstrap interval of `diff` (episodes resampled with replacement).
    pub ci95: [f64; 2],
    /// Episodes the variant solved and base did not.
    pub wins: usize,
    /// Episodes base solved and the variant did not.
    pub losses: usize,
    /// Two-sided exact McNemar p-value (binomial test of `wins` against `wins + losses`
    /// at one half).
    pub mcnemar_p: f64,
}

/// Compares `variant` with `base`, episode by episode (both in seed order, same length).
/// The bootstrap is seeded by `seed`, so the same outcomes give the same interval.
pub fn paired(variant: &[bool], base: &[bool], seed: u64) -> Paired {
    assert_eq!(
        variant.len(),
        base.len(),
        "paired outcomes on the same seeds"
    );
    let n = variant.len();
    let d: Vec<i32> = variant
        .iter()
        .zip(base)
        .map(|(&v, &b)| i32::from(v) - i32::from(b))
        .collect();
    let wins = d.iter().filter(|&&x| x > 0).count();
    let losses = d.iter().filter(|&&x| x < 0).count();
    if n == 0 {
        return Paired {
            diff: 0.0,
            ci95: [0.0, 0.0],
            wins,
            losses,
            mcnemar_p: 1.0,
        };
    }
    let diff = d.iter().map(|&x| f64::from(x)).sum::<f64>() / n as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut means: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
        .map(|_| {
            let s: i64 = (0..n).map(|_| i64::from(d[rng.random_range(0..n)])).sum();
            s as f64 / n as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (means.len() - 1) as f64).round() as usize).min(means.len() - 1)];
    Paired {
        diff,
        ci95: [at(0.025), at(0.975)],
        wins,
        losses,
        mcnemar_p: mcnemar_exact(wins, losses),
    }
}

/// Two-sided exact McNemar p-value: P(|X − m/2| ≥ |b − m/2|) for X ~ Binomial(m, 1/2),
/// m = b + c.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let m = b + c;
    if m == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // P(X <= k) with log-space binomial terms, doubled, capped at 1.
    let ln_half_m = -(m as f64) * std::f64::consts::LN_2;
    let mut ln_choose = 0.0f64; // ln C(m, 0)
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            ln_choose += ((m - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_m).exp();
    }
    (2.0 * tail).min(1.0)
}

/// The `q`-quantile (0..=1) of `values` by the nearest-rank rule; 0 for none.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = (q * v.len() as f64).ceil().max(1.0) as usize;
    v[rank.min(v.len()) - 1]
}

/// The mean of `values`; 0 for none.
pub fn mean(values: &[f64]) -> f64 {
    if values.is_empty() {
        0.0
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 50/100: 0.4038..0.5962 (Wilson 1927, as tabulated by e.g. statsmodels).
        let [lo, hi] = wilson(50, 100);
        assert!(
            (lo - 0.4038).abs() < 1e-4 && (hi - 0.5962).abs() < 1e-4,
            "{lo} {hi}"
        );
        // 0/10: 0..0.2775; 10/10: 0.7225..1.
        let [lo, hi] = wilson(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{lo} {hi}");
        let [lo, hi] = wilson(10, 10);
        assert!(
            (lo - 0.7225).abs() < 1e-4 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
    }

    #[test]
    fn mcnemar_matches_the_binomial() {
        // b=1, c=9: 2 * P(X<=1 | 10, 0.5) = 2 * 11/1024.
        assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // b=0, c=6: 2/64.
        assert!((mcnemar_exact(0, 6) - 2.0 / 64.0).abs() < 1e-12);
    }

    #[test]
    fn paired_counts_and_brackets_the_difference() {
        let base = [false, false, true, true, false, false, true, false];
        let var = [true, false, true, false, true, true, true, false];
        let p = paired(&var, &base, 7);
        assert_eq!((p.wins, p.losses), (3, 1));
        assert!((p.diff - 2.0 / 8.0).abs() < 1e-12);
        assert!(p.ci95[0] <= p.diff && p.diff <= p.ci95[1], "{p:?}");
        assert!(p.ci95[0] < p.ci95[1]);
        // Deterministic from the seed.
        assert_eq!(paired(&var, &base, 7), p);
        // Identical outcomes: no difference, a degenerate interval.
        let same = paired(&base, &base, 7);
        assert_eq!(
            (same.diff, same.ci95, same.mcnemar_p),
            (0.0, [0.0, 0.0], 1.0)
        );
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 10.0);
        assert_eq!(quantile(&v, 0.95), 19.0);
        assert_eq!(quantile(&v, 1.0), 20.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(mean(&[1.0, 2.0, 6.0]), 3.0);
    }
}
