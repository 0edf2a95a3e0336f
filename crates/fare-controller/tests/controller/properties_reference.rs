//! Property test against a reference model: the controller agrees with a model of the
//! trigger (Eq. 3, `s_t`, `k_t`, `P*_t`, `z_t`, `g_t`, the budget) and of anchor retrieval
//! (`beta_t`, `r_min`, Eq. 4, `tau_v`, `i*`), written below directly from §III-A/B as plain
//! loops over the episode's history, sharing no code with the crate, on random progress
//! sequences, motions and view histories.

use crate::common::*;
use fare_controller::{
    ActionChunk, Controller, CounterPolicy, FareConfig, HypothesisResult, Observation, PeakPolicy,
    PrefixProgressPolicy, ResetProgressPolicy, Revision, View,
};
use proptest::prelude::*;

/// The reference model: §III-A and §III-B as plain loops over the episode so far.
///
/// Indexing as in the crate: decision step `t >= 1` receives the outcome of chunk `t - 1`
/// (its executed actions, the observation after it and its progress); `inputs[t - 1]` is
/// that outcome. Missing progress is no evidence: it leaves `P` as it was, neither counts
/// nor breaks a run of `s`/`k`, and gives `z_t = 0`.
mod reference {
    /// One arm of the RoboTwin layout: position channels and the gripper channel.
    pub const ARMS: [([usize; 3], usize); 2] = [([0, 1, 2], 7), ([8, 9, 10], 15)];
    pub const CHANNELS: usize = 16;

    /// A view as raw `[0, 1]` values (one per pixel and channel); an observation is one per camera.
    pub type Obs = Vec<Vec<f32>>;

    #[derive(Debug, Clone)]
    pub struct Input {
        pub p: Option<f64>,
        /// `steps x CHANNELS`, row-major.
        pub actions: Vec<f32>,
        pub observation: Obs,
    }

    #[derive(Debug, Clone, Copy)]
    pub struct Params {
        pub epsilon_p: f64,
        pub n_s: u32,
        pub n_k: u32,
        pub tau_a: f64,
        pub tau_g: f64,
        pub budget: u32,
        pub r_min: usize,
        pub tau_v: f64,
        pub capacity: usize,
        /// `s = k = 0` after a recovery step (else: the paper's history-only counters).
        pub counters_reset: bool,
        /// `P* := P` after a recovery step (else: `P*_t = max_{j <= t} P_j`).
        pub peak_reset: bool,
    }

    /// A chunk in the cache: its position, the step that generated it, `p_i` and `o_{i+1}`.
    #[derive(Debug, Clone)]
    struct Chunk {
        position: usize,
        step: u64,
        p: Option<f64>,
        after: Obs,
    }

    #[derive(Debug, Clone, PartialEq)]
    pub struct Decision {
        pub accumulated: f64,
        pub peak: f64,
        pub s: u32,
        pub k: u32,
        pub z: bool,
        pub g: bool,
        pub triggered: bool,
        /// Anchor search, when recovery runs: current position, `beta_t`, every retained
        /// chunk's (position, step, `d_i` when computed), and `i*`.
        pub current: usize,
        pub beta: Option<usize>,
        pub candidates: Vec<(usize, u64, Option<f64>)>,
        pub anchor: Option<usize>,
    }

    /// What the committed choice did to the cache.
    #[derive(Debug, Clone, Copy)]
    pub enum Commit {
        Continue,
        Prefix(usize),
        Reset,
    }

    pub struct Model {
        params: Params,
        /// `o_0, o_1, ...`: every real observation so far.
        real: Vec<Obs>,
        inputs: Vec<Input>,
        /// `recovered[t - 1]`: whether recovery ran at step `t`.
        recovered: Vec<bool>,
        /// Chunks in the server's cache whose outcome is known, oldest first.
        chunks: Vec<Chunk>,
        /// Chunks in the cache including the last generated one.
        cache_len: usize,
        /// Step at which the last cache chunk was generated.
        last_chunk_step: u64,
    }

