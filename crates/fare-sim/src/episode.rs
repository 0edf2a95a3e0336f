//! Expert episodes at the server's cadence: what the dataset records.
//!
//! The cadence is LingBot-VA's: a latent frame covers 4 video frames and `action_per_frame`
//! actions, so a keyframe is taken after every `keyframe_every` = 4 executed steps (with
//! RoboTwin's 16 actions per latent frame); the first observation is keyframe 0. A chunk
//! is two latent frames; chunk 0 pins the first observation as its first latent frame, so
//! it executes `action_per_frame` steps and every later chunk `2 · action_per_frame`. An
//! episode ends at the end of the chunk during which the block first came to rest on the
//! pad, as an online episode would: `steps = action_per_frame · (2n + 1)` for some n ≥ 0.

use std::f32::consts::FRAC_PI_4;

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::expert::{Expert, ExpertConfig, Stage};
use crate::failure::{Event, FailureConfig};
use crate::render::Cameras;
use crate::world::{yaw_quat, Phase, Sim, MAX_STEP_M};

/// The task's instruction.
pub const INSTRUCTION: &str = "pick up the red block and place it on the green pad";

/// How expert episodes are run and recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    /// Camera sizes; `None` renders nothing (fast runs that only need the state).
    pub cameras: Option<Cameras>,
    /// Actions per latent frame (RoboTwin: 16).
    pub action_per_frame: u32,
    /// Executed steps per keyframe (LingBot-VA: 4 keyframes per latent frame of 16 steps).
    pub keyframe_every: u32,
    /// The episode gives up (unsuccessful) after this many steps.
    pub max_steps: u32,
    /// Injected failures.
    pub failures: FailureConfig,
    /// The expert's noise.
    pub expert: ExpertConfig,
    /// Fraction of episodes whose working arm starts from a random pose
    /// ([`DISPLACED_START`]: anywhere over the table at 3-16 cm, yaw within ±45°, gripper
    /// open or closed, each drawn from the seed) instead of at home. Such demonstrations
    /// show the expert reaching the block from where a missed grasp, a slip or a revised
    /// history leaves the arm, without showing the failure itself. 0 (the default) starts
    /// every episode at home.
    pub displaced_start: f32,
    /// DART-style pushes of the working arm that the closed-loop expert corrects.
    pub perturb: PerturbConfig,
}

/// DART-style perturbations: in a fraction of the episodes (drawn per seed) the working
/// arm is pushed off the expert's course a few times while it approaches, descends to or
/// carries the block; the expert, closed-loop on the true state, corrects. The demos then
/// cover states near a missed grasp with successful behaviour. A push adds a fixed
/// horizontal velocity to the commanded position for a number of steps; the executed
/// actions (what the dataset records) include it, and the pushed steps are listed in the
/// episode's [`Push`] records so that a trainer can keep them out of the imitation loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerturbConfig {
    /// Fraction of the episodes that are pushed (0: none, the default).
    pub fraction: f32,
    /// Pushes per pushed episode, drawn from this range.
    pub pushes: [u32; 2],
    /// Steps one push lasts.
    pub steps: [u32; 2],
    /// Push speed (metres per step, horizontal, in a random direction).
    pub speed_m: [f32; 2],
    /// Chance per eligible step that a push starts (while pushes are left).
    pub start_chance: f32,
}

impl Default for PerturbConfig {
    fn default() -> Self {
        Self {
            fraction: 0.0,
            pushes: [1, 2],
            steps: [6, 14],
            speed_m: [0.002, 0.005],
            start_chance: 0.04,
        }
    }
}

impl PerturbConfig {
    fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.fraction) {
            return Err(format!(
                "perturb.fraction: must be a fraction in [0, 1], got {}",
                self.fraction
            ));
        }
        if !(0.0..=1.0).contains(&self.start_chance) {
            return Err(format!(
                "perturb.start_chance: must be a probability in [0, 1], got {}",
                self.start_chance
            ));
        }
        for (name, [lo, hi]) in [
            ("perturb.pushes", self.pushes),
            ("perturb.steps", self.steps),
        ] {
            if lo > hi || hi == 0 {
                return Err(format!(
                    "{name}: expected a range [lo, hi] with lo <= hi, hi >= 1, got [{lo}, {hi}]"
                ));
            }
        }
        let [lo, hi] = self.speed_m;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi && hi <= MAX_STEP_M / 2.0) {
            return Err(format!(
                "perturb.speed_m: expected 0 <= lo <= hi <= {} (half the largest step), got [{lo}, {hi}]",
                MAX_STEP_M / 2.0
            ));
        }
        Ok(())
    }
}

