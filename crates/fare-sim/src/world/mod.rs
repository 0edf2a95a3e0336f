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
//!
//! # Layout
//! - `scene`: the dimensions (workspace, table, spawn areas, block, pad, grasp limits),
//!   the action layout, the arm and the block, and the geometry helpers;
//! - `task`: the task's ground truth (phase, progress Φ, success, the goal scene) and the
//!   progress arithmetic ([`hop`], [`integrate`]);
//! - `step`: one action step (kinematics, grasping, releases, falls, injected failures)
//!   and the pose and measured state it reports;
//! - this file: the simulator state [`Sim`], its construction and its accessors.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::failure::{Event, FailureConfig, Injector};

mod scene;
mod step;
mod task;
#[cfg(test)]
mod tests;

pub use scene::{
    dist2, home, quat_yaw, robotwin_arms, yaw_quat, Arm, ArmChannels, Block, Workspace,
    BLOCK_REST_Z, BLOCK_SIDE_M, FALL_SPEED_M, GRASP_HEIGHT_M, GRASP_RADIUS_M, GRIPPER_CLOSED_BELOW,
    GRIPPER_SPAN_M, HELD_OPENING, LIFT_CLEARANCE_M, MAX_STEP_M, MIN_START_DISTANCE_M,
    REACH_SCALE_M, RESTING_TOLERANCE_M, ROBOTWIN_CHANNELS, SPAWN_BLOCK, SPAWN_PAD, TABLE,
    TARGET_RADIUS_M, WORKSPACE,
};
pub use task::{hop, integrate, Phase};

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
}
