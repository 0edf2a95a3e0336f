//! The `goal` backend: a deterministic progress estimate from the distance to a goal
//! observation, for sessions that provide one (a simulator can).
//!
//! At the configured working resolution, with pixels in [0, 1]:
//! - d(x) = mean over views v of MSE(x_v, goal_v);
//! - d_0 = d(o_0), the first observation of the episode;
//! - Φ(x) = clamp(1 − d(x)/d_0, 0, 1), so Φ(o_0) = 0 and Φ(goal) = 1;
//! - the hop from BEFORE to AFTER is the relative change of Φ in the sense of Eq. 3:
//!   p = (Φ_a − Φ_b)/(1 − Φ_b) when Φ_a ≥ Φ_b, else (Φ_a − Φ_b)/Φ_b (0 where a denominator
//!   is 0).
//!
//! Integrating these hops with Eq. 3 (P ← P + (1−P)p for p ≥ 0, P ← P + P·p otherwise,
//! P_0 = 0) gives back P_t = Φ(o_t) exactly, up to float rounding: the tests check it.

use async_trait::async_trait;
use image::RgbImage;

use crate::backend::{BackendKind, HealthReport, ProgressBackend, ProgressEstimate};
use crate::config::GoalConfig;
use crate::error::ProgressError;
use crate::imaging::resize_triangle;
use crate::observation::{EpisodeContext, Hop, Observation};

/// Below this d_0 the first observation is taken to equal the goal: one 8-bit level of
/// difference in a single pixel of a 160×128 view already gives d ≈ 2.5e-10.
pub const DEGENERATE_D0: f64 = 1e-12;

/// Channels per pixel of an RGB view.
const CHANNELS: usize = 3;

/// The goal at working resolution plus d_0, memoised per session in the
/// [`EpisodeContext`].
#[derive(Debug)]
pub(crate) struct GoalState {
    goal: Vec<Vec<f32>>,
    d0: f64,
}

/// A view resampled to `width`×`height`, as interleaved RGB `f32` in [0, 1].
///
/// Same size: converted as is. Integer down-scaling factors: exact box (area) average,
/// which is both the right anti-aliasing and fast. Otherwise: a triangle (bilinear) filter.
pub fn to_working(view: &RgbImage, width: u32, height: u32) -> Vec<f32> {
    const SCALE: f32 = 1.0 / 255.0;
    let (w, h) = view.dimensions();
    if (w, h) == (width, height) {
        return view
            .as_raw()
            .iter()
            .map(|&b| f32::from(b) * SCALE)
            .collect();
    }
    if w % width == 0 && h % height == 0 {
        let (fx, fy) = ((w / width) as usize, (h / height) as usize);
        let (w, width, height) = (w as usize, width as usize, height as usize);
        let raw = view.as_raw();
        let norm = SCALE / (fx * fy) as f32;
        let mut out = vec![0.0f32; width * height * CHANNELS];
        for oy in 0..height {
            for ox in 0..width {
                let mut acc = [0u32; CHANNELS];
                for dy in 0..fy {
                    let row = (oy * fy + dy) * w;
                    for dx in 0..fx {
                        let p = (row + ox * fx + dx) * CHANNELS;
                        for c in 0..CHANNELS {
                            acc[c] += u32::from(raw[p + c]);
                        }
                    }
                }
                let o = (oy * width + ox) * CHANNELS;
                for c in 0..CHANNELS {
                    out[o + c] = acc[c] as f32 * norm;
                }
            }
        }
        return out;
    }
    let resized = resize_triangle(view, width, height);
    resized
        .as_raw()
        .iter()
        .map(|&b| f32::from(b) * SCALE)
        .collect()
}

/// Mean squared error of two equally long pixel buffers, accumulated in f64.
pub fn mse(a: &[f32], b: &[f32]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = f64::from(x) - f64::from(y);
            d * d
        })
        .sum();
    sum / a.len().max(1) as f64
}

/// d(x): the mean over views of the per-view MSE.
pub fn mean_view_mse(x: &[Vec<f32>], goal: &[Vec<f32>]) -> f64 {
    let n = x.len().max(1) as f64;
    x.iter().zip(goal).map(|(a, b)| mse(a, b)).sum::<f64>() / n
}

/// Φ(x) = clamp(1 − d/d_0, 0, 1).
pub fn phi(d: f64, d0: f64) -> f64 {
    (1.0 - d / d0).clamp(0.0, 1.0)
}

/// The hop from Φ_before to Φ_after: the relative change that Eq. 3 integrates back to
/// Φ_after. 0 where the denominator is 0 (Φ_b = 1 and Φ_a = 1).
pub fn hop(phi_before: f64, phi_after: f64) -> f64 {
    let delta = phi_after - phi_before;
    let denom = if delta >= 0.0 {
        1.0 - phi_before
    } else {
        phi_before
    };
    if denom <= 0.0 {
        0.0
    } else {
        (delta / denom).clamp(-1.0, 1.0)
    }
}

