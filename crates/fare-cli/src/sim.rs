//! A small kinematic two-arm simulator for `fare demo`: a synthetic robot that renders its
//! camera views with rasterised shapes and executes action chunks.
//!
//! The scene is a table seen from above with a red block and a green target pad. Each arm
//! has an end effector (xyz, quaternion, gripper). An action step is an absolute target pose
//! per arm (as in RoboTwin's end-effector action space); the arm moves toward it by at most
//! [`MAX_STEP_M`] per step, clamped to the [`Workspace`]. Non-finite commands keep the
//! previous value. A closed gripper near the block picks it up; opening drops it. The oracle
//! progress is Φ = clamp(1 − |block − target| / d_0, 0, 1) with d_0 the initial distance,
//! reported as hops p_t (the relative change of Φ, which integrates back to Φ by Eq. 3).
//!
//! Views follow the server's camera specs: the first camera is the top view of the table,
//! the others are wrist views of the arms in order (a local window around the end effector
//! with the gripper fingers). Everything is deterministic from the seed.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Largest end-effector displacement per action step (metres).
pub const MAX_STEP_M: f32 = 0.01;
/// A gripper command below this is "closed".
pub const GRIPPER_CLOSED_BELOW: f32 = 0.5;
/// A closed gripper picks up the block within this horizontal distance (metres)...
pub const GRASP_RADIUS_M: f32 = 0.04;
/// ...when the end effector is at most this high above the table (metres).
pub const GRASP_HEIGHT_M: f32 = 0.06;
/// Side of the block (metres).
pub const BLOCK_SIDE_M: f32 = 0.04;
/// Radius of the target pad (metres).
pub const TARGET_RADIUS_M: f32 = 0.035;
/// Smallest initial block-target distance (metres).
pub const MIN_START_DISTANCE_M: f32 = 0.15;
/// Width (x) and depth (y) of the wrist cameras' window on the table (metres).
pub const WRIST_WINDOW_M: (f32, f32) = (0.2, 0.16);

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

/// The RoboTwin-like workspace the top camera shows.
pub const WORKSPACE: Workspace = Workspace {
    x: (-0.4, 0.4),
    y: (-0.1, 0.45),
    z: (-0.1, 0.2),
};

/// Where one arm's channels sit in an action step.
#[derive(Debug, Clone, PartialEq, Eq)]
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

/// The simulator state.
#[derive(Debug, Clone, PartialEq)]
pub struct Sim {
    /// The arms (one or two).
    pub arms: Vec<Arm>,
    /// Block position (x, y) on the table.
    pub block: [f32; 2],
    /// The arm holding the block, if any.
    pub held_by: Option<usize>,
    /// Target pad position (x, y).
    pub target: [f32; 2],
    /// Initial block-target distance (d_0).
    pub start_distance: f32,
    layout: Vec<ArmChannels>,
    channels: usize,
    steps: u64,
}

/// The home pose of arm `i` of `n`.
fn home(i: usize, n: usize) -> Arm {
    let side = if n == 1 {
        0.0
    } else if i == 0 {
        -1.0
    } else {
        1.0
    };
    Arm {
        pos: [0.15 * side, 0.15, 0.08],
        quat: [1.0, 0.0, 0.0, 0.0],
        gripper: 1.0,
        base: [0.3 * side, -0.2],
    }
}

