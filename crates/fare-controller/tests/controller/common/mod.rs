//! Scripted fakes for driving the controller, shared by every test file: synthetic
//! observations, action chunks and hypothesis results with hand-chosen numbers, a
//! controller started on a uniform scene, one scripted step, the scenario [`Driver`] and
//! the tolerance of [`close`].

use fare_controller::{
    ActionChunk, Controller, DecisionRecord, FareConfig, HypothesisResult, Observation, Revision,
    StepInput, View,
};

/// Channels of the RoboTwin layout.
pub const C: usize = 16;
/// Chunk length used in the tests.
pub const T: usize = 8;
/// Left arm x channel and gripper channel in the RoboTwin layout.
pub const LEFT_X: usize = 0;
pub const LEFT_GRIPPER: usize = 7;

/// A uniform observation: every pixel of every configured view equals `value`.
pub fn obs(cfg: &FareConfig, value: f32) -> Observation {
    Observation::new(
        cfg.observation
            .views
            .iter()
            .map(|s| View::filled(s.width, s.height, s.channels, value).unwrap())
            .collect(),
    )
}

/// An observation with one uniform value per view.
pub fn obs_per_view(cfg: &FareConfig, values: &[f32]) -> Observation {
    Observation::new(
        cfg.observation
            .views
            .iter()
            .zip(values)
            .map(|(s, &v)| View::filled(s.width, s.height, s.channels, v).unwrap())
            .collect(),
    )
}

/// A chunk where the left arm moves `dx` along x linearly and the gripper goes from
/// `g0` to `g1`; the right arm is still.
pub fn chunk(dx: f32, g0: f32, g1: f32) -> ActionChunk {
    let mut data = Vec::with_capacity(T * C);
    for t in 0..T {
        let f = t as f32 / (T - 1) as f32;
        let mut row = [0.0f32; C];
        row[LEFT_X] = 0.1 + dx * f;
        row[LEFT_GRIPPER] = g0 + (g1 - g0) * f;
        row[15] = 1.0;
        data.extend_from_slice(&row);
    }
    ActionChunk::new(data, T, C)
}

/// A chunk that moves (so the motion term is satisfied) with a steady gripper: admissible.
pub fn moving() -> ActionChunk {
    chunk(0.05, 1.0, 1.0)
}

/// A chunk that does not move at all.
pub fn still() -> ActionChunk {
    chunk(0.0, 1.0, 1.0)
}

/// A grasp in progress: the arm moves while the gripper closes (inadmissible).
pub fn grasping() -> ActionChunk {
    chunk(0.05, 1.0, 0.0)
}

pub fn input(actions: ActionChunk, observation: Observation, p: Option<f32>) -> StepInput {
    StepInput {
        executed_actions: actions,
        robot_state: None,
        observation,
        progress: p,
    }
}

/// A scripted hypothesis outcome.
#[derive(Debug, Clone, Copy)]
pub struct Outcome {
    /// `p̂` (None = unavailable).
    pub p_hat: Option<f32>,
    /// Offset of the first frame from `o_t` (uniform): `e = offset^2`; None = no frame.
    pub frame_offset: Option<f32>,
    /// Left-arm x motion of the predicted chunk: `m = |dx|`.
    pub dx: f32,
}

impl Outcome {
    pub const fn new(p_hat: f32, frame_offset: f32, dx: f32) -> Self {
        Self {
            p_hat: Some(p_hat),
            frame_offset: Some(frame_offset),
            dx,
        }
    }
}

/// Builds the results for `requested` from a per-kind script, with the first frame
/// uniform at `current + offset` (so `e_q = offset^2` exactly for binary-exact values).
pub fn results(
    cfg: &FareConfig,
    current: f32,
    requested: &[Revision],
    script: impl Fn(&Revision) -> Outcome,
) -> Vec<HypothesisResult> {
    requested
        .iter()
        .map(|r| {
            let o = script(r);
            HypothesisResult {
                revision: *r,
                first_frame: o.frame_offset.map(|d| obs(cfg, current + d)),
                predicted_progress: o.p_hat,
                actions: chunk(o.dx, 1.0, 1.0),
            }
        })
        .collect()
}

/// An outcome that makes every hypothesis equally good: `p̂ = 0`, the first frame equal to
/// `o_t`, the motion term satisfied (ties go to Continue).
pub const NEUTRAL: Outcome = Outcome::new(0.0, 0.0, 0.05);

/// A script that gives the same outcome to every hypothesis.
pub fn same(o: Outcome) -> impl Fn(&Revision) -> Outcome {
    move |_| o
}

/// The paper's config with small views (fast for property tests).
pub fn small_config() -> FareConfig {
    let mut cfg = FareConfig::default();
    for v in &mut cfg.observation.views {
        v.width = 4;
        v.height = 3;
    }
    cfg
}

/// A controller for `cfg` with its episode started on the uniform observation `o0`.
pub fn started_at(cfg: &FareConfig, o0: f32) -> Controller {
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    ctl.start_episode(obs(cfg, o0)).unwrap();
    ctl
}

/// One step: executed `actions`, the new uniform observation `o`, progress `p`; the
/// hypotheses (if asked for) follow `script`, their first frames offset from `o`.
pub fn scripted_step(
    ctl: &mut Controller,
    cfg: &FareConfig,
    actions: ActionChunk,
    o: f32,
    p: Option<f32>,
    script: impl Fn(&Revision) -> Outcome,
) -> DecisionRecord {
    ctl.step_with(input(actions, obs(cfg, o), p), |req| {
        results(cfg, o, req, script)
    })
    .unwrap()
}

/// Tolerance of [`close`].
pub const TOL: f64 = 1e-6;

/// Asserts that `a` and `b` agree within [`TOL`].
pub fn close(a: f64, b: f64) {
    assert!((a - b).abs() < TOL, "{a} != {b}");
}

/// Drives one controller through scripted steps.
pub struct Driver {
    pub cfg: FareConfig,
    pub ctl: Controller,
}

impl Driver {
    pub fn new(cfg: FareConfig, o0: f32) -> Self {
        let ctl = started_at(&cfg, o0);
        Self { cfg, ctl }
    }

    /// One step: executed `actions`, new observation value `o`, progress `p`; hypotheses
    /// (if asked for) follow `script`.
    pub fn step(
        &mut self,
        actions: ActionChunk,
        o: f32,
        p: Option<f32>,
        script: impl Fn(&Revision) -> Outcome,
    ) -> DecisionRecord {
        scripted_step(&mut self.ctl, &self.cfg, actions, o, p, script)
    }

    /// A step where every hypothesis is equally good (ties go to Continue).
    pub fn nominal(&mut self, o: f32, p: Option<f32>) -> DecisionRecord {
        self.step(moving(), o, p, same(NEUTRAL))
    }
}
