//! Arm layout of the action space and the motion statistics built on it:
//! `M_{t,b}` / `G_{t,b}` for the admissibility gate `g_t` (§III-A) and `m_q`, the maximum
//! arm displacement of a predicted chunk, for the motion term of Eq. 6 (§III-C).
//!
//! The paper does not define "displacement" or "gripper variation" exactly; both are
//! named config values ([`DisplacementMeasure`], [`GripperMeasure`]) with these defaults:
//! - displacement = [`DisplacementMeasure::MaxExcursion`], `max_h ||x_h - x_1||` over the
//!   chunk's end-effector positions: it matches "maximum arm displacement within the
//!   chunk", sees out-and-back motions that a net first-to-last distance misses, and unlike
//!   a path length it is not inflated by small jitter in the commands;
//! - gripper variation = [`GripperMeasure::Range`], `max_h g_h - min_h g_h`: any opening or
//!   closing inside the chunk counts, once.

use crate::error::ConfigError;
use crate::types::ActionChunk;
use serde::{Deserialize, Serialize};

/// Channels of one arm in the action vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmChannels {
    /// Arm name, used in records (e.g. which arm made the state inadmissible).
    pub name: String,
    /// End-effector position channels (x, y, z).
    pub position: [usize; 3],
    /// Orientation channels (quaternion). Not used by any statistic of the paper; listed
    /// so the layout documents the whole action vector and is range-checked.
    #[serde(default)]
    pub rotation: Vec<usize>,
    /// Gripper channel; `None` for an arm without a gripper (its `G` is then 0).
    pub gripper: Option<usize>,
}

/// The action-space layout: channel count and the arms in it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionLayout {
    /// Channels per action step (`C`).
    pub channels: usize,
    /// The arms; at least one.
    pub arms: Vec<ArmChannels>,
}

/// RoboTwin's 16-channel layout: per arm xyz, quaternion, gripper.
pub const ROBOTWIN_CHANNELS: usize = 16;

impl ActionLayout {
    /// The RoboTwin layout: left xyz 0..2, quaternion 3..6, gripper 7; right xyz 8..10,
    /// quaternion 11..14, gripper 15.
    pub fn robotwin() -> Self {
        Self {
            channels: ROBOTWIN_CHANNELS,
            arms: vec![
                ArmChannels {
                    name: "left".into(),
                    position: [0, 1, 2],
                    rotation: vec![3, 4, 5, 6],
                    gripper: Some(7),
                },
                ArmChannels {
                    name: "right".into(),
                    position: [8, 9, 10],
                    rotation: vec![11, 12, 13, 14],
                    gripper: Some(15),
                },
            ],
        }
    }

    /// Checks that the layout is usable: at least one arm, unique names, every index in
    /// range, no channel used twice.
    pub fn validate(&self, field: &str) -> Result<(), ConfigError> {
        if self.channels == 0 {
            return Err(ConfigError::new(
                format!("{field}.channels"),
                "must be >= 1",
            ));
        }
        if self.arms.is_empty() {
            return Err(ConfigError::new(
                format!("{field}.arms"),
                "at least one arm is needed",
            ));
        }
        let mut used = vec![false; self.channels];
        for (b, arm) in self.arms.iter().enumerate() {
            let path = format!("{field}.arms[{b}]");
            if self.arms[..b].iter().any(|a| a.name == arm.name) {
                return Err(ConfigError::new(
                    format!("{path}.name"),
                    format!("duplicate arm name {:?}", arm.name),
                ));
            }
            let channels = arm
                .position
                .iter()
                .chain(&arm.rotation)
                .chain(arm.gripper.iter());
            for &c in channels {
                if c >= self.channels {
                    return Err(ConfigError::new(
                        path,
                        format!("channel {c} out of range for {} channels", self.channels),
                    ));
                }
                if std::mem::replace(&mut used[c], true) {
                    return Err(ConfigError::new(path, format!("channel {c} is used twice")));
                }
            }
        }
        Ok(())
    }
}

impl Default for ActionLayout {
    fn default() -> Self {
        Self::robotwin()
    }
}

/// How an arm's end-effector displacement over a chunk is measured (positions `x_1..x_T`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisplacementMeasure {
    /// `max_h ||x_h - x_1||` (default; see the module docs).
    #[default]
    MaxExcursion,
    /// `||x_T - x_1||`.
    Net,
    /// `sum_h ||x_{h+1} - x_h||`.
    PathLength,
}