/// Eq. 3 of the paper: P_t = P_{t−1} + (1 − P_{t−1})·p for p ≥ 0, P_{t−1} + P_{t−1}·p
/// otherwise. Here for tests and documentation; the controller owns the real accumulator.
pub fn integrate(p_prev: f64, p: f64) -> f64 {
    if p >= 0.0 {
        p_prev + (1.0 - p_prev) * p
    } else {
        p_prev + p_prev * p
    }
}

/// The `goal` backend. Stateless: per-session state lives in the [`EpisodeContext`].
#[derive(Debug, Clone)]
pub struct GoalBackend {
    cfg: GoalConfig,
}

impl GoalBackend {
    /// A backend working at `cfg`'s resolution (validate the config first).
    pub fn new(cfg: GoalConfig) -> Self {
        GoalBackend { cfg }
    }

    fn working(&self, obs: &Observation) -> Vec<Vec<f32>> {
        obs.views()
            .iter()
            .map(|v| to_working(v, self.cfg.width, self.cfg.height))
            .collect()
    }

    fn state(&self, ctx: &EpisodeContext) -> Result<std::sync::Arc<GoalState>, ProgressError> {
        let goal = ctx.goal().ok_or(ProgressError::NoGoalObservation)?;
        ctx.goal_state((self.cfg.width, self.cfg.height), || {
            let goal = self.working(goal);
            let d0 = mean_view_mse(&self.working(ctx.reference_start()), &goal);
            if d0 < DEGENERATE_D0 {
                return Err(ProgressError::DegenerateGoal { d0 });
            }
            Ok(GoalState { goal, d0 })
        })
    }

    /// Φ(obs) for this episode: 0 at the first observation, 1 at the goal.
    pub fn phi(&self, ctx: &EpisodeContext, obs: &Observation) -> Result<f64, ProgressError> {
        let state = self.state(ctx)?;
        if obs.num_views() != ctx.num_views() {
            return Err(ProgressError::invalid(
                "views",
                format!(
                    "expected {} views, got {}",
                    ctx.num_views(),
                    obs.num_views()
                ),
            ));
        }
        Ok(phi(
            mean_view_mse(&self.working(obs), &state.goal),
            state.d0,
        ))
    }
}

