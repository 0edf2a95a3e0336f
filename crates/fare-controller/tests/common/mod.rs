//! Scripted fakes for driving the controller: synthetic observations, action chunks and
//! hypothesis results with hand-chosen numbers.
#![allow(dead_code)]

use fare_controller::{
    ActionChunk, FareConfig, HypothesisResult, Observation, Revision, StepInput, View,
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
    ActionChunk::new(T, C, data)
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