    /// Eq. 3.
    fn hop(previous: f64, p: f64) -> f64 {
        let next = if p >= 0.0 {
            previous + (1.0 - previous) * p
        } else {
            previous + previous * p
        };
        // P_t is in [0, 1]; this only absorbs rounding at the ends.
        next.clamp(0.0, 1.0)
    }

    fn mse(a: &[f32], b: &[f32]) -> f64 {
        let mut sum = 0.0;
        for (x, y) in a.iter().zip(b) {
            let d = f64::from(*x) - f64::from(*y);
            sum += d * d;
        }
        sum / a.len() as f64
    }

    impl Model {
        pub fn new(params: Params, o0: Obs) -> Self {
            Self {
                params,
                real: vec![o0],
                inputs: Vec::new(),
                recovered: Vec::new(),
                chunks: Vec::new(),
                cache_len: 1,
                last_chunk_step: 0,
            }
        }

        /// `P_0 .. P_t` for the inputs so far.
        fn accumulated(&self) -> Vec<f64> {
            let mut ps = vec![0.0];
            for input in &self.inputs {
                let last = ps[ps.len() - 1];
                ps.push(match input.p {
                    Some(p) => hop(last, p),
                    None => last,
                });
            }
            ps
        }

        /// The last recovery step before `t`, if any.
        fn last_recovery_before(&self, t: usize) -> Option<usize> {
            (1..t).rev().find(|&r| self.recovered[r - 1])
        }

        /// `P*_{j-1}`: the maximum of `P` over `0..j` (or over `r..j` after a recovery at
        /// step `r` when the peak resets to `P_r`).
        fn peak_before(&self, ps: &[f64], j: usize) -> f64 {
            let from = if self.params.peak_reset {
                self.last_recovery_before(j).unwrap_or(0)
            } else {
                0
            };
            let mut peak = ps[from];
            for &p in &ps[from..j] {
                if p > peak {
                    peak = p;
                }
            }
            peak
        }