/// One push of a perturbed episode: steps `step..step + steps` had `velocity_m` (x, y,
/// metres per step) added to the commanded position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Push {
    /// First pushed step (0-based).
    pub step: u64,
    /// Pushed steps.
    pub steps: u64,
    /// Added horizontal velocity (metres per step).
    pub velocity_m: [f32; 2],
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            cameras: Some(Cameras::default()),
            action_per_frame: 16,
            keyframe_every: 4,
            max_steps: 1200,
            failures: FailureConfig::none(),
            expert: ExpertConfig::default(),
            displaced_start: 0.0,
            perturb: PerturbConfig::default(),
        }
    }
}

/// Where a displaced start may put the working arm: x, y and z ranges (metres, world
/// frame; over the table, above the block's height).
pub const DISPLACED_START: ((f32, f32), (f32, f32), (f32, f32)) =
    ((-0.32, 0.32), (-0.04, 0.40), (0.03, 0.16));

impl EpisodeConfig {
    /// Checks the cadence and the failures; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.action_per_frame == 0 {
            return Err("action_per_frame: must be at least 1".into());
        }
        if self.keyframe_every == 0 || self.action_per_frame % self.keyframe_every != 0 {
            return Err(format!(
                "keyframe_every: must divide action_per_frame = {}, got {}",
                self.action_per_frame, self.keyframe_every
            ));
        }
        if let Some(c) = &self.cameras {
            for (name, (h, w)) in [("cameras.top", c.top), ("cameras.wrist", c.wrist)] {
                if h == 0 || w == 0 {
                    return Err(format!("{name}: sizes must be at least 1x1, got {h}x{w}"));
                }
            }
        }
        if !(0.0..=1.0).contains(&self.displaced_start) {
            return Err(format!(
                "displaced_start: must be a fraction in [0, 1], got {}",
                self.displaced_start
            ));
        }
        if self.max_steps < self.action_per_frame {
            return Err(format!(
                "max_steps: must be at least action_per_frame = {}, got {}",
                self.action_per_frame, self.max_steps
            ));
        }
        self.perturb.validate()?;
        self.failures.validate().map_err(|e| e.0)
    }

    /// Whether `steps` executed steps end a chunk (chunk 0 has `action_per_frame` steps,
    /// later chunks twice that).
    pub fn chunk_boundary(&self, steps: u64) -> bool {
        let a = u64::from(self.action_per_frame);
        steps >= a && (steps - a) % (2 * a) == 0
    }
}

/// One expert episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Scene, failure and expert seed.
    pub seed: u64,
    /// Views per camera (top, left wrist, right wrist), each a list of keyframes: index 0
    /// the initial observation, then one after every `keyframe_every` steps.
    pub views: Vec<Vec<RgbImage>>,
    /// Executed actions, `steps x channels`, row-major.
    pub actions: Vec<f32>,
    /// Channels per step.
    pub channels: usize,
    /// The phase after each step.
    pub phase: Vec<Phase>,
    /// Φ at each keyframe.
    pub progress: Vec<f32>,
    /// The step during which the block first came to rest on the pad.
    pub success_step: Option<u64>,
    /// The episode log.
    pub log: Vec<Event>,
    /// Whether the working arm started from a displaced pose
    /// ([`EpisodeConfig::displaced_start`]).
    pub displaced_start: bool,
    /// The pushes of a perturbed episode ([`EpisodeConfig::perturb`]); empty otherwise.
    pub pushes: Vec<Push>,
}

impl Episode {
    /// Executed steps.
    pub fn steps(&self) -> usize {
        self.phase.len()
    }

    /// Keyframes (Φ values; views where rendered).
    pub fn keyframes(&self) -> usize {
        self.progress.len()
    }

    /// Whether the task succeeded.
    pub fn success(&self) -> bool {
        self.success_step.is_some()
    }
}

/// Runs the expert on the RoboTwin scene of `seed`.
pub fn run_expert(seed: u64, cfg: &EpisodeConfig) -> Result<Episode, String> {
    cfg.validate()?;
    let mut sim = Sim::robotwin(seed).with_failures(cfg.failures.clone());
    let mut expert = Expert::new(&sim, seed, &cfg.expert);
    let displaced_start = displace(&mut sim, expert.arm(), seed, cfg.displaced_start);
    let mut pusher = Pusher::new(seed, &cfg.perturb);
    let sizes = cfg.cameras.map(|c| c.sizes());
    let mut views: Vec<Vec<RgbImage>> = vec![Vec::new(); sizes.as_ref().map_or(0, Vec::len)];
    let capture = |sim: &Sim, views: &mut Vec<Vec<RgbImage>>| {
        if let Some(s) = &sizes {
            for (v, img) in views.iter_mut().zip(sim.render(s)) {
                v.push(img);
            }
        }
    };
    capture(&sim, &mut views);
    let mut progress = vec![sim.phi()];
    let mut actions = Vec::new();
    let mut phase = Vec::new();
    loop {
        let mut a = expert.act(&sim);
        pusher.apply(&sim, &expert, &mut a);
        actions.extend(sim.step(&a));
        phase.push(sim.phase());
        let t = sim.steps_done();
        if t % u64::from(cfg.keyframe_every) == 0 {
            capture(&sim, &mut views);
            progress.push(sim.phi());
        }
        if sim.succeeded() && cfg.chunk_boundary(t) || t >= u64::from(cfg.max_steps) {
            break;
        }
    }
    Ok(Episode {
        seed,
        views,
        actions,
        channels: sim.channels(),
        phase,
        progress,
        success_step: sim.success_step(),
        log: sim.log().to_vec(),
        displaced_start,
        pushes: pusher.finish(),
    })
}

