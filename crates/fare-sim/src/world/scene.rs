//! The scene's dimensions (workspace, table, spawn areas, block, pad, grasp and motion
//! limits, in the world frame of the [module docs](super)), the RoboTwin action layout, the
//! arm and the block, and the geometry helpers.

use serde::{Deserialize, Serialize};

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

pub(super) fn xy(p: [f32; 3]) -> [f32; 2] {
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
