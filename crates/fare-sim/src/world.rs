//! The world: a table with a block and a pad, one or two end effectors, kinematics,
//! grasping, injected failures, the task's ground truth (phase, Φ, success).
//!
//! # Frame and units
//! World frame, metres: x to the robot's right, y away from the robot, z up; the table top
//! is z = 0 and the top camera looks straight down on it. An action step is an absolute
//! end-effector target per arm (RoboTwin's end-effector action space): xyz in that frame,
//! an orientation quaternion (w, x, y, z; identity = fingers pointing down, the finger
//! axis along x; the expert only yaws about z) and a gripper opening (1 open, 0 closed).
//! The end effector moves toward the target by at most [`MAX_STEP_M`] per step, clamped
//! to the [`Workspace`]; a non-finite command keeps the previous value; quaternions are
//! normalised (a zero one is ignored). What [`Sim::step`] returns is the pose reached:
//! the executed action.
//!
//! # Grasping
//! A grasp happens at the step a gripper *closes* (its opening crosses
//! [`GRIPPER_CLOSED_BELOW`] downward) with the end effector within [`GRASP_RADIUS_M`]
//! (horizontally) of the resting block's centre and at most [`GRASP_HEIGHT_M`] high; a
//! gripper that is already closed catches nothing. The held block keeps its offset to the
//! end effector; opening the gripper releases it, and a block in the air falls back onto
//! the table at [`FALL_SPEED_M`] per step.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::failure::{Event, EventKind, FailureConfig, Injector};

/// Finger span of a fully open gripper (metres): opening 1 is this wide, 0 is shut.
pub const GRIPPER_SPAN_M: f32 = 0.125;
/// The finger opening a held block stops the fingers at (its side over the span).
pub const HELD_OPENING: f32 = BLOCK_SIDE_M / GRIPPER_SPAN_M;
/// Largest end-effector displacement per action step (metres).
pub const MAX_STEP_M: f32 = 0.01;
/// A gripper command below this is "closed".
pub const GRIPPER_CLOSED_BELOW: f32 = 0.5;
/// A closing gripper catches the block within this horizontal distance (metres)...
pub const GRASP_RADIUS_M: f32 = 0.04;
/// ...when the end effector is at most this high above the table (metres).
pub const GRASP_HEIGHT_M: f32 = 0.06;
/// Side of the (cubic) block (metres).
pub const BLOCK_SIDE_M: f32 = 0.05;
/// Height of the block's centre when it rests on the table (metres).
pub const BLOCK_REST_Z: f32 = BLOCK_SIDE_M / 2.0;
/// Radius of the target pad (metres): the block is on the pad when its centre is within it.
pub const TARGET_RADIUS_M: f32 = 0.045;
/// Smallest initial block-pad distance (metres).
pub const MIN_START_DISTANCE_M: f32 = 0.15;
/// A held block this far above its resting height is lifted (metres).
pub const LIFT_CLEARANCE_M: f32 = 0.06;
/// A block at most this far above its resting height is on the table (metres).
pub const RESTING_TOLERANCE_M: f32 = 0.005;
/// How fast a dropped block falls (metres per step).
pub const FALL_SPEED_M: f32 = 0.03;
/// Distance scale of the reach stage of Φ (metres).
pub const REACH_SCALE_M: f32 = 0.4;

/// The box the end effectors stay in (metres; x right, y away from the robot, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// x range.
    pub x: (f32, f32),
    /// y range.
    pub y: (f32, f32),
    /// z range.
    pub z: (f32, f32),
}

/// The workspace; the top camera shows exactly its x-y extent.
pub const WORKSPACE: Workspace = Workspace {
    x: (-0.4, 0.4),
    y: (-0.1, 0.45),
    z: (0.0, 0.25),
};

/// The table top's x-y extent (inside the workspace).
pub const TABLE: ((f32, f32), (f32, f32)) = ((-0.38, 0.38), (-0.08, 0.43));

