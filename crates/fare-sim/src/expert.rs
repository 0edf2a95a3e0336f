//! A scripted expert with noise: approach, descend, close, lift, carry, place, release,
//! retreat.
//!
//! It is closed-loop on the true world state (the block's pose, who holds it), so it also
//! recovers from injected failures: after a missed grasp, a slip or a nudge it opens,
//! rises and starts over. It uses the arm on the block's side (the left arm for x < 0) and
//! leaves the other at rest. Its actions are absolute end-effector targets in the world
//! frame of [`crate::world`] (metres; yaw-only quaternions), spaced so that every step is
//! reachable: the executed action equals the command.
//!
//! Noise, all drawn from the seed: per episode the speed, the hover and carry heights, the
//! grasp and place offsets, the grasp depth and the gripper ramp lengths; per step a small
//! jitter of the position.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::world::{home, yaw_quat, Sim, BLOCK_REST_Z, MAX_STEP_M};

/// The expert's noise ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// Speed per step (metres), drawn per episode from this range.
    pub speed_m: [f32; 2],
    /// Hover height over the block (metres).
    pub hover_m: [f32; 2],
    /// Carry height (metres).
    pub carry_m: [f32; 2],
    /// Largest horizontal grasp offset from the block centre (metres, per axis).
    pub grasp_offset_m: f32,
    /// Largest horizontal place offset from the pad centre (metres, per axis).
    pub place_offset_m: f32,
    /// End-effector height for the grasp (metres).
    pub grasp_z_m: [f32; 2],
    /// End-effector height when releasing over the pad (metres).
    pub place_z_m: [f32; 2],
    /// Steps to close or open the gripper.
    pub gripper_steps: [u32; 2],
    /// Standard deviation of the per-step position jitter (metres).
    pub jitter_m: f32,
    /// Largest yaw change per step (radians).
    pub yaw_rate: f32,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            speed_m: [0.006, 0.009],
            hover_m: [0.09, 0.13],
            carry_m: [0.10, 0.14],
            grasp_offset_m: 0.008,
            place_offset_m: 0.012,
            grasp_z_m: [BLOCK_REST_Z - 0.005, BLOCK_REST_Z + 0.005],
            place_z_m: [BLOCK_REST_Z + 0.005, BLOCK_REST_Z + 0.015],
            gripper_steps: [4, 8],
            jitter_m: 0.0005,
            yaw_rate: 0.05,
        }
    }
}

impl ExpertConfig {
    /// No noise at all: midpoints of every range, no offsets, no jitter.
    pub fn noiseless() -> Self {
        let d = Self::default();
        let mid = |r: [f32; 2]| {
            let m = (r[0] + r[1]) / 2.0;
            [m, m]
        };
        Self {
            speed_m: mid(d.speed_m),
            hover_m: mid(d.hover_m),
            carry_m: mid(d.carry_m),
            grasp_offset_m: 0.0,
            place_offset_m: 0.0,
            grasp_z_m: mid(d.grasp_z_m),
            place_z_m: mid(d.place_z_m),
            gripper_steps: [6, 6],
            jitter_m: 0.0,
            yaw_rate: d.yaw_rate,
        }
    }
}

/// What the expert is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// To the hover point above the block, aligning the yaw.
    Approach,
    /// Down to the grasp height.
    Descend,
    /// Closing the gripper.
    Close,
    /// Up to the carry height.
    Lift,
    /// Over the pad.
    Carry,
    /// Down to the release height.
    Place,
    /// Opening the gripper.
    Release,
    /// Up, then home.
    Retreat,
    /// Opening and rising after a failure, then approach again.
    Recover,
    /// At home after success.
    Done,
}

/// The scripted expert for one episode.
#[derive(Debug, Clone)]
pub struct Expert {
    arm: usize,
    stage: Stage,
    speed: f32,
    hover: f32,
    carry: f32,
    grasp_offset: [f32; 2],
    place_offset: [f32; 2],
    grasp_z: f32,
    place_z: f32,
    ramp: u32,
    counter: u32,
    jitter: Normal<f32>,
    jitter_on: bool,
    yaw_rate: f32,
    rng: ChaCha8Rng,
}

