//! The camera views: a top camera over the whole workspace and one wrist camera per arm.
//!
//! Rendering is per pixel with 2x2 supersampling: each sample is mapped to the table plane
//! and coloured by the topmost shape under it, so sub-pixel motion still changes the
//! pixels of small images. Colours are distinct per object: the block red, the pad green,
//! the left arm blue, the right arm orange, the fingers white (top view) or the arm's
//! colour (wrist views), shadows dark brown.
//!
//! - Top view: the workspace's x-y extent fills the image (x to the right, y up the
//!   image). Lifted objects cast a shadow offset by their height (a depth cue) and a lifted
//!   block is drawn larger; a held block is drawn above its gripper so it stays visible.
//! - Wrist view of arm i: a camera on the end effector looking down, rotated with its
//!   yaw; the window on the table grows with the height (so the block looks bigger up
//!   close), the table carries a 5 cm grid, the two fingers are at the bottom of the image
//!   and their gap is the gripper opening; the held block sits between them.

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::world::{dist2, Sim, BLOCK_REST_Z, BLOCK_SIDE_M, TABLE, TARGET_RADIUS_M, WORKSPACE};

/// Camera names in view order, as the server's RoboTwin config names them.
pub const CAMERA_NAMES: [&str; 3] = ["cam_high", "cam_left_wrist", "cam_right_wrist"];

/// Camera sizes (height, width) in pixels: the top camera and both wrist cameras.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cameras {
    /// Top (head) camera.
    pub top: (u32, u32),
    /// Each wrist camera.
    pub wrist: (u32, u32),
}

impl Default for Cameras {
    /// The server's RoboTwin sizes: 256x320 and 128x160.
    fn default() -> Self {
        Self {
            top: (256, 320),
            wrist: (128, 160),
        }
    }
}

impl Cameras {
    /// The reduced sizes of the `bench` model: 64x64 and 32x32.
    pub fn bench() -> Self {
        Self {
            top: (64, 64),
            wrist: (32, 32),
        }
    }

    /// (height, width) per view: top, left wrist, right wrist.
    pub fn sizes(&self) -> Vec<(u32, u32)> {
        vec![self.top, self.wrist, self.wrist]
    }
}

/// Parses `HxW` (e.g. `64x64`); `what` names the value in the error.
pub fn parse_size(s: &str, what: &str) -> Result<(u32, u32), String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{what}: expected HEIGHTxWIDTH, got {s:?}"))?;
    let num = |v: &str| {
        v.trim()
            .parse::<u32>()
            .ok()
            .filter(|&n| (1..=4096).contains(&n))
            .ok_or_else(|| format!("{what}: {v:?} is not a size in 1..=4096"))
    };
    Ok((num(h)?, num(w)?))
}

const BACKGROUND: [u8; 3] = [70, 70, 78];
const TABLE_COLOUR: [u8; 3] = [176, 150, 118];
const SHADOW: [u8; 3] = [112, 92, 72];
const PAD: [u8; 3] = [40, 170, 70];
const BLOCK: [u8; 3] = [220, 30, 30];
const FINGER: [u8; 3] = [245, 245, 245];
const BASE: [u8; 3] = [40, 40, 40];
/// Arm colours: blue, orange, then more for extra arms.
pub const ARM_COLOURS: [[u8; 3]; 3] = [[50, 90, 220], [240, 140, 30], [150, 60, 200]];
/// Spacing of the table grid the wrist cameras see (metres).
const GRID_SPACING_M: f32 = 0.05;
/// Width of the grid lines (metres).
const GRID_LINE_M: f32 = 0.004;
/// How much darker the grid lines are than the table.
const GRID_DARKEN: u8 = 30;
/// Width of a wrist camera's window on the table at unit zoom (metres).
pub const WRIST_WINDOW_M: f32 = 0.2;
/// Shadow offset per metre of height (x, y).
const SHADOW_SLOPE: [f32; 2] = [0.35, -0.35];

#[derive(Debug, Clone, Copy)]
enum Shape {
    /// Centre, radius.
    Disc([f32; 2], f32),
    /// Centre, half sides, yaw.
    Rect([f32; 2], [f32; 2], f32),
    /// Segment a-b, radius.
    Capsule([f32; 2], [f32; 2], f32),
    /// Axis-aligned box (x0, y0, x1, y1).
    Aabb([f32; 4]),
    /// Lines every `spacing` along x and y of width `width`.
    Grid(f32, f32),
}