/// How an arm's gripper variation over a chunk is measured (gripper values `g_1..g_T`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperMeasure {
    /// `max_h g_h - min_h g_h` (default).
    #[default]
    Range,
    /// `|g_T - g_1|`.
    Net,
    /// `sum_h |g_{h+1} - g_h|`.
    TotalVariation,
}

/// Motion statistics of one arm over one chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmMotion {
    /// Arm name from the layout.
    pub arm: String,
    /// `M_b`: end-effector displacement (robot units, e.g. metres).
    pub displacement: f64,
    /// `G_b`: gripper variation (robot units).
    pub gripper_variation: f64,
}

fn position(chunk: &ActionChunk, arm: &ArmChannels, t: usize) -> [f64; 3] {
    arm.position.map(|c| chunk.at(t, c))
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// End-effector displacement of `arm` over a validated chunk.
pub fn arm_displacement(
    chunk: &ActionChunk,
    arm: &ArmChannels,
    measure: DisplacementMeasure,
) -> f64 {
    let first = position(chunk, arm, 0);
    let last = chunk.steps - 1;
    match measure {
        DisplacementMeasure::MaxExcursion => (0..chunk.steps)
            .map(|t| distance(position(chunk, arm, t), first))
            .fold(0.0, f64::max),
        DisplacementMeasure::Net => distance(position(chunk, arm, last), first),
        DisplacementMeasure::PathLength => (1..chunk.steps)
            .map(|t| distance(position(chunk, arm, t), position(chunk, arm, t - 1)))
            .sum(),
    }
}

/// Gripper variation of `arm` over a validated chunk (0 for an arm without a gripper).
pub fn gripper_variation(chunk: &ActionChunk, arm: &ArmChannels, measure: GripperMeasure) -> f64 {
    let Some(c) = arm.gripper else {
        return 0.0;
    };
    let g = |t: usize| chunk.at(t, c);
    match measure {
        GripperMeasure::Range => {
            let (lo, hi) = (0..chunk.steps)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
                    (lo.min(g(t)), hi.max(g(t)))
                });
            hi - lo
        }
        GripperMeasure::Net => (g(chunk.steps - 1) - g(0)).abs(),
        GripperMeasure::TotalVariation => (1..chunk.steps).map(|t| (g(t) - g(t - 1)).abs()).sum(),
    }
}

/// `M_b` and `G_b` for every arm of the layout over a validated chunk.
pub fn arm_motions(
    chunk: &ActionChunk,
    layout: &ActionLayout,
    displacement: DisplacementMeasure,
    gripper: GripperMeasure,
) -> Vec<ArmMotion> {
    layout
        .arms
        .iter()
        .map(|arm| ArmMotion {
            arm: arm.name.clone(),
            displacement: arm_displacement(chunk, arm, displacement),
            gripper_variation: gripper_variation(chunk, arm, gripper),
        })
        .collect()
}

/// The admissibility gate (§III-A): `g_t = 1` unless some arm has both `M_b > tau_a` and
/// `G_b > tau_g` (an active grasp or contact transition). Returns `g_t` and the names of
/// the arms that made the state inadmissible.
pub fn admissibility(motions: &[ArmMotion], tau_a: f64, tau_g: f64) -> (bool, Vec<String>) {
    let blocking: Vec<String> = motions
        .iter()
        .filter(|m| m.displacement > tau_a && m.gripper_variation > tau_g)
        .map(|m| m.arm.clone())
        .collect();
    (blocking.is_empty(), blocking)
}

/// `m_q`: the maximum arm displacement within a chunk (§III-C), max over arms.
pub fn max_arm_displacement(motions: &[ArmMotion]) -> f64 {
    motions.iter().map(|m| m.displacement).fold(0.0, f64::max)
}