fn in_range(rng: &mut ChaCha8Rng, r: [f32; 2]) -> f32 {
    if r[1] > r[0] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

fn sym(rng: &mut ChaCha8Rng, m: f32) -> f32 {
    if m > 0.0 {
        rng.random_range(-m..=m)
    } else {
        0.0
    }
}

/// The yaw congruent to `target` modulo 90° that is nearest to `current` (a square block
/// can be gripped every quarter turn).
fn nearest_quarter(current: f32, target: f32) -> f32 {
    let q = std::f32::consts::FRAC_PI_2;
    target + ((current - target) / q).round() * q
}

impl Expert {
    /// An expert for the scene `sim` with noise drawn from `seed`.
    pub fn new(sim: &Sim, seed: u64, cfg: &ExpertConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6578_7065_7274_2121); // "expert!!"
        let arm = if sim.arms.len() > 1 && sim.block.pos[0] >= 0.0 {
            1
        } else {
            0
        };
        let speed = in_range(&mut rng, cfg.speed_m).min(MAX_STEP_M * 0.95);
        let hover = in_range(&mut rng, cfg.hover_m);
        let carry = in_range(&mut rng, cfg.carry_m);
        let grasp_offset = [
            sym(&mut rng, cfg.grasp_offset_m),
            sym(&mut rng, cfg.grasp_offset_m),
        ];
        let place_offset = [
            sym(&mut rng, cfg.place_offset_m),
            sym(&mut rng, cfg.place_offset_m),
        ];
        let grasp_z = in_range(&mut rng, cfg.grasp_z_m);
        let place_z = in_range(&mut rng, cfg.place_z_m);
        let [lo, hi] = cfg.gripper_steps;
        let ramp = rng.random_range(lo.max(1)..=hi.max(lo.max(1)));
        let sigma = if cfg.jitter_m.is_finite() {
            cfg.jitter_m.max(0.0)
        } else {
            0.0
        };
        Self {
            arm,
            stage: Stage::Approach,
            speed,
            hover,
            carry,
            grasp_offset,
            place_offset,
            grasp_z,
            place_z,
            ramp,
            counter: 0,
            jitter: Normal::new(0.0, sigma).expect("a finite, non-negative deviation"),
            jitter_on: sigma > 0.0,
            yaw_rate: cfg.yaw_rate,
            rng,
        }
    }

    /// The arm doing the task.
    pub fn arm(&self) -> usize {
        self.arm
    }

    /// The current stage.
    pub fn stage(&self) -> Stage {
        self.stage
    }

    fn set(&mut self, stage: Stage) {
        self.stage = stage;
        self.counter = 0;
    }

    /// The next action step (a full channel vector; the other arms hold their pose).
    pub fn act(&mut self, sim: &Sim) -> Vec<f32> {
        let i = self.arm;
        let arm = sim.arms[i];
        let block = sim.block.pos;
        let held = sim.held_by == Some(i);
        let pad = sim.target;
        let over_block = [
            block[0] + self.grasp_offset[0],
            block[1] + self.grasp_offset[1],
        ];
        let over_pad = [pad[0] + self.place_offset[0], pad[1] + self.place_offset[1]];
        // Lost the block in transport (a slip): start over.
        if matches!(self.stage, Stage::Lift | Stage::Carry | Stage::Place) && !held {
            self.set(Stage::Recover);
        }
        let reached = |wp: [f32; 3], yaw: f32| {
            let d = (0..3)
                .map(|k| (wp[k] - arm.pos[k]).powi(2))
                .sum::<f32>()
                .sqrt();
            d < 0.002 && (yaw - arm.yaw()).abs() < 0.01
        };
        let hover_here = [arm.pos[0], arm.pos[1], self.hover];
        let mut gripper = arm.gripper;
        let mut yaw = arm.yaw();
        let mut waypoint = arm.pos;
        // (a few stage changes per step at most: each `continue` moves the script on)
        for _ in 0..4 {
            match self.stage {
                Stage::Approach => {
                    gripper = 1.0;
                    yaw = nearest_quarter(arm.yaw(), sim.block.yaw);
                    waypoint = [over_block[0], over_block[1], self.hover];
                    if reached(waypoint, yaw) {
                        self.set(Stage::Descend);
                        continue;
                    }
                }
                Stage::Descend => {
                    gripper = 1.0;
                    waypoint = [over_block[0], over_block[1], self.grasp_z];
                    if reached(waypoint, yaw) {
                        self.set(Stage::Close);
                        continue;
                    }
                }
                Stage::Close => {
                    self.counter += 1;
                    gripper = 1.0 - (self.counter as f32 / self.ramp as f32).min(1.0);
                    waypoint = arm.pos;
                    if self.counter > self.ramp {
                        self.set(if held { Stage::Lift } else { Stage::Recover });
                        continue;
                    }
                }
                Stage::Lift => {
                    gripper = 0.0;
                    waypoint = [arm.pos[0], arm.pos[1], self.carry];
                    if reached(waypoint, yaw) {
                        self.set(Stage::Carry);
                        continue;
                    }
                }
                Stage::Carry => {
                    gripper = 0.0;
                    waypoint = [over_pad[0], over_pad[1], self.carry];
                    if reached(waypoint, yaw) {
                        self.set(Stage::Place);
                        continue;
                    }
                }
                Stage::Place => {
                    gripper = 0.0;
                    waypoint = [over_pad[0], over_pad[1], self.place_z];
                    if reached(waypoint, yaw) {
                        self.set(Stage::Release);
                        continue;
                    }
                }
                Stage::Release => {
                    self.counter += 1;
                    gripper = (self.counter as f32 / self.ramp as f32).min(1.0);
                    waypoint = arm.pos;
                    if self.counter > self.ramp {
                        self.set(if sim.on_target() {
                            Stage::Retreat
                        } else {
                            Stage::Recover
                        });
                        continue;
                    }
                }
                Stage::Retreat => {
                    gripper = 1.0;
                    if self.counter == 0 {
                        waypoint = hover_here;
                        if reached(waypoint, yaw) {
                            self.counter = 1;
                            continue;
                        }
                    } else {
                        let h = home(i, sim.arms.len());
                        yaw = h.yaw();
                        waypoint = h.pos;
                        if reached(waypoint, yaw) {
                            self.set(Stage::Done);
                            continue;
                        }
                    }
                }
                Stage::Recover => {
                    gripper = (arm.gripper + 1.0 / self.ramp as f32).min(1.0);
                    waypoint = hover_here;
                    if arm.gripper >= 1.0 && reached(waypoint, yaw) {
                        self.set(Stage::Approach);
                        continue;
                    }
                }
                Stage::Done => {
                    waypoint = arm.pos;
                }
            }
            break;
        }
        // A step toward the waypoint at the episode's speed (with jitter while far away)
        // and toward the yaw at the yaw rate.
        let d: [f32; 3] = std::array::from_fn(|k| waypoint[k] - arm.pos[k]);
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let scale = if len > self.speed {
            self.speed / len
        } else {
            1.0
        };
        let mut target: [f32; 3] = std::array::from_fn(|k| arm.pos[k] + d[k] * scale);
        if self.jitter_on && len > 2.0 * self.speed {
            for t in &mut target {
                *t += self.jitter.sample(&mut self.rng);
            }
            // (still a reachable step)
            let step: [f32; 3] = std::array::from_fn(|k| target[k] - arm.pos[k]);
            let n = step.iter().map(|v| v * v).sum::<f32>().sqrt();
            let max = MAX_STEP_M * 0.99;
            if n > max {
                target = std::array::from_fn(|k| arm.pos[k] + step[k] * max / n);
            }
        }
        let yaw = self.turn(arm.yaw(), yaw);
        let mut a = sim.pose_action();
        let ch = &sim.layout()[i];
        for k in 0..3 {
            a[ch.position[k]] = target[k];
        }
        for (k, q) in yaw_quat(yaw).into_iter().enumerate() {
            a[ch.quaternion[k]] = q;
        }
        a[ch.gripper] = gripper;
        a
    }

    fn turn(&self, from: f32, to: f32) -> f32 {
        from + (to - from).clamp(-self.yaw_rate, self.yaw_rate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quarter_turns() {
        let q = std::f32::consts::FRAC_PI_2;
        assert!((nearest_quarter(0.0, 0.3) - 0.3).abs() < 1e-6);
        assert!((nearest_quarter(0.0, 1.4) - (1.4 - q)).abs() < 1e-6);
        assert!((nearest_quarter(0.0, -0.7) + 0.7).abs() < 1e-6);
    }

    #[test]
    fn the_noiseless_expert_solves_a_scene_with_either_arm() {
        for seed in 0..6 {
            let mut sim = Sim::robotwin(seed);
            let mut ex = Expert::new(&sim, seed, &ExpertConfig::noiseless());
            let want = usize::from(sim.block.pos[0] >= 0.0);
            assert_eq!(ex.arm(), want);
            for _ in 0..600 {
                let a = ex.act(&sim);
                let exec = sim.step(&a);
                // Every command is reachable: executed = commanded.
                for (x, y) in a.iter().zip(&exec) {
                    assert!((x - y).abs() < 1e-5, "seed {seed}: {a:?} vs {exec:?}");
                }
                if ex.stage() == Stage::Done {
                    break;
                }
            }
            assert!(sim.succeeded(), "seed {seed}: {:?}", ex.stage());
            assert_eq!(ex.stage(), Stage::Done, "seed {seed}");
        }
    }
}
