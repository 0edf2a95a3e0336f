//! Injected execution failures and the episode log.
//!
//! A [`FailureConfig`] says how often each kind of failure happens. Every draw comes from a
//! generator keyed by the episode seed, the failure kind and the *index of the event* it
//! applies to (the n-th grasp, the n-th hold, the n-th release; for per-step slips the step),
//! never from a shared stream: two policies that run the same seed see the same failures
//! at the same events, however differently they got there. This is what makes the variants
//! of a benchmark comparable.

use std::fmt;
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::world::GRASP_RADIUS_M;

/// The three kinds of execution failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureKind {
    /// A grasp that misses: position noise at the moment the gripper closes.
    GraspMiss,
    /// The block slips out of the gripper during transport.
    Slip,
    /// The block is nudged away when the gripper releases it.
    ReleaseNudge,
}

impl FailureKind {
    /// Every kind, in a fixed order.
    pub const ALL: [FailureKind; 3] = [Self::GraspMiss, Self::Slip, Self::ReleaseNudge];

    /// The snake_case name (as in configs and logs).
    pub fn name(self) -> &'static str {
        match self {
            Self::GraspMiss => "grasp_miss",
            Self::Slip => "slip",
            Self::ReleaseNudge => "release_nudge",
        }
    }

    fn stream(self) -> u64 {
        match self {
            Self::GraspMiss => 1,
            Self::Slip => 2,
            Self::ReleaseNudge => 3,
        }
    }
}

impl fmt::Display for FailureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A grasp that misses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspMissConfig {
    /// Probability that a grasp misses, drawn per grasp (the n-th time a gripper closes where
    /// it would have caught the block).
    pub probability: f32,
    /// Range of the horizontal position error at the moment of closing (metres). Its lower
    /// end must exceed the grasp radius, so an injected miss always misses.
    pub offset_m: [f32; 2],
    /// At most this many misses per episode.
    pub max_per_episode: u32,
}

impl Default for GraspMissConfig {
    fn default() -> Self {
        Self {
            probability: 0.0,
            offset_m: [0.05, 0.07],
            max_per_episode: 1,
        }
    }
}

/// When a slip is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlipMode {
    /// Every transport step (the block held and off the table) slips with `probability`,
    /// drawn per absolute step.
    PerStep,
    /// Every hold slips with `probability`, after a seeded number of transport steps drawn
    /// from `after_steps` (per hold index).
    PerHold,
}

/// A block that slips out of the gripper during transport.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlipConfig {
    /// Per-step or per-hold draws.
    pub mode: SlipMode,
    /// Probability per transport step (`per_step`) or per hold (`per_hold`).
    pub probability: f32,
    /// `per_hold`: the slip comes after this many transport steps (inclusive range).
    pub after_steps: [u32; 2],
    /// At most this many slips per episode.
    pub max_per_episode: u32,
}

impl Default for SlipConfig {
    fn default() -> Self {
        Self {
            mode: SlipMode::PerHold,
            probability: 0.0,
            after_steps: [5, 25],
            max_per_episode: 1,
        }
    }
}

/// The block nudged away on release.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReleaseNudgeConfig {
    /// Probability per release (the n-th time a gripper opens while holding the block).
    pub probability: f32,
    /// Range of the horizontal displacement (metres). The default's lower end is more than
    /// the pad's diameter, so a nudged block never stays on the pad.
    pub distance_m: [f32; 2],
    /// At most this many nudges per episode.
    pub max_per_episode: u32,
}

impl Default for ReleaseNudgeConfig {
    fn default() -> Self {
        Self {
            probability: 0.0,
            distance_m: [0.10, 0.14],
            max_per_episode: 1,
        }
    }
}

/// Which failures an episode gets. `Default` is [`FailureConfig::none`]; a missing field
/// keeps its default (probability 0: off).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailureConfig {
    /// Grasps that miss.
    pub grasp_miss: GraspMissConfig,
    /// Blocks that slip during transport.
    pub slip: SlipConfig,
    /// Blocks nudged on release.
    pub release_nudge: ReleaseNudgeConfig,
}

/// A bad [`FailureConfig`] value (the message names the field).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("failure config: {0}")]
pub struct FailureConfigError(pub String);

impl FailureConfig {
    /// No failures.
    pub fn none() -> Self {
        Self::default()
    }

