//! Progress-aware trigger statistics (§III-A): hop integration of the accumulated
//! progress `P_t` (Eq. 3), the running peak `P*_t`, the stagnation counters `s_t` and
//! `k_t`, and the persistent-stagnation flag `z_t`.
//!
//! Numbers are `f64` internally: inputs are `f32` progress values, and a long episode of
//! products should not drift.

use serde::{Deserialize, Serialize};

/// Eq. 3, the bounded relative update of the accumulated progress:
/// `P_t = P_{t-1} + (1 - P_{t-1}) p_t` if `p_t >= 0`, else `P_{t-1} + P_{t-1} p_t`.
///
/// For `P_{t-1}` in `[0, 1]` and `p_t` in `[-1, 1]` the result is in `[0, 1]` exactly in
/// real arithmetic; the final clamp only removes floating-point rounding at the ends.
pub fn integrate_progress(previous: f64, p: f64) -> f64 {
    let next = if p >= 0.0 {
        previous + (1.0 - previous) * p
    } else {
        previous + previous * p
    };
    next.clamp(0.0, 1.0)
}

/// The trigger's running state: `P`, `P*`, `s`, `k`. Starts at all zeros (`P_0 = 0`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TriggerState {
    /// `P_t`, accumulated progress in `[0, 1]`.
    pub accumulated: f64,
    /// `P*_t = max_{j <= t} P_j`, the running peak (the initial `P_0 = 0` included).
    pub peak: f64,
    /// `s_t`: consecutive valid steps with `p <= epsilon_p`.
    pub stagnation_steps: u32,
    /// `k_t`: consecutive valid steps whose `P_t` did not exceed the previous peak
    /// `P*_{t-1}` by more than `epsilon_p`.
    pub peak_stall_steps: u32,
}

impl TriggerState {
    /// The state after one valid progress value `p` (already checked to be in `[-1, 1]`).
    ///
    /// - `P_t` by Eq. 3;
    /// - `s_t = s_{t-1} + 1` if `p_t <= epsilon_p`, else 0;
    /// - `k_t = k_{t-1} + 1` if `P_t <= P*_{t-1} + epsilon_p`, else 0;
    /// - `P*_t = max(P*_{t-1}, P_t)`.
    pub fn advance(&self, p: f64, epsilon_p: f64) -> TriggerState {
        let accumulated = integrate_progress(self.accumulated, p);
        let stagnation_steps = if p <= epsilon_p {
            self.stagnation_steps.saturating_add(1)
        } else {
            0
        };
        let peak_stall_steps = if accumulated > self.peak + epsilon_p {
            0
        } else {
            self.peak_stall_steps.saturating_add(1)
        };
        TriggerState {
            accumulated,
            peak: self.peak.max(accumulated),
            stagnation_steps,
            peak_stall_steps,
        }
    }

    /// `z_t = [s_t >= N_s  or  k_t >= N_k]`, with which of the two fired.
    pub fn stagnation(&self, n_s: u32, n_k: u32) -> Stagnation {
        let by_s = self.stagnation_steps >= n_s;
        let by_k = self.peak_stall_steps >= n_k;
        Stagnation {
            z: by_s || by_k,
            by_s,
            by_k,
        }
    }
}

/// The persistent-stagnation flag and its causes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stagnation {
    /// `z_t`.
    pub z: bool,
    /// `s_t >= N_s`.
    pub by_s: bool,
    /// `k_t >= N_k`.
    pub by_k: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f64 = 0.03;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} != {b}");
    }

    #[test]
    fn eq3_hand_computed() {
        // Positive: 0.5 + (1 - 0.5) * 0.4 = 0.7.
        close(integrate_progress(0.5, 0.4), 0.7);
        // Negative: 0.5 + 0.5 * (-0.4) = 0.3.
        close(integrate_progress(0.5, -0.4), 0.3);
        // From P_0 = 0 a negative value keeps 0; a positive one gives p.
        close(integrate_progress(0.0, -0.7), 0.0);
        close(integrate_progress(0.0, 0.25), 0.25);
        // Extremes.
        close(integrate_progress(0.3, 1.0), 1.0);
        close(integrate_progress(0.3, -1.0), 0.0);
        close(integrate_progress(1.0, -0.5), 0.5);
        // p = 0 is the "p >= 0" branch and leaves P unchanged.
        close(integrate_progress(0.42, 0.0), 0.42);
    }

    #[test]
    fn counters_hand_computed() {
        let mut st = TriggerState::default();
        // p = 0.3: P = 0.3 > 0 + eps -> k = 0; p > eps -> s = 0.
        st = st.advance(0.3, EPS);
        close(st.accumulated, 0.3);
        close(st.peak, 0.3);
        assert_eq!((st.stagnation_steps, st.peak_stall_steps), (0, 0));
        // p = 0.03 (= eps, counts as stagnant): P = 0.3 + 0.7 * 0.03 = 0.321 <= 0.33.
        st = st.advance(0.03, EPS);
        close(st.accumulated, 0.321);
        close(st.peak, 0.321);
        assert_eq!((st.stagnation_steps, st.peak_stall_steps), (1, 1));
        // p = 0.05: s resets; P = 0.321 + 0.679 * 0.05 = 0.35495 <= 0.321 + 0.03 = 0.351? No,
        // 0.35495 > 0.351 -> k resets too.
        st = st.advance(0.05, EPS);
        close(st.accumulated, 0.35495);
        assert_eq!((st.stagnation_steps, st.peak_stall_steps), (0, 0));
        // p = -0.2: P = 0.35495 * 0.8 = 0.28396; peak stays.
        st = st.advance(-0.2, EPS);
        close(st.accumulated, 0.28396);
        close(st.peak, 0.35495);
        assert_eq!((st.stagnation_steps, st.peak_stall_steps), (1, 1));
        let z = st.stagnation(2, 3);
        assert!(!z.z);
        st = st.advance(0.0, EPS);
        let z = st.stagnation(2, 3);
        assert!(z.z && z.by_s && !z.by_k);
    }

    #[test]
    fn k_boundary_is_strictly_more_than_eps() {
        // Binary-exact numbers: eps = 1/16, peak = 1/2.
        let eps = 0.0625;
        let st = TriggerState {
            accumulated: 0.5,
            peak: 0.5,
            stagnation_steps: 0,
            peak_stall_steps: 2,
        };
        // 0.5 + 0.5 * 0.125 = 0.5625 = peak + eps exactly: not "more than eps" -> k grows.
        let at = st.advance(0.125, eps);
        assert_eq!(at.accumulated, 0.5625);
        assert_eq!(at.peak_stall_steps, 3);
        assert_eq!(at.peak, 0.5625, "the peak still follows max P");
        // 0.5 + 0.5 * 0.25 = 0.625 > 0.5625 -> k resets.
        assert_eq!(st.advance(0.25, eps).peak_stall_steps, 0);
        // s boundary: p = eps exactly counts as stagnant, just above does not.
        assert_eq!(st.advance(eps, eps).stagnation_steps, 1);
        assert_eq!(st.advance(0.0626, eps).stagnation_steps, 0);
    }
}