        /// Decides step `t = inputs.len() + 1` for `input`; `commit` must follow.
        pub fn decide(&mut self, input: Input) -> Decision {
            let pr = self.params;
            self.inputs.push(input.clone());
            self.real.push(input.observation.clone());
            let t = self.inputs.len();
            let ps = self.accumulated();
            let progress = |j: usize| self.inputs[j - 1].p;

            // Counters: consecutive valid steps ending at t (since the last recovery when
            // they reset), skipping steps without progress.
            let first = if pr.counters_reset {
                self.last_recovery_before(t).map_or(1, |r| r + 1)
            } else {
                1
            };
            let mut s = 0;
            for j in (first..=t).rev() {
                match progress(j) {
                    None => continue,
                    Some(p) if p <= pr.epsilon_p => s += 1,
                    Some(_) => break,
                }
            }
            let mut k = 0;
            for j in (first..=t).rev() {
                if progress(j).is_none() {
                    continue;
                }
                if ps[j] <= self.peak_before(&ps, j) + pr.epsilon_p {
                    k += 1;
                } else {
                    break;
                }
            }
            let peak = self.peak_before(&ps, t).max(ps[t]);
            let z = progress(t).is_some() && (s >= pr.n_s || k >= pr.n_k);

            // g_t over the executed chunk: no arm with M > tau_a and G > tau_g.
            let steps = input.actions.len() / CHANNELS;
            let at = |h: usize, c: usize| f64::from(input.actions[h * CHANNELS + c]);
            let mut g = true;
            for (position, gripper) in ARMS {
                let mut m: f64 = 0.0;
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for h in 0..steps {
                    let mut sq = 0.0;
                    for c in position {
                        let d = at(h, c) - at(0, c);
                        sq += d * d;
                    }
                    m = m.max(sq.sqrt());
                    lo = lo.min(at(h, gripper));
                    hi = hi.max(at(h, gripper));
                }
                if m > pr.tau_a && hi - lo > pr.tau_g {
                    g = false;
                }
            }
            let used = self.recovered.iter().filter(|&&r| r).count() as u32;
            let triggered = z && g && used < pr.budget;

            // The chunk that just finished joins the retained history (bounded).
            let current = self.cache_len;
            let mut retained = self.chunks.clone();
            retained.push(Chunk {
                position: current - 1,
                step: self.last_chunk_step,
                p: input.p,
                after: input.observation.clone(),
            });
            if retained.len() > pr.capacity {
                retained.drain(..retained.len() - pr.capacity);
            }
            let (mut beta, mut candidates, mut anchor) = (None, Vec::new(), None);
            if triggered {
                // beta_t = max{i < t : p_i > epsilon_p} over cache positions.
                for c in &retained {
                    if c.position < current && c.p.is_some_and(|p| p > pr.epsilon_p) {
                        beta = Some(beta.map_or(c.position, |b: usize| b.max(c.position)));
                    }
                }
                // ō_t: the mean of the two latest real observations.
                let a = &self.real[self.real.len() - 1];
                let b = &self.real[self.real.len().saturating_sub(2)];
                let reference: Obs = a
                    .iter()
                    .zip(b)
                    .map(|(va, vb)| {
                        va.iter()
                            .zip(vb)
                            .map(|(x, y)| ((f64::from(*x) + f64::from(*y)) / 2.0) as f32)
                            .collect()
                    })
                    .collect();
                let mut best: Option<(usize, f64)> = None;
                for c in &retained {
                    let admissible_index =
                        beta.is_some_and(|b| c.position <= b) && current - c.position >= pr.r_min;
                    if !admissible_index {
                        candidates.push((c.position, c.step, None));
                        continue;
                    }
                    // Eq. 4: d_i = max_v MSE(ō_t^v, o_{i+1}^v).
                    let mut d: f64 = 0.0;
                    for (view, stored) in reference.iter().zip(&c.after) {
                        d = d.max(mse(view, stored));
                    }
                    candidates.push((c.position, c.step, Some(d)));
                    // Smallest d_i within tau_v; recency breaks ties.
                    let better = match best {
                        None => true,
                        Some((bp, bd)) => d < bd || (d == bd && c.position > bp),
                    };
                    if d <= pr.tau_v && better {
                        best = Some((c.position, d));
                    }
                }
                anchor = best.map(|(position, _)| position);
            }
            self.recovered.push(triggered);
            Decision {
                accumulated: ps[t],
                peak,
                s,
                k,
                z,
                g,
                triggered,
                current,
                beta,
                candidates,
                anchor,
            }
        }

        /// Applies the committed choice of the step just decided.
        pub fn commit(&mut self, choice: Commit) {
            let t = self.inputs.len();
            let input = &self.inputs[t - 1];
            self.chunks.push(Chunk {
                position: self.cache_len - 1,
                step: self.last_chunk_step,
                p: input.p,
                after: input.observation.clone(),
            });
            if self.chunks.len() > self.params.capacity {
                self.chunks.remove(0);
            }
            match choice {
                Commit::Continue => {}
                // Keep positions 0..=i*: the history through o_{i*+1} and a_{i*}.
                Commit::Prefix(anchor) => {
                    self.chunks.retain(|c| c.position <= anchor);
                    self.cache_len = anchor + 1;
                }
                Commit::Reset => {
                    self.chunks.clear();
                    self.cache_len = 0;
                }
            }
            // The chunk generated at this step joins the cache.
            self.cache_len += 1;
            self.last_chunk_step = t as u64;
        }
    }
}

/// One random chunk boundary for the reference comparison.
#[derive(Debug, Clone)]
struct RefStep {
    /// `p` in 1/32 steps (so `p = epsilon_p = 1/32` happens), or missing.
    p: Option<i8>,
    /// Per view: a level index and two bit masks that move pixels by -1/8 or +1/8.
    views: [(u8, u64, u64); 3],
    /// Per arm: motion amplitude index, gripper change index, out-and-back or linear.
    arms: [(u8, u8, bool); 2],
    /// p̂ per hypothesis kind (C, P, R), in quarters, so the choice varies.
    p_hat: [u8; 3],
}

/// Arm motions around `tau_a = 1e-4` and gripper changes around `tau_g = 0.002`.
const AMPLITUDES: [f32; 5] = [0.0, 5e-5, 1e-4, 2e-4, 0.05];
const GRIPPER_CHANGES: [f32; 5] = [0.0, 0.001, 0.002, 0.004, 1.0];