    /// The default mix: each kind with probability 1/3 on its first chance, at most one of
    /// each per episode.
    pub fn mix() -> Self {
        let p = 1.0 / 3.0;
        Self {
            grasp_miss: GraspMissConfig {
                probability: p,
                ..Default::default()
            },
            slip: SlipConfig {
                probability: p,
                ..Default::default()
            },
            release_nudge: ReleaseNudgeConfig {
                probability: p,
                ..Default::default()
            },
        }
    }

    /// Only `kind`, always (probability 1 at its first chance, once per episode).
    pub fn only(kind: FailureKind) -> Self {
        let mut c = Self::none();
        match kind {
            FailureKind::GraspMiss => c.grasp_miss.probability = 1.0,
            FailureKind::Slip => c.slip.probability = 1.0,
            FailureKind::ReleaseNudge => c.release_nudge.probability = 1.0,
        }
        c
    }

    /// Whether any failure can happen.
    pub fn is_none(&self) -> bool {
        self.grasp_miss.probability == 0.0
            && self.slip.probability == 0.0
            && self.release_nudge.probability == 0.0
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), FailureConfigError> {
        let prob = |name: &str, p: f32| {
            if (0.0..=1.0).contains(&p) {
                Ok(())
            } else {
                Err(FailureConfigError(format!(
                    "{name}: must be in [0, 1], got {p}"
                )))
            }
        };
        let range = |name: &str, r: [f32; 2], min: f32| {
            if r.iter().all(|v| v.is_finite()) && r[0] >= min && r[0] <= r[1] {
                Ok(())
            } else {
                Err(FailureConfigError(format!(
                    "{name}: must be [lo, hi] with {min} <= lo <= hi, got {r:?}"
                )))
            }
        };
        prob("grasp_miss.probability", self.grasp_miss.probability)?;
        // (strictly above the radius: an injected miss must miss)
        range(
            "grasp_miss.offset_m",
            self.grasp_miss.offset_m,
            GRASP_RADIUS_M + 1e-3,
        )?;
        prob("slip.probability", self.slip.probability)?;
        let s = self.slip.after_steps;
        if s[0] > s[1] {
            return Err(FailureConfigError(format!(
                "slip.after_steps: must be [lo, hi] with lo <= hi, got {s:?}"
            )));
        }
        prob("release_nudge.probability", self.release_nudge.probability)?;
        range(
            "release_nudge.distance_m",
            self.release_nudge.distance_m,
            0.0,
        )?;
        Ok(())
    }
}

/// Named presets: `none`, `mix`, or a kind's name (that kind only, always).
impl FromStr for FailureConfig {
    type Err = FailureConfigError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Self::none()),
            "mix" | "default" => Ok(Self::mix()),
            "grasp_miss" => Ok(Self::only(FailureKind::GraspMiss)),
            "slip" => Ok(Self::only(FailureKind::Slip)),
            "release_nudge" => Ok(Self::only(FailureKind::ReleaseNudge)),
            other => Err(FailureConfigError(format!(
                "unknown preset {other:?} (none, mix, grasp_miss, slip, release_nudge)"
            ))),
        }
    }
}

/// What happened in an episode, step by step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum EventKind {
    /// An arm caught the block.
    Grasp {
        /// The arm.
        arm: usize,
        /// Horizontal distance from the end effector to the block's centre when it closed
        /// (metres; absent, 0, in logs written before it was recorded).
        #[serde(default)]
        distance: f32,
    },
    /// An arm let go of the block.
    Release {
        /// The arm.
        arm: usize,
    },
    /// Injected: the grasp missed by `offset` (metres, x y).
    GraspMiss {
        /// The arm.
        arm: usize,
        /// Position error at the moment of closing.
        offset: [f32; 2],
    },
    /// Injected: the block slipped out of the gripper.
    Slip {
        /// The arm.
        arm: usize,
    },
    /// Injected: the released block was pushed by `offset` (metres, x y).
    ReleaseNudge {
        /// The arm.
        arm: usize,
        /// Displacement.
        offset: [f32; 2],
    },
    /// The block came to rest on the pad (the first time).
    Success,
    /// A gripper closed while the block rested out of its reach: the policy's own miss,
    /// not an injected failure. `distance` is horizontal (metres), `height` the end
    /// effector's z.
    ClosedAway {
        /// The arm.
        arm: usize,
        /// Horizontal distance to the block's centre.
        distance: f32,
        /// End-effector height.
        height: f32,
    },
}