impl Shape {
    fn contains(&self, p: [f32; 2]) -> bool {
        match *self {
            Shape::Disc(c, r) => dist2(p, c) <= r,
            Shape::Rect(c, h, yaw) => {
                let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
                let (s, co) = yaw.sin_cos();
                let u = co * dx + s * dy;
                let v = -s * dx + co * dy;
                u.abs() <= h[0] && v.abs() <= h[1]
            }
            Shape::Capsule(a, b, r) => {
                let (bx, by) = (b[0] - a[0], b[1] - a[1]);
                let len2 = bx * bx + by * by;
                let t = if len2 > 0.0 {
                    (((p[0] - a[0]) * bx + (p[1] - a[1]) * by) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                dist2(p, [a[0] + t * bx, a[1] + t * by]) <= r
            }
            Shape::Aabb([x0, y0, x1, y1]) => p[0] >= x0 && p[0] <= x1 && p[1] >= y0 && p[1] <= y1,
            Shape::Grid(spacing, width) => {
                let near = |v: f32| {
                    let m = v.rem_euclid(spacing);
                    m.min(spacing - m) <= width / 2.0
                };
                near(p[0]) || near(p[1])
            }
        }
    }
}

/// Shapes in paint order (later ones on top), in two coordinate systems: the table plane
/// (through the view's mapping) and the image (pixels).
struct Scene {
    background: [u8; 3],
    world: Vec<(Shape, [u8; 3])>,
    image: Vec<(Shape, [u8; 3])>,
}

impl Scene {
    fn new(background: [u8; 3]) -> Self {
        Self {
            background,
            world: Vec::new(),
            image: Vec::new(),
        }
    }

    fn colour_at(&self, img: [f32; 2], world: [f32; 2]) -> [u8; 3] {
        if let Some((_, c)) = self.image.iter().rev().find(|(s, _)| s.contains(img)) {
            return *c;
        }
        self.world
            .iter()
            .rev()
            .find(|(s, _)| s.contains(world))
            .map_or(self.background, |(_, c)| *c)
    }

    /// Renders an h x w image; `to_world` maps pixel coordinates (x right, y down, pixel
    /// centres at +0.5) to the table plane.
    fn render(&self, h: u32, w: u32, to_world: impl Fn(f32, f32) -> [f32; 2]) -> RgbImage {
        const SS: u32 = 2;
        let mut img = RgbImage::new(w, h);
        for py in 0..h {
            for px in 0..w {
                let mut acc = [0u32; 3];
                for sy in 0..SS {
                    for sx in 0..SS {
                        let x = px as f32 + (sx as f32 + 0.5) / SS as f32;
                        let y = py as f32 + (sy as f32 + 0.5) / SS as f32;
                        let c = self.colour_at([x, y], to_world(x, y));
                        for k in 0..3 {
                            acc[k] += u32::from(c[k]);
                        }
                    }
                }
                let n = SS * SS;
                img.put_pixel(px, py, Rgb(acc.map(|v| ((v + n / 2) / n) as u8)));
            }
        }
        img
    }
}

fn shade(c: [u8; 3], f: f32) -> [u8; 3] {
    c.map(|v| (f32::from(v) * f).round().clamp(0.0, 255.0) as u8)
}

fn offset(p: [f32; 2], height: f32) -> [f32; 2] {
    [
        p[0] + SHADOW_SLOPE[0] * height,
        p[1] + SHADOW_SLOPE[1] * height,
    ]
}

impl Sim {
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

    fn block_shape(&self, scale: f32) -> Shape {
        let half = BLOCK_SIDE_M / 2.0 * scale;
        Shape::Rect(
            [self.block.pos[0], self.block.pos[1]],
            [half, half],
            self.block.yaw,
        )
    }

    fn render_top(&self, h: u32, w: u32) -> RgbImage {
        let ws = WORKSPACE;
        let mut sc = Scene::new(BACKGROUND);
        let ((tx0, tx1), (ty0, ty1)) = TABLE;
        sc.world
            .push((Shape::Aabb([tx0, ty0, tx1, ty1]), TABLE_COLOUR));
        sc.world
            .push((Shape::Disc(self.target, TARGET_RADIUS_M), PAD));
        let block_height = self.block.pos[2] - BLOCK_REST_Z;
        let bxy = [self.block.pos[0], self.block.pos[1]];
        // Shadows of everything above the table.
        if block_height > 1e-3 {
            let half = BLOCK_SIDE_M / 2.0;
            sc.world.push((
                Shape::Rect(offset(bxy, block_height), [half, half], self.block.yaw),
                SHADOW,
            ));
        }
        for arm in &self.arms {
            sc.world.push((
                Shape::Disc(offset([arm.pos[0], arm.pos[1]], arm.pos[2]), 0.022),
                SHADOW,
            ));
        }
        let block_scale = 1.0 + 1.5 * block_height;
        if self.held_by.is_none() {
            sc.world.push((self.block_shape(block_scale), BLOCK));
        }
        for (i, arm) in self.arms.iter().enumerate() {
            let colour = ARM_COLOURS[i % ARM_COLOURS.len()];
            let e = [arm.pos[0], arm.pos[1]];
            sc.world
                .push((Shape::Capsule(arm.base, e, 0.012), shade(colour, 0.75)));
            sc.world.push((Shape::Disc(arm.base, 0.03), BASE));
            let r = 0.02 + 0.08 * (arm.pos[2] - ws.z.0);
            sc.world.push((Shape::Disc(e, r), colour));
            if self.held_by == Some(i) {
                sc.world.push((self.block_shape(block_scale), BLOCK));
            }
            // Fingers: their spread shows the opening, their axis the yaw.
            let (s, c) = arm.yaw().sin_cos();
            let spread = 0.012 + 0.02 * arm.gripper;
            for sign in [-1.0f32, 1.0] {
                let f = [e[0] + sign * c * spread, e[1] + sign * s * spread];
                sc.world.push((Shape::Disc(f, 0.009), FINGER));
            }
        }
        let (sx, sy) = ((ws.x.1 - ws.x.0) / w as f32, (ws.y.1 - ws.y.0) / h as f32);
        sc.render(h, w, |x, y| [ws.x.0 + x * sx, ws.y.1 - y * sy])
    }

    fn render_wrist(&self, arm_index: usize, h: u32, w: u32) -> RgbImage {
        let Some(arm) = self.arms.get(arm_index).copied() else {
            return RgbImage::new(w, h);
        };
        let z = arm.pos[2] - WORKSPACE.z.0;
        // Closer to the table: darker (a crude depth cue).
        let table = shade(TABLE_COLOUR, (0.8 + 1.2 * z).clamp(0.6, 1.2));
        let mut sc = Scene::new(shade(BACKGROUND, 0.8));
        let ((tx0, tx1), (ty0, ty1)) = TABLE;
        sc.world.push((Shape::Aabb([tx0, ty0, tx1, ty1]), table));
        sc.world.push((
            Shape::Grid(GRID_SPACING_M, GRID_LINE_M),
            table.map(|v| v.saturating_sub(GRID_DARKEN)),
        ));
        // (the grid is only on the table: cover it outside)
        sc.world
            .insert(0, (Shape::Aabb([-10.0, -10.0, 10.0, 10.0]), sc.background));
        sc.world
            .push((Shape::Disc(self.target, TARGET_RADIUS_M), PAD));
        // The other arms seen from above.
        for (j, other) in self.arms.iter().enumerate() {
            if j != arm_index {
                let colour = ARM_COLOURS[j % ARM_COLOURS.len()];
                sc.world
                    .push((Shape::Disc([other.pos[0], other.pos[1]], 0.025), colour));
            }
        }
        let held_here = self.held_by == Some(arm_index);
        if held_here {
            // Right under the camera: drawn larger.
            sc.world.push((self.block_shape(1.5), BLOCK));
        } else {
            let scale = 1.0 + 1.5 * (self.block.pos[2] - BLOCK_REST_Z);
            sc.world.push((self.block_shape(scale), BLOCK));
        }
        // Fingers at the bottom of the image; the gap is the opening.
        let (wf, hf) = (w as f32, h as f32);
        let gap = (0.1 + 0.3 * arm.gripper) * wf;
        let finger_w = 0.08 * wf;
        let top = 0.62 * hf;
        let mid = wf / 2.0;
        let colour = ARM_COLOURS[arm_index % ARM_COLOURS.len()];
        sc.image.push((
            Shape::Aabb([mid - gap / 2.0 - finger_w, top, mid - gap / 2.0, hf]),
            colour,
        ));
        sc.image.push((
            Shape::Aabb([mid + gap / 2.0, top, mid + gap / 2.0 + finger_w, hf]),
            colour,
        ));
        let zoom = 0.5 + 3.0 * z;
        let win_w = WRIST_WINDOW_M * zoom;
        let m_per_px = win_w / wf;
        let (s, c) = arm.yaw().sin_cos();
        let (ex, ey) = (arm.pos[0], arm.pos[1]);
        sc.render(h, w, |x, y| {
            let u = (x - wf / 2.0) * m_per_px;
            let v = (hf / 2.0 - y) * m_per_px;
            [ex + c * u - s * v, ey + s * u + c * v]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAMS: [(u32, u32); 3] = [(256, 320), (128, 160), (128, 160)];

    fn count(img: &RgbImage, c: [u8; 3]) -> usize {
        img.pixels().filter(|p| p.0 == c).count()
    }

    #[test]
    fn views_have_the_camera_sizes_and_change_with_actions() {
        let mut s = Sim::robotwin(1);
        let before = s.render(&CAMS);
        assert_eq!(before[0].dimensions(), (320, 256));
        assert_eq!(before[2].dimensions(), (160, 128));
        let mut a = s.pose_action();
        a[0] -= 0.03; // left arm moves in x (not a multiple of the grid spacing)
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
    fn block_and_pad_are_visible_at_bench_sizes() {
        for seed in 0..20 {
            let s = Sim::robotwin(seed);
            let views = s.render(&Cameras::bench().sizes());
            assert_eq!(views[0].dimensions(), (64, 64));
            assert_eq!(views[1].dimensions(), (32, 32));
            assert!(count(&views[0], BLOCK) >= 4, "seed {seed}: block");
            assert!(count(&views[0], PAD) >= 4, "seed {seed}: pad");
            assert!(
                count(&views[0], ARM_COLOURS[0]) >= 1,
                "seed {seed}: left arm"
            );
            assert!(
                count(&views[0], ARM_COLOURS[1]) >= 1,
                "seed {seed}: right arm"
            );
        }
    }

    #[test]
    fn the_goal_view_differs_from_the_start() {
        let s = Sim::robotwin(4);
        assert!(s.render(&CAMS)[0] != s.goal().render(&CAMS)[0]);
    }

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("64x48", "top"), Ok((64, 48)));
        assert!(parse_size("64", "top").unwrap_err().starts_with("top:"));
        assert!(parse_size("0x4", "wrist")
            .unwrap_err()
            .starts_with("wrist:"));
    }

    /// Writes a scene's views as PNGs for a look by eye:
    /// `FARE_SIM_DUMP=/tmp/views cargo test -p fare-sim -- --ignored dump_views`.
    #[test]
    #[ignore = "writes files; run by hand"]
    fn dump_views() {
        let dir = std::path::PathBuf::from(
            std::env::var("FARE_SIM_DUMP").unwrap_or_else(|_| "sim-views".into()),
        );
        std::fs::create_dir_all(&dir).unwrap();
        let mut s = Sim::robotwin(0);
        let mut a = s.pose_action();
        a[0..3].copy_from_slice(&[s.block.pos[0], s.block.pos[1], 0.05]);
        for _ in 0..40 {
            s.step(&a);
        }
        for cams in [CAMS.to_vec(), Cameras::bench().sizes()] {
            let tag = cams[0].0;
            for (i, v) in s.render(&cams).iter().enumerate() {
                v.save(dir.join(format!("view{i}_{tag}.png"))).unwrap();
            }
            s.goal().render(&cams)[0]
                .save(dir.join(format!("goal0_{tag}.png")))
                .unwrap();
        }
    }
}
