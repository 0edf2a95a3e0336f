//! The task's ground truth, from the world state alone: the phase, the staged progress
//! potential Φ, success, the goal scene, and the relative progress hop and its
//! integration (Eq. 3 of the paper).

use serde::{Deserialize, Serialize};

use super::scene::{
    dist2, home, xy, Arm, BLOCK_REST_Z, GRASP_HEIGHT_M, GRASP_RADIUS_M, LIFT_CLEARANCE_M,
    REACH_SCALE_M, RESTING_TOLERANCE_M, TARGET_RADIUS_M,
};
use super::Sim;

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

    pub(super) fn can_grasp(&self, arm: &Arm) -> bool {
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