impl EventKind {
    /// The failure kind of an injected event.
    pub fn failure(&self) -> Option<FailureKind> {
        match self {
            Self::GraspMiss { .. } => Some(FailureKind::GraspMiss),
            Self::Slip { .. } => Some(FailureKind::Slip),
            Self::ReleaseNudge { .. } => Some(FailureKind::ReleaseNudge),
            _ => None,
        }
    }
}

/// One log entry: `step` is the 0-based index of the action step during which it happened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// Action step index.
    pub step: u64,
    /// What happened.
    #[serde(flatten)]
    pub kind: EventKind,
}

/// A generator for one draw: keyed by the seed, the kind and the event index.
fn draw(seed: u64, kind: FailureKind, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6661_7265_5f66_6169); // "fare_fai"
    rng.set_stream(kind.stream());
    // 16 words per draw, far more than one draw uses.
    rng.set_word_pos(u128::from(index) * 16);
    rng
}

fn in_range(rng: &mut ChaCha8Rng, r: [f32; 2]) -> f32 {
    if r[1] > r[0] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

fn direction(rng: &mut ChaCha8Rng, len: f32) -> [f32; 2] {
    let a = rng.random_range(0.0..std::f32::consts::TAU);
    [len * a.cos(), len * a.sin()]
}

/// The per-episode failure state the simulator consults.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Injector {
    cfg: FailureConfig,
    seed: u64,
    grasps: u64,
    holds: u64,
    releases: u64,
    counts: [u32; 3],
    /// Transport steps left before the current hold slips (per-hold mode).
    slip_in: Option<u32>,
}

impl Injector {
    pub(crate) fn new(cfg: FailureConfig, seed: u64) -> Self {
        Self {
            cfg,
            seed,
            grasps: 0,
            holds: 0,
            releases: 0,
            counts: [0; 3],
            slip_in: None,
        }
    }

    pub(crate) fn config(&self) -> &FailureConfig {
        &self.cfg
    }

    fn room(&self, kind: FailureKind, max: u32) -> bool {
        self.counts[kind.stream() as usize - 1] < max
    }

    fn count(&mut self, kind: FailureKind) {
        self.counts[kind.stream() as usize - 1] += 1;
    }

    /// A gripper closed where it would catch the block: `Some(offset)` makes it miss.
    pub(crate) fn on_grasp(&mut self) -> Option<[f32; 2]> {
        let c = &self.cfg.grasp_miss;
        let mut rng = draw(self.seed, FailureKind::GraspMiss, self.grasps);
        self.grasps += 1;
        let u: f32 = rng.random();
        if u < c.probability && self.room(FailureKind::GraspMiss, c.max_per_episode) {
            let len = in_range(&mut rng, c.offset_m);
            self.count(FailureKind::GraspMiss);
            Some(direction(&mut rng, len))
        } else {
            None
        }
    }

    /// A hold began: decides (per-hold mode) whether and when it slips.
    pub(crate) fn on_hold(&mut self) {
        let c = &self.cfg.slip;
        let mut rng = draw(self.seed, FailureKind::Slip, self.holds);
        self.holds += 1;
        self.slip_in = None;
        if c.mode == SlipMode::PerHold {
            let u: f32 = rng.random();
            if u < c.probability {
                let [lo, hi] = c.after_steps;
                self.slip_in = Some(rng.random_range(lo..=hi));
            }
        }
    }

    /// One transport step at absolute `step`: whether the block slips now.
    pub(crate) fn on_transport(&mut self, step: u64) -> bool {
        let c = &self.cfg.slip;
        if !self.room(FailureKind::Slip, c.max_per_episode) {
            return false;
        }
        let fire = match c.mode {
            SlipMode::PerStep => {
                // (per-step draws use indices far from the per-hold ones)
                let mut rng = draw(self.seed, FailureKind::Slip, (1 << 40) + step);
                rng.random::<f32>() < c.probability
            }
            SlipMode::PerHold => match self.slip_in {
                Some(0) => true,
                Some(n) => {
                    self.slip_in = Some(n - 1);
                    false
                }
                None => false,
            },
        };
        if fire {
            self.slip_in = None;
            self.count(FailureKind::Slip);
        }
        fire
    }