/// A validated chunk with `origin` (one row of `chunk.channels` values, e.g. the last
/// measured robot state) in front: the path the arm takes from where it is through the
/// chunk's steps, so that a predicted chunk is measured from the measured pose rather than
/// from its own first step. Panics only if `origin` has the wrong length, which callers
/// exclude by validating it as a chunk of the same layout.
pub fn from_origin(origin: &[f32], chunk: &ActionChunk) -> ActionChunk {
    assert_eq!(
        origin.len(),
        chunk.channels,
        "origin row of the wrong width"
    );
    let mut data = Vec::with_capacity(origin.len() + chunk.data.len());
    data.extend_from_slice(origin);
    data.extend_from_slice(&chunk.data);
    ActionChunk::new(data, chunk.steps + 1, chunk.channels)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 16-channel chunk where the left arm moves along `xs` (x only) and its gripper
    /// follows `gs`; the right arm is still.
    fn chunk(xs: &[f32], gs: &[f32]) -> ActionChunk {
        let mut data = Vec::new();
        for (x, g) in xs.iter().zip(gs) {
            let mut row = [0.0f32; ROBOTWIN_CHANNELS];
            row[0] = *x;
            row[7] = *g;
            row[15] = 0.5;
            data.extend_from_slice(&row);
        }
        ActionChunk::new(data, xs.len(), ROBOTWIN_CHANNELS)
    }

    #[test]
    fn displacement_measures_hand_computed() {
        let layout = ActionLayout::robotwin();
        let left = &layout.arms[0];
        // Out and back: 0 -> 0.3 -> 0.1.
        let c = chunk(&[0.0, 0.3, 0.1], &[0.0, 0.0, 0.0]);
        let max = arm_displacement(&c, left, DisplacementMeasure::MaxExcursion);
        let net = arm_displacement(&c, left, DisplacementMeasure::Net);
        let path = arm_displacement(&c, left, DisplacementMeasure::PathLength);
        assert!((max - 0.3).abs() < 1e-6, "{max}");
        assert!((net - 0.1).abs() < 1e-6, "{net}");
        assert!((path - 0.5).abs() < 1e-6, "{path}");
        // 3-4-5 triangle in (x, y).
        let mut data = vec![0.0f32; 2 * ROBOTWIN_CHANNELS];
        data[ROBOTWIN_CHANNELS] = 0.3;
        data[ROBOTWIN_CHANNELS + 1] = 0.4;
        let c = ActionChunk::new(data, 2, ROBOTWIN_CHANNELS);
        let d = arm_displacement(&c, left, DisplacementMeasure::Net);
        assert!((d - 0.5).abs() < 1e-6, "{d}");
    }

    #[test]
    fn gripper_measures_hand_computed() {
        let layout = ActionLayout::robotwin();
        let left = &layout.arms[0];
        let c = chunk(&[0.0; 4], &[0.0, 0.8, 0.2, 0.5]);
        let range = gripper_variation(&c, left, GripperMeasure::Range);
        let net = gripper_variation(&c, left, GripperMeasure::Net);
        let tv = gripper_variation(&c, left, GripperMeasure::TotalVariation);
        assert!((range - 0.8).abs() < 1e-6);
        assert!((net - 0.5).abs() < 1e-6);
        assert!((tv - (0.8 + 0.6 + 0.3)).abs() < 1e-6);
        let no_gripper = ArmChannels {
            gripper: None,
            ..left.clone()
        };
        assert_eq!(
            gripper_variation(&c, &no_gripper, GripperMeasure::Range),
            0.0
        );
    }

    #[test]
    fn admissibility_needs_both_motion_and_gripper_on_one_arm() {
        let m = |d, g| ArmMotion {
            arm: "a".into(),
            displacement: d,
            gripper_variation: g,
        };
        let (tau_a, tau_g) = (1e-4, 0.002);
        assert!(admissibility(&[m(0.5, 0.0)], tau_a, tau_g).0);
        assert!(admissibility(&[m(0.0, 0.5)], tau_a, tau_g).0);
        // Boundary: strictly greater is needed.
        assert!(admissibility(&[m(tau_a, 0.5)], tau_a, tau_g).0);
        assert!(admissibility(&[m(0.5, tau_g)], tau_a, tau_g).0);
        let (g, arms) = admissibility(&[m(0.5, 0.0), m(0.01, 0.01)], tau_a, tau_g);
        assert!(!g);
        assert_eq!(arms, vec!["a".to_string()]);
        // Motion on one arm and gripper on the other is admissible.
        let split = [
            ArmMotion {
                arm: "left".into(),
                displacement: 0.5,
                gripper_variation: 0.0,
            },
            ArmMotion {
                arm: "right".into(),
                displacement: 0.0,
                gripper_variation: 0.5,
            },
        ];
        assert!(admissibility(&split, tau_a, tau_g).0);
        assert!((max_arm_displacement(&split) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn layout_validation() {
        assert!(ActionLayout::robotwin().validate("l").is_ok());
        let mut bad = ActionLayout::robotwin();
        bad.arms[1].gripper = Some(16);
        assert!(bad.validate("l").is_err());
        let mut dup = ActionLayout::robotwin();
        dup.arms[1].position = [0, 9, 10];
        assert!(dup.validate("l").is_err());
        let mut name = ActionLayout::robotwin();
        name.arms[1].name = "left".into();
        assert!(name.validate("l").unwrap_err().field.ends_with("name"));
        let none = ActionLayout {
            channels: 4,
            arms: vec![],
        };
        assert!(none.validate("l").is_err());
    }
}