fn ref_step() -> impl Strategy<Value = RefStep> {
    let view = (0u8..5, any::<u64>(), any::<u64>());
    let arm = (0u8..5, 0u8..5, any::<bool>());
    (
        prop_oneof![
            1 => Just(None),
            3 => (-2i8..=2).prop_map(Some),
            3 => (-32i8..=32).prop_map(Some),
        ],
        [view.clone(), view.clone(), view],
        [arm.clone(), arm],
        [0u8..3, 0u8..3, 0u8..3],
    )
        .prop_map(|(p, views, arms, p_hat)| RefStep {
            p,
            views,
            arms,
            p_hat,
        })
}

/// The pixel values of one view: a level in 1/8 steps, some pixels 1/8 darker or lighter
/// (binary fractions, so every MSE is exact and ties are real ties).
fn ref_view(len: usize, (level, down, up): (u8, u64, u64)) -> Vec<f32> {
    let base = 0.25 + 0.125 * f32::from(level);
    (0..len)
        .map(|i| {
            let bit = 1u64 << (i % 64);
            let v = if down & bit != 0 && up & bit == 0 {
                base - 0.125
            } else if up & bit != 0 && down & bit == 0 {
                base + 0.125
            } else {
                base
            };
            v.clamp(0.0, 1.0)
        })
        .collect()
}

fn ref_observation(cfg: &FareConfig, s: &RefStep) -> Observation {
    Observation::new(
        cfg.observation
            .views
            .iter()
            .zip(s.views)
            .map(|(spec, v)| {
                let len = spec.width * spec.height * spec.channels;
                View::new(spec.width, spec.height, spec.channels, ref_view(len, v)).unwrap()
            })
            .collect(),
    )
}

/// Both arms of the RoboTwin layout move along x by an amplitude and change their grippers.
fn ref_actions(s: &RefStep) -> ActionChunk {
    let mut data = vec![0.0f32; T * C];
    for (b, ((position, gripper), (amp, grip, back))) in
        reference::ARMS.iter().zip(s.arms).enumerate()
    {
        let (a, dg) = (AMPLITUDES[amp as usize], GRIPPER_CHANGES[grip as usize]);
        for h in 0..T {
            let f = h as f32 / (T - 1) as f32;
            let f = if back { 1.0 - (2.0 * f - 1.0).abs() } else { f };
            let row = &mut data[h * C..(h + 1) * C];
            row[position[0]] = 0.1 + 0.2 * b as f32 + a * f;
            row[position[1]] = 0.3;
            row[position[2]] = 0.2;
            row[*gripper] = 0.5 + dg * f;
        }
    }
    ActionChunk::new(data, T, C)
}

fn ref_config() -> impl Strategy<Value = FareConfig> {
    (
        any::<bool>(),
        any::<bool>(),
        any::<bool>(),
        1u32..4,
        1u32..5,
        0u32..7,
        1usize..4,
        prop_oneof![Just(64usize), 1usize..8],
    )
        .prop_map(
            |(reset_counters, reset_peak, binary_eps, n_s, n_k, budget, r_min, cap)| {
                let mut cfg = small_config();
                if reset_counters {
                    cfg.after_recovery.counters = CounterPolicy::Reset;
                }
                if reset_peak {
                    cfg.after_recovery.peak = PeakPolicy::ResetToCurrent;
                }
                if binary_eps {
                    cfg.trigger.epsilon_p = 1.0 / 32.0;
                }
                cfg.trigger.n_s = n_s;
                cfg.trigger.n_k = n_k;
                cfg.trigger.max_interventions = budget;
                cfg.anchor.r_min = r_min;
                cfg.observation.history_capacity = cap;
                cfg
            },
        )
}