#[async_trait]
impl ProgressBackend for GoalBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Goal
    }

    async fn estimate(&self, pair: Hop<'_>) -> Result<ProgressEstimate, ProgressError> {
        let started = std::time::Instant::now();
        let state = self.state(pair.ctx())?;
        let phi_b = phi(
            mean_view_mse(&self.working(pair.before()), &state.goal),
            state.d0,
        );
        let phi_a = phi(
            mean_view_mse(&self.working(pair.after()), &state.goal),
            state.d0,
        );
        Ok(ProgressEstimate {
            value: hop(phi_b, phi_a) as f32,
            backend: BackendKind::Goal,
            raw: None,
            attempts: 0,
            latency_ms: started.elapsed().as_secs_f64() * 1e3,
        })
    }

    async fn health(&self) -> HealthReport {
        HealthReport::local(
            BackendKind::Goal,
            "local goal-image distance; needs a goal observation per session",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// A view that blends from `start` (t = 0) to `goal` (t = 1) pixel by pixel, so that d
    /// falls monotonically with t.
    fn blend(start: &RgbImage, goal: &RgbImage, t: f64) -> RgbImage {
        RgbImage::from_fn(start.width(), start.height(), |x, y| {
            let a = start.get_pixel(x, y).0;
            let b = goal.get_pixel(x, y).0;
            Rgb(std::array::from_fn(|c| {
                (f64::from(a[c]) + (f64::from(b[c]) - f64::from(a[c])) * t)
                    .round()
                    .clamp(0.0, 255.0) as u8
            }))
        })
    }

    fn pattern(w: u32, h: u32, seed: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = x.wrapping_mul(31 + seed) ^ y.wrapping_mul(17 + 3 * seed);
            Rgb([
                (v % 251) as u8,
                ((v / 7) % 241) as u8,
                ((x + y + seed) % 256) as u8,
            ])
        })
    }

    fn episode() -> (EpisodeContext, Vec<RgbImage>, Vec<RgbImage>) {
        let sizes = [(320, 256), (160, 128), (160, 128)];
        let start: Vec<RgbImage> = sizes
            .iter()
            .enumerate()
            .map(|(i, &(w, h))| pattern(w, h, i as u32))
            .collect();
        let goal: Vec<RgbImage> = sizes
            .iter()
            .enumerate()
            .map(|(i, &(w, h))| pattern(w, h, 10 + i as u32))
            .collect();
        let ctx = EpisodeContext::new(
            "stack the blocks",
            Observation::new(start.clone()).unwrap(),
            Some(Observation::new(goal.clone()).unwrap()),
        )
        .unwrap();
        (ctx, start, goal)
    }

    fn obs_at(start: &[RgbImage], goal: &[RgbImage], t: f64) -> Observation {
        Observation::new(
            start
                .iter()
                .zip(goal)
                .map(|(s, g)| blend(s, g, t))
                .collect(),
        )
        .unwrap()
    }

    fn backend() -> GoalBackend {
        GoalBackend::new(GoalConfig::default())
    }

    #[test]
    fn hop_formula() {
        assert_eq!(hop(0.0, 0.5), 0.5);
        assert!((hop(0.5, 0.75) - 0.5).abs() < 1e-15);
        assert!((hop(0.5, 0.25) + 0.5).abs() < 1e-15);
        assert_eq!(hop(0.4, 0.0), -1.0);
        assert_eq!(hop(0.3, 1.0), 1.0);
        // Denominators of zero give 0.
        assert_eq!(hop(1.0, 1.0), 0.0);
        assert_eq!(hop(0.0, 0.0), 0.0);
        assert_eq!(phi(2.0, 1.0), 0.0);
        assert_eq!(phi(0.0, 1.0), 1.0);
    }

    #[test]
    fn working_resolution_box_and_resize() {
        let img = RgbImage::from_fn(4, 2, |x, _| Rgb([(x * 60) as u8, 0, 255]));
        let w = to_working(&img, 2, 1);
        assert_eq!(w.len(), 6);
        assert!((w[0] - 30.0 / 255.0).abs() < 1e-6);
        assert!((w[3] - 150.0 / 255.0).abs() < 1e-6);
        assert!((w[2] - 1.0).abs() < 1e-6);
        let w = to_working(&img, 3, 2);
        assert_eq!(w.len(), 18);
        assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!((to_working(&img, 4, 2)[3] - 60.0 / 255.0).abs() < 1e-7);
    }

    /// Integrating the hops with Eq. 3 reproduces Φ along a trajectory that moves towards
    /// the goal, backs off and overshoots the clamp.
    #[test]
    fn integrating_hops_gives_back_phi() {
        let (ctx, start, goal) = episode();
        let b = backend();
        // t < 0 extrapolates away from the goal, past d_0: Φ clamps to 0 there.
        let ts = [
            0.0, 0.1, 0.35, 0.3, 0.3, -0.8, 0.6, 0.2, 0.9, 1.0, 0.95, 1.0,
        ];
        let traj: Vec<Observation> = ts.iter().map(|&t| obs_at(&start, &goal, t)).collect();
        assert_eq!(b.phi(&ctx, &traj[0]).unwrap(), 0.0);
        assert_eq!(b.phi(&ctx, &traj[5]).unwrap(), 0.0);
        assert_eq!(b.phi(&ctx, &traj[9]).unwrap(), 1.0);
        let mut p_acc = 0.0f64;
        for w in traj.windows(2) {
            let phi_b = b.phi(&ctx, &w[0]).unwrap();
            let phi_a = b.phi(&ctx, &w[1]).unwrap();
            p_acc = integrate(p_acc, hop(phi_b, phi_a));
            assert!((p_acc - phi_a).abs() < 1e-12, "P = {p_acc} but Φ = {phi_a}");
        }
        assert!((p_acc - 1.0).abs() < 1e-12);
    }

    #[tokio::test]
    async fn estimates_through_the_trait_integrate_to_phi() {
        let (ctx, start, goal) = episode();
        let b = backend();
        let ts = [0.0, 0.2, 0.5, 0.4, 0.8];
        let traj: Vec<Observation> = ts.iter().map(|&t| obs_at(&start, &goal, t)).collect();
        let mut p_acc = 0.0f64;
        for w in traj.windows(2) {
            let est = b.estimate(ctx.hop(&w[0], &w[1]).unwrap()).await.unwrap();
            assert_eq!(est.backend, BackendKind::Goal);
            assert!((-1.0..=1.0).contains(&est.value));
            p_acc = integrate(p_acc, f64::from(est.value));
            let phi_a = b.phi(&ctx, &w[1]).unwrap();
            assert!((p_acc - phi_a).abs() < 1e-6, "P = {p_acc}, Φ = {phi_a}");
        }
        // Moving away from the goal gives a negative hop.
        let back = b
            .estimate(ctx.hop(&traj[2], &traj[1]).unwrap())
            .await
            .unwrap();
        assert!(back.value < 0.0);
    }

    #[tokio::test]
    async fn errors() {
        let (ctx, start, goal) = episode();
        let b = backend();
        let o = Observation::new(start.clone()).unwrap();
        let no_goal = EpisodeContext::new("t", o.clone(), None).unwrap();
        assert_eq!(
            b.estimate(no_goal.hop(&o, &o).unwrap()).await.unwrap_err(),
            ProgressError::NoGoalObservation
        );
        let degenerate = EpisodeContext::new(
            "t",
            Observation::new(goal.clone()).unwrap(),
            Some(Observation::new(goal.clone()).unwrap()),
        )
        .unwrap();
        assert!(matches!(
            b.estimate(degenerate.hop(&o, &o).unwrap())
                .await
                .unwrap_err(),
            ProgressError::DegenerateGoal { .. }
        ));
        let two = Observation::new(start[..2].to_vec()).unwrap();
        assert!(matches!(
            ctx.hop(&o, &two).unwrap_err(),
            ProgressError::InvalidInput { ref field, .. } if field == "after.views"
        ));
    }
}