/// Where blocks are placed (x range, y range): a 16 x 16 cm square on the right arm's side.
///
/// The bench task's difficulty is set here. A first version spawned block and pad anywhere in
/// 50 x 28 cm (either arm could do the work): the bench model trained on 400 such expert
/// episodes (one hour on two cores) reached for the block but closed its gripper a median
/// 12.8 cm from it and succeeded in 0 of 20 nominal episodes (see models/README.md). The
/// block now starts on one side and the pad on the other, each in a 16 x 16 cm square.
pub const SPAWN_BLOCK: ((f32, f32), (f32, f32)) = ((0.04, 0.20), (0.12, 0.28));
/// Where pads are placed (x range, y range): a 16 x 16 cm square on the left.
pub const SPAWN_PAD: ((f32, f32), (f32, f32)) = ((-0.20, -0.04), (0.12, 0.28));

/// Where one arm's channels sit in an action step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArmChannels {
    /// Arm name.
    pub name: String,
    /// xyz channels.
    pub position: [usize; 3],
    /// Quaternion channels (w, x, y, z).
    pub quaternion: [usize; 4],
    /// Gripper channel.
    pub gripper: usize,
}

/// Channels per action step of the RoboTwin layout.
pub const ROBOTWIN_CHANNELS: usize = 16;

/// The 16-channel RoboTwin layout: left xyz 0..2, quat 3..6, gripper 7; right 8..15.
pub fn robotwin_arms() -> Vec<ArmChannels> {
    vec![
        ArmChannels {
            name: "left".into(),
            position: [0, 1, 2],
            quaternion: [3, 4, 5, 6],
            gripper: 7,
        },
        ArmChannels {
            name: "right".into(),
            position: [8, 9, 10],
            quaternion: [11, 12, 13, 14],
            gripper: 15,
        },
    ]
}

/// One end effector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arm {
    /// Position (metres).
    pub pos: [f32; 3],
    /// Orientation (unit quaternion, w x y z).
    pub quat: [f32; 4],
    /// Gripper opening in [0, 1] (1 open).
    pub gripper: f32,
    /// Where the arm is mounted (x, y).
    pub base: [f32; 2],
}

impl Arm {
    /// Rotation about z of the orientation (radians).
    pub fn yaw(&self) -> f32 {
        quat_yaw(self.quat)
    }

    /// Whether the gripper is closed.
    pub fn closed(&self) -> bool {
        self.gripper < GRIPPER_CLOSED_BELOW
    }
}

/// The block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    /// Centre (metres).
    pub pos: [f32; 3],
    /// Rotation about z (radians).
    pub yaw: f32,
}

/// The task phase, from the world state alone (not from any policy's intent).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum Phase {
    /// The block is free and no open gripper is in grasping position.
    Reach = 0,
    /// The block is free and an open gripper is in grasping position.
    Grasp = 1,
    /// Held, not yet lifted clear of the table, not over the pad.
    Lift = 2,
    /// Held and lifted, not over the pad.
    Carry = 3,
    /// Held over the pad (or falling onto it, just released).
    Place = 4,
    /// The block rests on the pad, released.
    Done = 5,
}

impl Phase {
    /// Every phase, by value.
    pub const ALL: [Phase; 6] = [
        Self::Reach,
        Self::Grasp,
        Self::Lift,
        Self::Carry,
        Self::Place,
        Self::Done,
    ];

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Reach => "reach",
            Self::Grasp => "grasp",
            Self::Lift => "lift",
            Self::Carry => "carry",
            Self::Place => "place",
            Self::Done => "done",
        }
    }
}

/// The simulator state.
#[derive(Debug, Clone, PartialEq)]
pub struct Sim {
    /// The arms (one or two).
    pub arms: Vec<Arm>,
    /// The block.
    pub block: Block,
    /// The arm holding the block, if any.
    pub held_by: Option<usize>,
    /// Target pad centre (x, y).
    pub target: [f32; 2],
    /// Initial block-pad distance (d_0, metres).
    pub start_distance: f32,
    layout: Vec<ArmChannels>,
    channels: usize,
    steps: u64,
    seed: u64,
    /// Block centre minus end effector, and block yaw minus arm yaw, while held.
    hold_offset: ([f32; 3], f32),
    injector: Injector,
    log: Vec<Event>,
    success_step: Option<u64>,
}