/// Runs the controller and the reference model side by side; every statistic, the gate,
/// the decision and the anchor search must agree at every step.
fn agree_with_reference(cfg: &FareConfig, steps: &[RefStep]) -> Result<(), TestCaseError> {
    let t = &cfg.trigger;
    let after = &cfg.after_recovery;
    prop_assert_eq!(after.prefix_progress, PrefixProgressPolicy::Keep);
    prop_assert_eq!(after.reset_progress, ResetProgressPolicy::Keep);
    let raw =
        |o: &Observation| -> reference::Obs { o.views.iter().map(|v| v.data.clone()).collect() };
    let o0 = ref_observation(cfg, &steps[0]);
    let mut model = reference::Model::new(
        reference::Params {
            epsilon_p: t.epsilon_p,
            n_s: t.n_s,
            n_k: t.n_k,
            tau_a: t.tau_a,
            tau_g: t.tau_g,
            budget: t.max_interventions,
            r_min: cfg.anchor.r_min,
            tau_v: cfg.anchor.tau_v,
            capacity: cfg.observation.history_capacity,
            counters_reset: after.counters == CounterPolicy::Reset,
            peak_reset: after.peak == PeakPolicy::ResetToCurrent,
        },
        raw(&o0),
    );
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    ctl.start_episode(o0).unwrap();
    for s in &steps[1..] {
        let p = s.p.map(|q| f32::from(q) / 32.0);
        let observation = ref_observation(cfg, s);
        let actions = ref_actions(s);
        let want = model.decide(reference::Input {
            p: p.map(f64::from),
            actions: actions.data.clone(),
            observation: raw(&observation),
        });
        let frame = observation.clone();
        let r = ctl
            .step_with(input(actions, observation, p), |req| {
                req.iter()
                    .map(|q| HypothesisResult {
                        revision: *q,
                        first_frame: Some(frame.clone()),
                        predicted_progress: Some(f32::from(s.p_hat[q.degree() as usize]) / 4.0),
                        actions: moving(),
                    })
                    .collect()
            })
            .unwrap();
        let at = r.step;
        prop_assert!(
            (r.accumulated_progress - want.accumulated).abs() < 1e-12,
            "P at {}: {} vs {}",
            at,
            r.accumulated_progress,
            want.accumulated
        );
        prop_assert!(
            (r.peak_progress - want.peak).abs() < 1e-12,
            "P* at {}: {} vs {}",
            at,
            r.peak_progress,
            want.peak
        );
        prop_assert_eq!(
            (r.stagnation_steps, r.peak_stall_steps),
            (want.s, want.k),
            "s, k at {}",
            at
        );
        prop_assert_eq!(r.stagnant, want.z, "z at {}", at);
        prop_assert_eq!(r.admissible, want.g, "g at {}", at);
        prop_assert_eq!(r.triggered, want.triggered, "r at {}", at);
        match &r.anchor {
            None => prop_assert!(!want.triggered, "no anchor search at {}", at),
            Some(a) => {
                prop_assert!(want.triggered);
                prop_assert_eq!(a.current_position, want.current, "position at {}", at);
                prop_assert_eq!(a.beta, want.beta, "beta at {}", at);
                let got: Vec<(usize, u64, Option<f64>)> = a
                    .candidates
                    .iter()
                    .map(|c| (c.position, c.step, c.distance))
                    .collect();
                prop_assert_eq!(&got, &want.candidates, "candidates at {}", at);
                prop_assert_eq!(a.anchor, want.anchor, "anchor at {}", at);
            }
        }
        let mut requested = Vec::new();
        if want.triggered {
            requested.push(Revision::Continue);
            requested.extend(want.anchor.map(|anchor| Revision::Prefix { anchor }));
            requested.push(Revision::Reset);
        }
        prop_assert_eq!(&r.hypotheses_requested, &requested, "hypotheses at {}", at);
        model.commit(match r.choice {
            Revision::Continue => reference::Commit::Continue,
            Revision::Prefix { anchor } => reference::Commit::Prefix(anchor),
            Revision::Reset => reference::Commit::Reset,
        });
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// The controller agrees with the reference model on random progress sequences,
    /// motions and view histories, under both counter policies and both peak policies.
    #[test]
    fn trigger_and_retrieval_match_the_reference(
        cfg in ref_config(),
        steps in prop::collection::vec(ref_step(), 2..40),
    ) {
        agree_with_reference(&cfg, &steps)?;
    }
}