/// Draws and applies the pushes of one episode (its own random stream, so the scene, the
/// failures and the expert's noise are those of the same seed unpushed).
struct Pusher {
    rng: ChaCha8Rng,
    cfg: PerturbConfig,
    left: u32,
    active: Option<Push>,
    done: Vec<Push>,
}

impl Pusher {
    fn new(seed: u64, cfg: &PerturbConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7075_7368_6573_2121); // "pushes!!"
        let left = if cfg.fraction > 0.0 && rng.random::<f32>() < cfg.fraction {
            rng.random_range(cfg.pushes[0]..=cfg.pushes[1])
        } else {
            0
        };
        Self {
            rng,
            cfg: cfg.clone(),
            left,
            active: None,
            done: Vec::new(),
        }
    }

    /// Every push of the episode, the one still going at its end included.
    fn finish(mut self) -> Vec<Push> {
        self.done.extend(self.active.take());
        self.done
    }

    /// Adds the current push (starting one if the dice say so) to the command `a`.
    fn apply(&mut self, sim: &Sim, expert: &Expert, a: &mut [f32]) {
        let t = sim.steps_done();
        if self.active.is_some_and(|p| t >= p.step + p.steps) {
            self.done.extend(self.active.take());
        }
        let eligible = matches!(
            expert.stage(),
            Stage::Approach | Stage::Descend | Stage::Carry
        );
        if self.active.is_none()
            && self.left > 0
            && eligible
            && self.rng.random::<f32>() < self.cfg.start_chance
        {
            let steps = self.rng.random_range(self.cfg.steps[0]..=self.cfg.steps[1]);
            let [lo, hi] = self.cfg.speed_m;
            let speed = if hi > lo {
                self.rng.random_range(lo..=hi)
            } else {
                lo
            };
            let dir = self
                .rng
                .random_range(-std::f32::consts::PI..std::f32::consts::PI);
            self.active = Some(Push {
                step: t,
                steps: u64::from(steps),
                velocity_m: [speed * dir.cos(), speed * dir.sin()],
            });
            self.left -= 1;
        }
        let Some(p) = self.active else { return };
        let arm = &sim.arms[expert.arm()];
        let ch = &sim.layout()[expert.arm()];
        // The pushed command, still a reachable step (executed = commanded).
        let mut step: [f32; 3] = std::array::from_fn(|k| a[ch.position[k]] - arm.pos[k]);
        step[0] += p.velocity_m[0];
        step[1] += p.velocity_m[1];
        let n = step.iter().map(|v| v * v).sum::<f32>().sqrt();
        let max = MAX_STEP_M * 0.99;
        let scale = if n > max { max / n } else { 1.0 };
        for k in 0..3 {
            a[ch.position[k]] = arm.pos[k] + step[k] * scale;
        }
    }
}

/// With probability `fraction` (drawn from `seed`), moves arm `arm` of `sim` to a random
/// pose in [`DISPLACED_START`]; says whether it did. The draws come from their own stream,
/// so the scene, the failures and the expert's noise are those of the same seed at home.
fn displace(sim: &mut Sim, arm: usize, seed: u64, fraction: f32) -> bool {
    if fraction <= 0.0 {
        return false;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6469_7370_6c61_6365); // "displace"
    if rng.random::<f32>() >= fraction {
        return false;
    }
    let ((x0, x1), (y0, y1), (z0, z1)) = DISPLACED_START;
    let a = &mut sim.arms[arm];
    a.pos = [
        rng.random_range(x0..x1),
        rng.random_range(y0..y1),
        rng.random_range(z0..z1),
    ];
    a.quat = yaw_quat(rng.random_range(-FRAC_PI_4..FRAC_PI_4));
    a.gripper = if rng.random_bool(0.5) { 1.0 } else { 0.0 };
    true
}