fn dist2(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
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

impl Sim {
    /// A scene from `seed` with the given arm layout and channel count.
    pub fn new(seed: u64, layout: Vec<ArmChannels>, channels: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pick = |r: &mut ChaCha8Rng| {
            [
                r.random_range(-0.25f32..0.25),
                r.random_range(0.05f32..0.35),
            ]
        };
        let block = pick(&mut rng);
        let mut target = pick(&mut rng);
        while dist2(block, target) < MIN_START_DISTANCE_M {
            target = pick(&mut rng);
        }
        let n = layout.len();
        Self {
            arms: (0..n).map(|i| home(i, n)).collect(),
            block,
            held_by: None,
            target,
            start_distance: dist2(block, target),
            layout,
            channels,
            steps: 0,
        }
    }

    /// The two-arm RoboTwin scene.
    pub fn robotwin(seed: u64) -> Self {
        Self::new(seed, robotwin_arms(), 16)
    }

    /// Channels per action step.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Action steps executed so far.
    pub fn steps_done(&self) -> u64 {
        self.steps
    }

    /// The oracle progress Φ in [0, 1].
    pub fn phi(&self) -> f32 {
        (1.0 - dist2(self.block, self.target) / self.start_distance).clamp(0.0, 1.0)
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
        for i in 0..self.arms.len() {
            let ch = self.layout[i].clone();
            let arm = &mut self.arms[i];
            let mut target: [f32; 3] = std::array::from_fn(|k| get(ch.position[k], arm.pos[k]));
            target[0] = target[0].clamp(ws.x.0, ws.x.1);
            target[1] = target[1].clamp(ws.y.0, ws.y.1);
            target[2] = target[2].clamp(ws.z.0, ws.z.1);
            let d: Vec<f32> = (0..3).map(|k| target[k] - arm.pos[k]).collect();
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let scale = if len > MAX_STEP_M {
                MAX_STEP_M / len
            } else {
                1.0
            };
            for (p, dk) in arm.pos.iter_mut().zip(&d) {
                *p += dk * scale;
            }
            let q: [f32; 4] = std::array::from_fn(|k| get(ch.quaternion[k], arm.quat[k]));
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            if n > 1e-6 && n.is_finite() {
                arm.quat = q.map(|v| v / n);
            }
            arm.gripper = get(ch.gripper, arm.gripper).clamp(0.0, 1.0);
        }
        self.update_block();
        self.steps += 1;
        self.pose_action()
    }

    fn update_block(&mut self) {
        match self.held_by {
            Some(i) => {
                let arm = self.arms[i];
                if arm.gripper >= GRIPPER_CLOSED_BELOW {
                    self.held_by = None;
                } else {
                    self.block = [
                        arm.pos[0].clamp(WORKSPACE.x.0, WORKSPACE.x.1),
                        arm.pos[1].clamp(WORKSPACE.y.0, WORKSPACE.y.1),
                    ];
                }
            }
            None => {
                for (i, arm) in self.arms.iter().enumerate() {
                    let near = dist2([arm.pos[0], arm.pos[1]], self.block) <= GRASP_RADIUS_M;
                    if arm.gripper < GRIPPER_CLOSED_BELOW && near && arm.pos[2] <= GRASP_HEIGHT_M {
                        self.held_by = Some(i);
                        break;
                    }
                }
            }
        }
    }

    /// The scene as it should end: the block on the target, arms at home.
    pub fn goal(&self) -> Sim {
        let mut g = self.clone();
        let n = g.arms.len();
        g.arms = (0..n).map(|i| home(i, n)).collect();
        g.block = g.target;
        g.held_by = None;
        g
    }

    /// Renders every camera: the first (height, width) is the top view, the rest wrist
    /// views of arms 0, 1, ... (a camera past the last arm shows arm 0).
    pub fn render(&self, cameras: &[(u32, u32)]) -> Vec<RgbImage> {
        cameras
            .iter()
            .enumerate()
            .map(|(i, &(h, w))| {
                if i == 0 {
                    self.render_top(h, w)
                } else {
                    let arm = (i - 1) % self.arms.len().max(1);
                    self.render_wrist(arm, h, w)
                }
            })
            .collect()
    }

    fn render_top(&self, h: u32, w: u32) -> RgbImage {
        let ws = WORKSPACE;
        let mut c = Canvas::new(h, w, [70, 70, 78]);
        let sx = w as f32 / (ws.x.1 - ws.x.0);
        let sy = h as f32 / (ws.y.1 - ws.y.0);
        let px = |x: f32, y: f32| ((x - ws.x.0) * sx, (ws.y.1 - y) * sy);
        let s = sx.min(sy);
        // Table top.
        let (x0, y0) = px(-0.35, 0.42);
        let (x1, y1) = px(0.35, -0.05);
        c.rect(x0, y0, x1, y1, [176, 150, 118]);
        // Target pad and block.
        let (tx, ty) = px(self.target[0], self.target[1]);
        c.disc(tx, ty, TARGET_RADIUS_M * s, [40, 170, 70]);
        c.disc(tx, ty, TARGET_RADIUS_M * s * 0.55, [176, 150, 118]);
        let (bx, by) = px(self.block[0], self.block[1]);
        let half = BLOCK_SIDE_M * s / 2.0;
        let block = if self.held_by.is_some() {
            [150, 25, 25]
        } else {
            [210, 40, 40]
        };
        c.rect(bx - half, by - half, bx + half, by + half, block);
        // Arms: link from base to end effector, end effector sized by height.
        for (i, arm) in self.arms.iter().enumerate() {
            let colour = ARM_COLOURS[i % ARM_COLOURS.len()];
            let (ax, ay) = px(arm.base[0], arm.base[1]);
            let (ex, ey) = px(arm.pos[0], arm.pos[1]);
            c.line(ax, ay, ex, ey, 0.012 * s, colour);
            c.disc(ax, ay, 0.03 * s, [40, 40, 40]);
            let r = (0.018 + 0.08 * (arm.pos[2] - ws.z.0)) * s;
            c.disc(ex, ey, r, colour);
            // Fingers: their spread shows the gripper opening; their angle the yaw.
            let yaw = quat_yaw(arm.quat);
            let spread = (0.008 + 0.02 * arm.gripper) * s;
            let (dx, dy) = (yaw.cos() * spread, yaw.sin() * spread);
            for sign in [-1.0f32, 1.0] {
                c.disc(ex + sign * dx, ey + sign * dy, 0.006 * s, [235, 235, 235]);
            }
        }
        c.img
    }

    fn render_wrist(&self, arm_index: usize, h: u32, w: u32) -> RgbImage {
        let Some(arm) = self.arms.get(arm_index) else {
            return RgbImage::new(w, h);
        };
        // Closer to the table: darker (a crude depth cue).
        let shade = (0.75 + 1.2 * (arm.pos[2] - WORKSPACE.z.0)).clamp(0.6, 1.2);
        let table = [176, 150, 118].map(|v: u8| (f32::from(v) * shade).min(255.0) as u8);
        let mut c = Canvas::new(h, w, table);
        let (ww, wd) = WRIST_WINDOW_M;
        let sx = w as f32 / ww;
        let sy = h as f32 / wd;
        let s = sx.min(sy);
        let px = |x: f32, y: f32| {
            (
                (x - arm.pos[0] + ww / 2.0) * sx,
                (arm.pos[1] + wd / 2.0 - y) * sy,
            )
        };
        // A grid fixed to the table, so the view moves with the arm even over bare table.
        let grid = table.map(|v| v.saturating_sub(GRID_DARKEN));
        let first = |lo: f32| (lo / GRID_SPACING_M).floor() as i32;
        for i in first(arm.pos[0] - ww / 2.0)..=first(arm.pos[0] + ww / 2.0) + 1 {
            let (gx, _) = px(i as f32 * GRID_SPACING_M, 0.0);
            c.rect(gx - 0.5, 0.0, gx + 0.5, h as f32, grid);
        }
        for j in first(arm.pos[1] - wd / 2.0)..=first(arm.pos[1] + wd / 2.0) + 1 {
            let (_, gy) = px(0.0, j as f32 * GRID_SPACING_M);
            c.rect(0.0, gy - 0.5, w as f32, gy + 0.5, grid);
        }
        let (tx, ty) = px(self.target[0], self.target[1]);
        c.disc(tx, ty, TARGET_RADIUS_M * s, [40, 170, 70]);
        let (bx, by) = px(self.block[0], self.block[1]);
        let half = BLOCK_SIDE_M * s / 2.0;
        c.rect(bx - half, by - half, bx + half, by + half, [210, 40, 40]);
        // Fingers at the bottom of the image; the gap is the opening.
        let gap = (0.1 + 0.3 * arm.gripper) * w as f32;
        let finger_w = 0.08 * w as f32;
        let top = 0.62 * h as f32;
        let mid = w as f32 / 2.0;
        let colour = ARM_COLOURS[arm_index % ARM_COLOURS.len()];
        c.rect(
            mid - gap / 2.0 - finger_w,
            top,
            mid - gap / 2.0,
            h as f32,
            colour,
        );
        c.rect(
            mid + gap / 2.0,
            top,
            mid + gap / 2.0 + finger_w,
            h as f32,
            colour,
        );
        c.img
    }
}

/// Spacing of the table grid the wrist cameras see (metres).
const GRID_SPACING_M: f32 = 0.05;
/// How much darker the grid lines are than the table.
const GRID_DARKEN: u8 = 30;

/// Arm colours in the views: blue, orange, then more for extra arms.
const ARM_COLOURS: [[u8; 3]; 3] = [[50, 90, 220], [240, 140, 30], [150, 60, 200]];

fn quat_yaw(q: [f32; 4]) -> f32 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// A tiny rasteriser over an `RgbImage` (pixel centres at +0.5, clipped to the image).
struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn new(h: u32, w: u32, bg: [u8; 3]) -> Self {
        Self {
            img: RgbImage::from_pixel(w, h, Rgb(bg)),
        }
    }

    fn span(lo: f32, hi: f32, n: u32) -> std::ops::Range<u32> {
        let a = lo.floor().max(0.0) as u32;
        let b = (hi.ceil().max(0.0) as u32).min(n);
        a.min(b)..b
    }

    fn rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: [u8; 3]) {
        let (w, h) = self.img.dimensions();
        for y in Self::span(y0.min(y1), y0.max(y1), h) {
            for x in Self::span(x0.min(x1), x0.max(x1), w) {
                let (cx, cy) = (x as f32 + 0.5, y as f32 + 0.5);
                if cx >= x0.min(x1) && cx <= x0.max(x1) && cy >= y0.min(y1) && cy <= y0.max(y1) {
                    self.img.put_pixel(x, y, Rgb(c));
                }
            }
        }
    }

    fn disc(&mut self, cx: f32, cy: f32, r: f32, c: [u8; 3]) {
        let (w, h) = self.img.dimensions();
        let r = r.max(0.5);
        for y in Self::span(cy - r, cy + r, h) {
            for x in Self::span(cx - r, cx + r, w) {
                let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    self.img.put_pixel(x, y, Rgb(c));
                }
            }
        }
    }

    fn line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, thickness: f32, c: [u8; 3]) {
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let n = (len.ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f32 / n as f32;
            self.disc(x0 + (x1 - x0) * t, y0 + (y1 - y0) * t, thickness / 2.0, c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAMS: [(u32, u32); 3] = [(256, 320), (128, 160), (128, 160)];

    #[test]
    fn deterministic_from_the_seed() {
        let (a, b, c) = (Sim::robotwin(7), Sim::robotwin(7), Sim::robotwin(8));
        assert_eq!(a, b);
        assert_ne!(a.block, c.block);
        assert!(a.render(&CAMS) == b.render(&CAMS));
        assert!(a.start_distance >= MIN_START_DISTANCE_M);
    }

    #[test]
    fn views_have_the_camera_sizes_and_change_with_actions() {
        let mut s = Sim::robotwin(1);
        let before = s.render(&CAMS);
        assert_eq!(before[0].dimensions(), (320, 256));
        assert_eq!(before[2].dimensions(), (160, 128));
        let mut a = s.pose_action();
        a[0] -= 0.05; // left arm moves in x
        a[15] = 0.0; // right gripper closes
        for _ in 0..5 {
            s.step(&a);
        }
        let after = s.render(&CAMS);
        // (assert! rather than assert_ne!: a failure must not print whole images)
        assert!(before[0] != after[0], "top view shows the left arm move");
        assert!(before[1] != after[1], "left wrist view shifts with the arm");
        assert!(
            before[2] != after[2],
            "right wrist view shows the gripper close"
        );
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

    #[test]
    fn grasp_carry_and_progress() {
        let mut s = Sim::robotwin(3);
        assert_eq!(s.phi(), 0.0);
        // Move the left arm over the block, down, close, carry to the target, open.
        let goto = |s: &mut Sim, x: f32, y: f32, z: f32, g: f32| {
            let mut a = s.pose_action();
            a[0..3].copy_from_slice(&[x, y, z]);
            a[7] = g;
            for _ in 0..100 {
                s.step(&a);
            }
        };
        let (b, t) = (s.block, s.target);
        goto(&mut s, b[0], b[1], 0.1, 1.0);
        goto(&mut s, b[0], b[1], 0.0, 1.0);
        assert_eq!(s.held_by, None);
        goto(&mut s, b[0], b[1], 0.0, 0.0);
        assert_eq!(s.held_by, Some(0));
        let mut p_acc = 0.0;
        let mut phi = s.phi();
        goto(&mut s, t[0], t[1], 0.0, 0.0);
        p_acc = integrate(p_acc, hop(phi, s.phi()));
        phi = s.phi();
        goto(&mut s, t[0], t[1], 0.0, 1.0);
        assert_eq!(s.held_by, None);
        assert!(s.phi() > 0.95, "phi {}", s.phi());
        assert!((integrate(p_acc, hop(phi, s.phi())) - s.phi()).abs() < 1e-5);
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
        let views = s.render(&[(16, 20), (8, 10)]);
        assert_eq!(views.len(), 2);
        assert_eq!(s.step(&[0.0; 8]).len(), 8);
        // Short commands are fine.
        assert_eq!(s.step(&[0.1]).len(), 8);
    }

    #[test]
    fn the_goal_has_the_block_on_the_target() {
        let s = Sim::robotwin(4);
        let g = s.goal();
        assert_eq!(g.phi(), 1.0);
        assert!(s.render(&CAMS)[0] != g.render(&CAMS)[0]);
    }

    /// Writes a scene's views as PNGs for a look by eye:
    /// `FARE_SIM_DUMP=/tmp/views cargo test -p fare-cli -- --ignored dump_views`.
    #[test]
    #[ignore = "writes files; run by hand"]
    fn dump_views() {
        let dir = std::path::PathBuf::from(
            std::env::var("FARE_SIM_DUMP").unwrap_or_else(|_| "sim-views".into()),
        );
        std::fs::create_dir_all(&dir).unwrap();
        let mut s = Sim::robotwin(0);
        let mut a = s.pose_action();
        a[0..3].copy_from_slice(&[s.block[0], s.block[1], 0.0]);
        a[7] = 0.0;
        for _ in 0..20 {
            s.step(&a);
        }
        for (i, v) in s.render(&CAMS).iter().enumerate() {
            v.save(dir.join(format!("view{i}.png"))).unwrap();
        }
        s.goal().render(&CAMS)[0]
            .save(dir.join("goal0.png"))
            .unwrap();
    }
}