/// The home pose of arm `i` of `n`.
pub fn home(i: usize, n: usize) -> Arm {
    let side = if n == 1 {
        0.0
    } else if i == 0 {
        -1.0
    } else {
        1.0
    };
    Arm {
        pos: [0.2 * side, 0.0, 0.12],
        quat: [1.0, 0.0, 0.0, 0.0],
        gripper: 1.0,
        base: [0.3 * side, -0.2],
    }
}

/// Horizontal distance.
pub fn dist2(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn xy(p: [f32; 3]) -> [f32; 2] {
    [p[0], p[1]]
}

/// Rotation about z of a quaternion (w, x, y, z).
pub fn quat_yaw(q: [f32; 4]) -> f32 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// The quaternion (w, x, y, z) of a rotation by `yaw` about z.
pub fn yaw_quat(yaw: f32) -> [f32; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

/// Relative progress hop between two Φ values (0 where the denominator is 0).
pub fn hop(before: f32, after: f32) -> f32 {
    let d = after - before;
    let denom = if d >= 0.0 { 1.0 - before } else { before };
    if denom <= 0.0 {
        0.0
    } else {
        (d / denom).clamp(-1.0, 1.0)
    }
}

/// Eq. 3 of the paper: P + (1 − P)p for p ≥ 0, P + P·p otherwise.
pub fn integrate(p_acc: f32, p: f32) -> f32 {
    if p >= 0.0 {
        p_acc + (1.0 - p_acc) * p
    } else {
        p_acc + p_acc * p
    }
}

fn clamp01(v: f32) -> f32 {
    v.clamp(0.0, 1.0)
}

impl Sim {
    /// A scene from `seed` with the given arm layout and channel count, without failures.
    pub fn new(seed: u64, layout: Vec<ArmChannels>, channels: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pick = |r: &mut ChaCha8Rng, area: ((f32, f32), (f32, f32))| {
            [
                r.random_range(area.0 .0..area.0 .1),
                r.random_range(area.1 .0..area.1 .1),
            ]
        };
        let block = pick(&mut rng, SPAWN_BLOCK);
        let mut target = pick(&mut rng, SPAWN_PAD);
        while dist2(block, target) < MIN_START_DISTANCE_M {
            target = pick(&mut rng, SPAWN_PAD);
        }
        let yaw = rng.random_range(-std::f32::consts::FRAC_PI_4..std::f32::consts::FRAC_PI_4);
        let n = layout.len();
        Self {
            arms: (0..n).map(|i| home(i, n)).collect(),
            block: Block {
                pos: [block[0], block[1], BLOCK_REST_Z],
                yaw,
            },
            held_by: None,
            target,
            start_distance: dist2(block, target),
            layout,
            channels,
            steps: 0,
            seed,
            hold_offset: ([0.0; 3], 0.0),
            injector: Injector::new(FailureConfig::none(), seed),
            log: Vec::new(),
            success_step: None,
        }
    }

    /// The two-arm RoboTwin scene (16 channels), without failures.
    pub fn robotwin(seed: u64) -> Self {
        Self::new(seed, robotwin_arms(), ROBOTWIN_CHANNELS)
    }

    /// The same scene with injected failures drawn from its seed (see
    /// [`crate::failure`]). Call before the first step.
    pub fn with_failures(mut self, failures: FailureConfig) -> Self {
        self.injector = Injector::new(failures, self.seed);
        self
    }

    /// The scene seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The failure configuration in force.
    pub fn failures(&self) -> &FailureConfig {
        self.injector.config()
    }

    /// The arm layout.
    pub fn layout(&self) -> &[ArmChannels] {
        &self.layout
    }

    /// Channels per action step.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Action steps executed so far.
    pub fn steps_done(&self) -> u64 {
        self.steps
    }

    /// The episode log (grasps, releases, injected failures, success), in step order.
    pub fn log(&self) -> &[Event] {
        &self.log
    }

    /// The step during which the block first came to rest on the pad.
    pub fn success_step(&self) -> Option<u64> {
        self.success_step
    }

    /// Whether the task has succeeded (the block rested on the pad at some step).
    pub fn succeeded(&self) -> bool {
        self.success_step.is_some()
    }

    /// Whether the block rests on the table (not held, not falling).
    pub fn block_resting(&self) -> bool {
        self.held_by.is_none() && self.block.pos[2] <= BLOCK_REST_Z + RESTING_TOLERANCE_M
    }

    /// Horizontal distance of the block's centre from the pad's.
    pub fn block_to_target(&self) -> f32 {
        dist2(xy(self.block.pos), self.target)
    }

    /// Whether the block rests on the pad now.
    pub fn on_target(&self) -> bool {
        self.block_resting() && self.block_to_target() <= TARGET_RADIUS_M
    }

    fn can_grasp(&self, arm: &Arm) -> bool {
        self.block_resting()
            && dist2(xy(arm.pos), xy(self.block.pos)) <= GRASP_RADIUS_M
            && arm.pos[2] <= GRASP_HEIGHT_M
    }

    /// Whether the block is carried: held, or in the air over the pad (just released onto
    /// it). A block falling elsewhere (a slip) is not.
    fn carried(&self) -> bool {
        self.held_by.is_some()
            || (!self.block_resting() && self.block_to_target() <= TARGET_RADIUS_M)
    }

    /// The task phase now.
    pub fn phase(&self) -> Phase {
        if self.on_target() {
            return Phase::Done;
        }
        if !self.carried() {
            return if self.arms.iter().any(|a| !a.closed() && self.can_grasp(a)) {
                Phase::Grasp
            } else {
                Phase::Reach
            };
        }
        if self.block_to_target() <= TARGET_RADIUS_M {
            Phase::Place
        } else if self.block.pos[2] - BLOCK_REST_Z >= LIFT_CLEARANCE_M {
            Phase::Carry
        } else {
            Phase::Lift
        }
    }

    /// The ground-truth progress Φ in [0, 1]: a staged potential over the task's real state.
    ///
    /// - block on the pad, released: 1;
    /// - block free elsewhere (at the start, or after a miss, a slip or a nudge):
    ///   0.25 · reach, reach = 1 − min(1, d/0.4 m) with d the distance of the nearest end
    ///   effector to the block's centre;
    /// - block carried (held, or falling onto the pad just after its release): 0.35 +
    ///   0.10 · lift + 0.35 · carry + 0.15 · lower, with carry = 1 −
    ///   min(1, (d − r) / (d_0 − r)) for the horizontal block-pad distance d (r the pad's
    ///   radius, d_0 the initial distance: 1 anywhere over the pad), lift = height gained over
    ///   [`LIFT_CLEARANCE_M`] (1 once over the pad), lower = how far it came back down
    ///   once over the pad (0 elsewhere). A held block resting on the pad gives 0.95.
    pub fn phi(&self) -> f32 {
        if self.on_target() {
            return 1.0;
        }
        if !self.carried() {
            let d = self
                .arms
                .iter()
                .map(|a| {
                    (0..3)
                        .map(|k| (a.pos[k] - self.block.pos[k]).powi(2))
                        .sum::<f32>()
                        .sqrt()
                })
                .fold(f32::INFINITY, f32::min);
            return 0.25 * (1.0 - clamp01(d / REACH_SCALE_M));
        }
        let height = clamp01((self.block.pos[2] - BLOCK_REST_Z) / LIFT_CLEARANCE_M);
        // (1 anywhere over the pad: the task asks for the pad, not its centre)
        let span = (self.start_distance - TARGET_RADIUS_M).max(1e-6);
        let carry = 1.0 - clamp01((self.block_to_target() - TARGET_RADIUS_M) / span);
        let over = self.block_to_target() <= TARGET_RADIUS_M;
        let (lift, lower) = if over {
            (1.0, 1.0 - height)
        } else {
            (height, 0.0)
        };
        0.35 + 0.10 * lift + 0.35 * carry + 0.15 * lower
    }

    /// The current pose as an action step (what "stay here" would command).
    pub fn pose_action(&self) -> Vec<f32> {
        let mut a = vec![0.0; self.channels];
        for (arm, ch) in self.arms.iter().zip(&self.layout) {
            for (k, &c) in ch.position.iter().enumerate() {
                a[c] = arm.pos[k];
            }
            for (k, &c) in ch.quaternion.iter().enumerate() {
                a[c] = arm.quat[k];
            }
            a[ch.gripper] = arm.gripper;
        }
        a
    }

    /// The robot's measured state (proprioception) as an action step: the pose reached and,
    /// per arm, the fingers' measured opening. The fingers follow the gripper command,
    /// except that a held block stops them at [`HELD_OPENING`] (they cannot close through
    /// it): a gripper squeezing a block reads steady whatever it is commanded below that.
    /// The grasp logic reads the command; this is only what a sensor would report.
    pub fn measured_state(&self) -> Vec<f32> {
        let mut s = self.pose_action();
        for (i, (arm, ch)) in self.arms.iter().zip(&self.layout).enumerate() {
            if self.held_by == Some(i) {
                s[ch.gripper] = arm.gripper.max(HELD_OPENING);
            }
        }
        s
    }

    /// Executes one action step and returns what was actually executed (after limits).
    /// Commands shorter than the channel count leave the missing channels unchanged.
    pub fn step(&mut self, action: &[f32]) -> Vec<f32> {
        let get = |c: usize, old: f32| {
            action
                .get(c)
                .copied()
                .filter(|v| v.is_finite())
                .unwrap_or(old)
        };
        let ws = WORKSPACE;
        let was_closed: Vec<bool> = self.arms.iter().map(Arm::closed).collect();
        for i in 0..self.arms.len() {
            let ch = self.layout[i].clone();
            let arm = &mut self.arms[i];
            let mut target: [f32; 3] = std::array::from_fn(|k| get(ch.position[k], arm.pos[k]));
            target[0] = target[0].clamp(ws.x.0, ws.x.1);
            target[1] = target[1].clamp(ws.y.0, ws.y.1);
            target[2] = target[2].clamp(ws.z.0, ws.z.1);
            let d: [f32; 3] = std::array::from_fn(|k| target[k] - arm.pos[k]);
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if len > MAX_STEP_M {
                let scale = MAX_STEP_M / len;
                for (p, dk) in arm.pos.iter_mut().zip(&d) {
                    *p += dk * scale;
                }
            } else {
                arm.pos = target;
            }
            let q: [f32; 4] = std::array::from_fn(|k| get(ch.quaternion[k], arm.quat[k]));
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            if n > 1e-6 && n.is_finite() {
                arm.quat = q.map(|v| v / n);
            }
            arm.gripper = get(ch.gripper, arm.gripper).clamp(0.0, 1.0);
        }
        self.update_block(&was_closed);
        self.steps += 1;
        self.pose_action()
    }

    fn log_event(&mut self, kind: EventKind) {
        self.log.push(Event {
            step: self.steps,
            kind,
        });
    }

    fn clamp_block_xy(&mut self) {
        let (tx, ty) = TABLE;
        self.block.pos[0] = self.block.pos[0].clamp(tx.0, tx.1);
        self.block.pos[1] = self.block.pos[1].clamp(ty.0, ty.1);
    }

    fn update_block(&mut self, was_closed: &[bool]) {
        let step = self.steps;
        match self.held_by {
            Some(i) => {
                let arm = self.arms[i];
                if !arm.closed() {
                    // Released.
                    self.held_by = None;
                    self.log_event(EventKind::Release { arm: i });
                    if let Some(offset) = self.injector.on_release() {
                        self.block.pos[0] += offset[0];
                        self.block.pos[1] += offset[1];
                        self.clamp_block_xy();
                        self.log_event(EventKind::ReleaseNudge { arm: i, offset });
                    }
                } else {
                    let (off, yaw_off) = self.hold_offset;
                    self.block.pos = std::array::from_fn(|k| arm.pos[k] + off[k]);
                    self.block.pos[2] = self.block.pos[2].max(BLOCK_REST_Z);
                    self.block.yaw = arm.yaw() + yaw_off;
                    self.clamp_block_xy();
                    let lifted = self.block.pos[2] > BLOCK_REST_Z + RESTING_TOLERANCE_M;
                    if lifted && self.injector.on_transport(step) {
                        self.held_by = None;
                        self.log_event(EventKind::Slip { arm: i });
                    }
                }
            }
            None => {
                self.block.pos[2] = (self.block.pos[2] - FALL_SPEED_M).max(BLOCK_REST_Z);
                for (i, &closed_before) in was_closed.iter().enumerate() {
                    let arm = self.arms[i];
                    let closing = !closed_before && arm.closed();
                    if !closing {
                        continue;
                    }
                    if !self.can_grasp(&arm) {
                        // The policy's own miss (not an injected failure): where it closed.
                        if self.block_resting() {
                            let distance = dist2(xy(arm.pos), xy(self.block.pos));
                            self.log_event(EventKind::ClosedAway {
                                arm: i,
                                distance,
                                height: arm.pos[2],
                            });
                        }
                        continue;
                    }
                    match self.injector.on_grasp() {
                        Some(offset) => self.log_event(EventKind::GraspMiss { arm: i, offset }),
                        None => {
                            self.held_by = Some(i);
                            self.hold_offset = (
                                std::array::from_fn(|k| self.block.pos[k] - arm.pos[k]),
                                self.block.yaw - arm.yaw(),
                            );
                            self.injector.on_hold();
                            self.log_event(EventKind::Grasp { arm: i });
                        }
                    }
                    break;
                }
            }
        }
        if self.success_step.is_none() && self.on_target() {
            self.success_step = Some(step);
            self.log_event(EventKind::Success);
        }
    }

    /// The scene as it should end: the block resting on the pad, arms at home, open.
    pub fn goal(&self) -> Sim {
        let mut g = self.clone();
        let n = g.arms.len();
        g.arms = (0..n).map(|i| home(i, n)).collect();
        g.block.pos = [self.target[0], self.target[1], BLOCK_REST_Z];
        g.held_by = None;
        g
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::failure::FailureKind;

    #[test]
    fn deterministic_from_the_seed() {
        let (a, b, c) = (Sim::robotwin(7), Sim::robotwin(7), Sim::robotwin(8));
        assert_eq!(a, b);
        assert_ne!(a.block, c.block);
        assert!(a.start_distance >= MIN_START_DISTANCE_M);
    }

    #[test]
    fn commands_are_rate_limited_and_clamped() {
        let mut s = Sim::robotwin(2);
        let mut a = vec![f32::NAN; 16];
        a[0] = 100.0;
        a[2] = -100.0;
        a[7] = 7.0;
        let start = s.arms[0].pos;
        let exec = s.step(&a);
        let moved = (0..3)
            .map(|k| (s.arms[0].pos[k] - start[k]).powi(2))
            .sum::<f32>()
            .sqrt();
        assert!(moved <= MAX_STEP_M + 1e-6);
        assert_eq!(s.arms[0].gripper, 1.0);
        // NaN channels keep their previous values; the right arm did not move.
        assert_eq!(s.arms[1], home(1, 2));
        assert_eq!(exec, s.pose_action());
        for _ in 0..200 {
            s.step(&a);
        }
        assert_eq!(s.arms[0].pos[0], WORKSPACE.x.1);
        assert_eq!(s.arms[0].pos[2], WORKSPACE.z.0);
        assert!(exec.iter().all(|v| v.is_finite()));
        // A zero quaternion is ignored.
        let mut z = s.pose_action();
        z[3..7].copy_from_slice(&[0.0; 4]);
        s.step(&z);
        assert_eq!(s.arms[0].quat, [1.0, 0.0, 0.0, 0.0]);
    }

    /// Moves arm 0 to (x, y, z) with gripper g in 100 steps.
    fn goto(s: &mut Sim, x: f32, y: f32, z: f32, g: f32) {
        let mut a = s.pose_action();
        a[0..3].copy_from_slice(&[x, y, z]);
        a[7] = g;
        for _ in 0..100 {
            s.step(&a);
        }
    }

    #[test]
    fn a_held_block_stops_the_measured_fingers() {
        let mut s = Sim::robotwin(3);
        let b = s.block.pos;
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
        // Free fingers read what they were commanded.
        assert_eq!(s.measured_state(), s.pose_action());
        goto(&mut s, b[0], b[1], 0.15, 1.0);
        goto(&mut s, b[0], b[1], 0.15, 0.2);
        assert_eq!(s.held_by, None, "closed in the air");
        assert_eq!(s.measured_state()[7], 0.2);
        goto(&mut s, b[0], b[1], 0.15, 1.0);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
        // Closing on the block: the command goes to 0, the fingers stop on the block, and
        // a command jittering below the block's width reads steady.
        for g in [0.0, 0.3, 0.1, 0.25] {
            let mut a = s.pose_action();
            a[7] = g;
            s.step(&a);
            assert_eq!(s.held_by, Some(0));
            let m = s.measured_state();
            assert_eq!(m[7], HELD_OPENING, "command {g}");
            assert_eq!(m[..7], s.pose_action()[..7]);
            assert_eq!(m[8..], s.pose_action()[8..]);
        }
        const { assert!(HELD_OPENING < GRIPPER_CLOSED_BELOW) };
    }

    #[test]
    fn grasp_carry_place_and_progress() {
        let mut s = Sim::robotwin(3);
        let phi0 = s.phi();
        assert!(phi0 < 0.25, "{phi0}");
        assert_eq!(s.phase(), Phase::Reach);
        let (b, t) = (s.block.pos, s.target);
        goto(&mut s, b[0], b[1], 0.1, 1.0);
        assert!(s.phi() > phi0);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
        assert_eq!(s.phase(), Phase::Grasp);
        assert_eq!(s.held_by, None);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
        assert_eq!(s.held_by, Some(0));
        assert_eq!(s.phase(), Phase::Lift);
        let held = s.phi();
        assert!(held >= 0.35, "{held}");
        goto(&mut s, b[0], b[1], 0.12, 0.0);
        assert_eq!(s.phase(), Phase::Carry);
        let lifted = s.phi();
        assert!(lifted > held, "{lifted} > {held}");
        goto(&mut s, t[0], t[1], 0.12, 0.0);
        assert_eq!(s.phase(), Phase::Place);
        let over = s.phi();
        assert!(over > lifted);
        goto(&mut s, t[0], t[1], 0.03, 0.0);
        assert!(s.phi() > over);
        assert!(!s.succeeded(), "still held");
        let mut p_acc = integrate(0.0, hop(0.0, s.phi()));
        let before = s.phi();
        goto(&mut s, t[0], t[1], 0.03, 1.0);
        assert_eq!(s.held_by, None);
        assert_eq!(s.phase(), Phase::Done);
        assert_eq!(s.phi(), 1.0);
        assert!(s.succeeded());
        p_acc = integrate(p_acc, hop(before, s.phi()));
        assert!((p_acc - 1.0).abs() < 1e-5);
        let kinds: Vec<_> = s.log().iter().map(|e| &e.kind).collect();
        assert_eq!(
            kinds,
            [
                &EventKind::Grasp { arm: 0 },
                &EventKind::Release { arm: 0 },
                &EventKind::Success
            ]
        );
        // Success is latched: picking the block up again does not undo it.
        goto(&mut s, t[0], t[1], BLOCK_REST_Z, 0.0);
        goto(&mut s, t[0], t[1], 0.12, 0.0);
        assert!(!s.on_target());
        assert!(s.succeeded());
    }

    #[test]
    fn a_closed_gripper_catches_nothing_and_a_dropped_block_falls() {
        let mut s = Sim::robotwin(4);
        let b = s.block.pos;
        goto(&mut s, b[0], b[1], 0.1, 0.0);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
        assert_eq!(s.held_by, None, "closed before arriving");
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
        assert_eq!(s.held_by, Some(0));
        goto(&mut s, b[0], b[1], 0.2, 0.0);
        let mut a = s.pose_action();
        a[7] = 1.0;
        s.step(&a);
        assert_eq!(s.held_by, None);
        assert!(s.block.pos[2] > BLOCK_REST_Z);
        assert!(!s.block_resting());
        for _ in 0..10 {
            s.step(&a);
        }
        assert!(s.block_resting());
        // Dropped off the pad: no success, Φ back in the reach stage.
        assert!(!s.succeeded());
        assert!(s.phi() <= 0.25);
    }

    #[test]
    fn injected_failures_are_logged_with_their_step() {
        let run = |kind: FailureKind| {
            let mut s = Sim::robotwin(6).with_failures(FailureConfig::only(kind));
            let (b, t) = (s.block.pos, s.target);
            goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
            goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
            goto(&mut s, b[0], b[1], 0.12, 0.0);
            goto(&mut s, t[0], t[1], 0.12, 0.0);
            goto(&mut s, t[0], t[1], 0.03, 0.0);
            goto(&mut s, t[0], t[1], 0.03, 1.0);
            s
        };
        let miss = run(FailureKind::GraspMiss);
        let e = &miss.log()[0];
        assert!(matches!(e.kind, EventKind::GraspMiss { arm: 0, .. }));
        // Closing started at step 100 and crossed 0.5 on the first step (a step command).
        assert_eq!(e.step, 100);
        assert_eq!(miss.held_by, None);
        assert!(!miss.succeeded());

        let slip = run(FailureKind::Slip);
        assert!(slip
            .log()
            .iter()
            .any(|e| matches!(e.kind, EventKind::Slip { arm: 0 })));
        assert!(!slip.succeeded());

        let nudge = run(FailureKind::ReleaseNudge);
        let last: Vec<_> = nudge.log().iter().map(|e| (e.step, &e.kind)).collect();
        assert!(matches!(last[1].1, EventKind::Release { arm: 0 }));
        assert!(matches!(last[2].1, EventKind::ReleaseNudge { arm: 0, .. }));
        assert_eq!(last[1].0, last[2].0);
        assert!(!nudge.succeeded());
        assert!(nudge.block_to_target() > TARGET_RADIUS_M);
    }

    #[test]
    fn hops_integrate_back_to_phi() {
        let phis = [0.0f32, 0.2, 0.5, 0.4, 0.4, 0.9, 0.1, 1.0, 0.0, 0.3];
        let mut p_acc = 0.0;
        for w in phis.windows(2) {
            p_acc = integrate(p_acc, hop(w[0], w[1]));
            assert!((p_acc - w[1]).abs() < 1e-5, "{w:?}: {p_acc}");
        }
    }

    #[test]
    fn one_arm_layouts_work_too() {
        let layout = vec![ArmChannels {
            name: "left".into(),
            position: [0, 1, 2],
            quaternion: [4, 5, 6, 7],
            gripper: 3,
        }];
        let mut s = Sim::new(5, layout, 8);
        assert_eq!(s.step(&[0.0; 8]).len(), 8);
        // Short commands are fine.
        assert_eq!(s.step(&[0.1]).len(), 8);
    }

    #[test]
    fn the_goal_has_the_block_on_the_target() {
        let s = Sim::robotwin(4);
        let g = s.goal();
        assert_eq!(g.phi(), 1.0);
        assert_eq!(g.phase(), Phase::Done);
    }

    #[test]
    fn yaw_quaternions_round_trip() {
        for yaw in [-0.7f32, 0.0, 0.3, 1.2] {
            assert!((quat_yaw(yaw_quat(yaw)) - yaw).abs() < 1e-5);
        }
    }
}
