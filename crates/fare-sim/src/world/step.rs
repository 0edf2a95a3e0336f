//! One action step: the end effectors move toward their targets within the limits,
//! grippers close and open, the block is grasped, carried, released or falls, and the
//! injected failures strike; and the pose and the measured state the robot reports.

use crate::failure::{Event, EventKind};

use super::scene::{
    dist2, xy, Arm, BLOCK_REST_Z, FALL_SPEED_M, HELD_OPENING, MAX_STEP_M, RESTING_TOLERANCE_M,
    TABLE, WORKSPACE,
};
use super::Sim;

impl Sim {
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
                            let distance = dist2(xy(arm.pos), xy(self.block.pos));
                            self.log_event(EventKind::Grasp { arm: i, distance });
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
}