    /// The held block is released: `Some(offset)` nudges it.
    pub(crate) fn on_release(&mut self) -> Option<[f32; 2]> {
        let c = &self.cfg.release_nudge;
        let mut rng = draw(self.seed, FailureKind::ReleaseNudge, self.releases);
        self.releases += 1;
        self.slip_in = None;
        let u: f32 = rng.random();
        if u < c.probability && self.room(FailureKind::ReleaseNudge, c.max_per_episode) {
            let len = in_range(&mut rng, c.distance_m);
            self.count(FailureKind::ReleaseNudge);
            Some(direction(&mut rng, len))
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_validate() {
        for name in ["none", "mix", "grasp_miss", "slip", "release_nudge"] {
            let c: FailureConfig = name.parse().unwrap();
            c.validate().unwrap();
        }
        assert!(FailureConfig::none().is_none());
        assert!(!FailureConfig::mix().is_none());
        let e = "often".parse::<FailureConfig>().unwrap_err().to_string();
        assert!(e.contains("unknown preset"), "{e}");
    }

    #[test]
    fn bad_values_name_their_field() {
        let mut c = FailureConfig::mix();
        c.slip.probability = 1.5;
        assert!(c.validate().unwrap_err().0.starts_with("slip.probability"));
        let mut c = FailureConfig::none();
        c.grasp_miss.offset_m = [0.01, 0.02];
        assert!(c
            .validate()
            .unwrap_err()
            .0
            .starts_with("grasp_miss.offset_m"));
        let mut c = FailureConfig::none();
        c.slip.after_steps = [9, 3];
        assert!(c.validate().unwrap_err().0.starts_with("slip.after_steps"));
        let mut c = FailureConfig::none();
        c.release_nudge.distance_m = [f32::NAN, 0.1];
        assert!(c
            .validate()
            .unwrap_err()
            .0
            .starts_with("release_nudge.distance_m"));
    }

    #[test]
    fn serde_round_trip_and_partial_configs() {
        let c = FailureConfig::mix();
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<FailureConfig>(&s).unwrap(), c);
        let partial: FailureConfig =
            serde_json::from_str(r#"{"slip": {"probability": 0.5, "mode": "per_step"}}"#).unwrap();
        assert_eq!(partial.slip.probability, 0.5);
        assert_eq!(partial.slip.mode, SlipMode::PerStep);
        assert_eq!(partial.grasp_miss, GraspMissConfig::default());
        let e = serde_json::from_str::<FailureConfig>(r#"{"slips": {}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("slips"), "{e}");
    }

    #[test]
    fn draws_depend_on_the_event_index_only() {
        // The same seed gives the same decision for the n-th grasp, whatever came between.
        let cfg = FailureConfig {
            grasp_miss: GraspMissConfig {
                probability: 0.5,
                max_per_episode: 100,
                ..Default::default()
            },
            ..Default::default()
        };
        let mut a = Injector::new(cfg.clone(), 11);
        let mut b = Injector::new(cfg, 11);
        b.on_release();
        b.on_hold();
        let xs: Vec<_> = (0..32).map(|_| a.on_grasp()).collect();
        let ys: Vec<_> = (0..32).map(|_| b.on_grasp()).collect();
        assert_eq!(xs, ys);
        let misses = xs.iter().filter(|m| m.is_some()).count();
        assert!((4..=28).contains(&misses), "{misses} of 32 at p = 0.5");
        for m in xs.iter().flatten() {
            let len = (m[0] * m[0] + m[1] * m[1]).sqrt();
            assert!((0.05 - 1e-6..=0.07 + 1e-6).contains(&len), "{len}");
        }
    }

    #[test]
    fn caps_and_zero_probability_hold() {
        let mut inj = Injector::new(FailureConfig::only(FailureKind::GraspMiss), 3);
        assert!(inj.on_grasp().is_some());
        assert!(inj.on_grasp().is_none(), "at most one per episode");
        let mut none = Injector::new(FailureConfig::none(), 3);
        for step in 0..1000 {
            assert!(none.on_grasp().is_none());
            none.on_hold();
            assert!(!none.on_transport(step));
            assert!(none.on_release().is_none());
        }
    }

    #[test]
    fn per_hold_slips_come_after_the_drawn_steps() {
        let mut cfg = FailureConfig::only(FailureKind::Slip);
        cfg.slip.after_steps = [3, 3];
        let mut inj = Injector::new(cfg, 5);
        inj.on_hold();
        let fired: Vec<bool> = (0..6).map(|s| inj.on_transport(s)).collect();
        assert_eq!(fired, [false, false, false, true, false, false]);
    }
}
