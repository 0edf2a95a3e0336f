//! The FaRe settings as fare's users write them, in one home: `[fare]` of the server's
//! file, a session's overrides (CreateSession's `fare`, the websocket's `fare` map, `fare
//! demo --fare KEY=VALUE`), every key flat (`fare.tau_g`). Serde, the one range check that
//! names the key ([`FareSettings::validate`]), the overrides and their application, and the
//! mapping onto the controller's structured [`FareConfig`] ([`FareSettings::config`]).

use serde::{Deserialize, Serialize};

use crate::config::{
    AfterRecoveryConfig, AnchorConfig, CounterPolicy, FareConfig, HypothesisSet, MotionConfig,
    ObservationConfig, PeakPolicy, PrefixProgressPolicy, ResetProgressPolicy, ScoreHorizon,
    ScoreTerms, TriggerConfig, VerificationConfig,
};
use crate::error::ConfigError;
use crate::motion::{ActionLayout, DisplacementMeasure, GripperMeasure};
use crate::types::{Revision, ViewSpec};

/// The three history-cache hypotheses of FaRe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HypothesisKind {
    /// Keep the full cache.
    Continue,
    /// Keep the history through the anchor.
    Prefix,
    /// Drop the history.
    Reset,
}

impl HypothesisKind {
    /// All three, in the paper's order.
    pub const ALL: [HypothesisKind; 3] = [Self::Continue, Self::Prefix, Self::Reset];

    /// Lower-case name, as used in config files and traces.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Continue => "continue",
            Self::Prefix => "prefix",
            Self::Reset => "reset",
        }
    }
}

impl From<Revision> for HypothesisKind {
    fn from(r: Revision) -> Self {
        match r {
            Revision::Continue => Self::Continue,
            Revision::Prefix { .. } => Self::Prefix,
            Revision::Reset => Self::Reset,
        }
    }
}

impl std::fmt::Display for HypothesisKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// FaRe ablation switches and thresholds, every field optional: a session's overrides on
/// top of the server's settings. The server's own settings have every field set; each field
/// here replaces the [`FareSettings`] field of the same name, whose doc says what it does.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FareOverrides {
    /// Overrides [`FareSettings::trigger`].
    pub trigger: Option<bool>,
    /// Overrides [`FareSettings::prefix`].
    pub prefix: Option<bool>,
    /// Overrides [`FareSettings::verification`].
    pub verification: Option<bool>,
    /// Overrides [`FareSettings::hypotheses`].
    pub hypotheses: Option<Vec<HypothesisKind>>,
    /// Overrides [`FareSettings::score_progress`].
    pub score_progress: Option<bool>,
    /// Overrides [`FareSettings::score_visual`].
    pub score_visual: Option<bool>,
    /// Overrides [`FareSettings::score_motion`].
    pub score_motion: Option<bool>,
    /// Overrides [`FareSettings::epsilon_p`].
    pub epsilon_p: Option<f32>,
    /// Overrides [`FareSettings::n_s`].
    pub n_s: Option<u32>,
    /// Overrides [`FareSettings::n_k`].
    pub n_k: Option<u32>,
    /// Overrides [`FareSettings::tau_a`].
    pub tau_a: Option<f32>,
    /// Overrides [`FareSettings::tau_g`].
    pub tau_g: Option<f32>,
    /// Overrides [`FareSettings::r_min`].
    pub r_min: Option<u32>,
    /// Overrides [`FareSettings::tau_v`].
    pub tau_v: Option<f32>,
    /// Overrides [`FareSettings::lambda_c`].
    pub lambda_c: Option<f32>,
    /// Overrides [`FareSettings::lambda_m`].
    pub lambda_m: Option<f32>,
    /// Overrides [`FareSettings::tau_m`].
    pub tau_m: Option<f32>,
    /// Overrides [`FareSettings::max_interventions`].
    pub max_interventions: Option<u32>,
    /// Overrides [`FareSettings::cooldown_steps`].
    pub cooldown_steps: Option<u32>,
    /// Overrides [`FareSettings::budget_without_trigger`].
    pub budget_without_trigger: Option<bool>,
    /// Overrides [`FareSettings::counter_policy`].
    pub counter_policy: Option<CounterPolicy>,
    /// Overrides [`FareSettings::peak_policy`].
    pub peak_policy: Option<PeakPolicy>,
    /// Overrides [`FareSettings::prefix_progress`].
    pub prefix_progress: Option<PrefixProgressPolicy>,
    /// Overrides [`FareSettings::reset_progress`].
    pub reset_progress: Option<ResetProgressPolicy>,
    /// Overrides [`FareSettings::displacement`].
    pub displacement: Option<DisplacementMeasure>,
    /// Overrides [`FareSettings::gripper`].
    pub gripper: Option<GripperMeasure>,
    /// Overrides [`FareSettings::reference_observations`].
    pub reference_observations: Option<u32>,
    /// Overrides [`FareSettings::history_capacity`].
    pub history_capacity: Option<u32>,
    /// Overrides [`FareSettings::view_downscale`].
    pub view_downscale: Option<u32>,
}

/// Whether the hypotheses of one step draw the same noise (`fare.hypothesis_noise`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HypothesisNoise {
    /// One noise per (session seed, chunk index): common random numbers across hypotheses.
    /// It is the noise Continue always draws, so a step without recovery is unchanged.
    #[default]
    Shared,
    /// Noise keyed by the hypothesis as well.
    PerHypothesis,
}

/// `[fare]`: the FaRe settings with every field set (paper defaults in the embedded config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FareSettings {
    /// Master switch: false serves the frozen model alone (the controller is not run: every
    /// step commits Continue and its record says `disabled`).
    pub enabled: bool,
    /// The stagnation trigger (§III-A). False is Table III's "w/o trigger": recovery is
    /// considered at every decision step.
    pub trigger: bool,
    /// Whether the Prefix hypothesis may be generated (false: Table III's "w/o prefix").
    pub prefix: bool,
    /// Whether hypotheses are scored by J and the best committed (false: Table III's "w/o
    /// verification", which commits Prefix when an anchor exists, else Reset, without
    /// generating or scoring anything).
    pub verification: bool,
    /// The hypotheses generated at a recovery (Table IV): must contain Continue, without
    /// duplicates.
    pub hypotheses: Vec<HypothesisKind>,
    /// Whether J includes the imagined progress p^ (Table V's "P").
    pub score_progress: bool,
    /// Whether J includes the visual term -lambda_c e (Table V's "V").
    pub score_visual: bool,
    /// Whether J includes the motion term -lambda_m [tau_m - m]_+ / tau_m (Table V's "M").
    pub score_motion: bool,
    /// epsilon_p (0.03): a chunk whose progress p_t is at most this is a stalled one; it
    /// also bounds beta_t, the last chunk that made progress (§III-A, §III-B).
    pub epsilon_p: f32,
    /// N_s (2): consecutive stalled chunks (s_t) that fire the trigger.
    pub n_s: u32,
    /// N_k (3): consecutive chunks without a new peak P* (k_t) that fire the trigger.
    pub n_k: u32,
    /// tau_a (1e-4, robot units): an arm moved more than this over the executed chunk (or
    /// the measured state) counts as moving for the admissibility gate.
    pub tau_a: f32,
    /// tau_g (0.002): a gripper that varied more than this while its arm moved defers the
    /// trigger (an active grasp or contact, g_t = 0).
    pub tau_g: f32,
    /// Recoveries allowed per episode (5); a stall after that commits Continue and records
    /// the budget as the reason.
    pub max_interventions: u32,
    /// r_min (2): an anchor is at least this many retained chunks before the current one.
    pub r_min: u32,
    /// tau_v (0.06): an anchor candidate qualifies when its observation is within this
    /// pixel MSE d_i of the reference o-bar_t (Eq. 4).
    pub tau_v: f32,
    /// lambda_c (2.0): weight of the visual discrepancy e_q in the score J_q (Eq. 6).
    pub lambda_c: f32,
    /// lambda_m (0.10): weight of the motion shortfall penalty in J_q (Eq. 6).
    pub lambda_m: f32,
    /// tau_m (0.01, robot units): a hypothesis whose largest arm displacement m_q is below
    /// this is penalised as (nearly) static.
    pub tau_m: f32,
    /// Decision steps blocked after each recovery (the paper has none: 0).
    pub cooldown_steps: u32,
    /// Whether the intervention budget binds when the trigger is off.
    pub budget_without_trigger: bool,
    /// s_t and k_t after a recovery step.
    pub counter_policy: CounterPolicy,
    /// P* after a recovery step.
    pub peak_policy: PeakPolicy,
    /// P_t after a committed Prefix.
    pub prefix_progress: PrefixProgressPolicy,
    /// P_t after a committed Reset.
    pub reset_progress: ResetProgressPolicy,
    /// How M and m measure end-effector displacement.
    pub displacement: DisplacementMeasure,
    /// How G measures gripper variation.
    pub gripper: GripperMeasure,
    /// Real observations the anchor search's reference o-bar_t averages.
    pub reference_observations: u32,
    /// History chunks the controller keeps as anchor candidates.
    pub history_capacity: u32,
    /// The controller's pixel MSEs are taken at each camera's size divided by this.
    pub view_downscale: u32,
    /// The frames and action steps a hypothesis is scored over (server-wide).
    pub score_horizon: ScoreHorizon,
    /// Whether the hypotheses of a step share their noise (server-wide).
    pub hypothesis_noise: HypothesisNoise,
}

impl FareSettings {
    /// These settings with a session's overrides (already validated) applied.
    pub fn with_overrides(&self, o: &FareOverrides, enabled: Option<bool>) -> FareSettings {
        FareSettings {
            enabled: enabled.unwrap_or(self.enabled),
            trigger: o.trigger.unwrap_or(self.trigger),
            prefix: o.prefix.unwrap_or(self.prefix),
            verification: o.verification.unwrap_or(self.verification),
            hypotheses: o
                .hypotheses
                .clone()
                .unwrap_or_else(|| self.hypotheses.clone()),
            score_progress: o.score_progress.unwrap_or(self.score_progress),
            score_visual: o.score_visual.unwrap_or(self.score_visual),
            score_motion: o.score_motion.unwrap_or(self.score_motion),
            epsilon_p: o.epsilon_p.unwrap_or(self.epsilon_p),
            n_s: o.n_s.unwrap_or(self.n_s),
            n_k: o.n_k.unwrap_or(self.n_k),
            tau_a: o.tau_a.unwrap_or(self.tau_a),
            tau_g: o.tau_g.unwrap_or(self.tau_g),
            max_interventions: o.max_interventions.unwrap_or(self.max_interventions),
            r_min: o.r_min.unwrap_or(self.r_min),
            tau_v: o.tau_v.unwrap_or(self.tau_v),
            lambda_c: o.lambda_c.unwrap_or(self.lambda_c),
            lambda_m: o.lambda_m.unwrap_or(self.lambda_m),
            tau_m: o.tau_m.unwrap_or(self.tau_m),
            cooldown_steps: o.cooldown_steps.unwrap_or(self.cooldown_steps),
            budget_without_trigger: o
                .budget_without_trigger
                .unwrap_or(self.budget_without_trigger),
            counter_policy: o.counter_policy.unwrap_or(self.counter_policy),
            peak_policy: o.peak_policy.unwrap_or(self.peak_policy),
            prefix_progress: o.prefix_progress.unwrap_or(self.prefix_progress),
            reset_progress: o.reset_progress.unwrap_or(self.reset_progress),
            displacement: o.displacement.unwrap_or(self.displacement),
            gripper: o.gripper.unwrap_or(self.gripper),
            reference_observations: o
                .reference_observations
                .unwrap_or(self.reference_observations),
            history_capacity: o.history_capacity.unwrap_or(self.history_capacity),
            view_downscale: o.view_downscale.unwrap_or(self.view_downscale),
            score_horizon: self.score_horizon,
            hypothesis_noise: self.hypothesis_noise,
        }
    }

    /// All fields as overrides (every one set), the shape the wire message uses.
    pub fn as_overrides(&self) -> FareOverrides {
        FareOverrides {
            trigger: Some(self.trigger),
            prefix: Some(self.prefix),
            verification: Some(self.verification),
            hypotheses: Some(self.hypotheses.clone()),
            score_progress: Some(self.score_progress),
            score_visual: Some(self.score_visual),
            score_motion: Some(self.score_motion),
            epsilon_p: Some(self.epsilon_p),
            n_s: Some(self.n_s),
            n_k: Some(self.n_k),
            tau_a: Some(self.tau_a),
            tau_g: Some(self.tau_g),
            r_min: Some(self.r_min),
            tau_v: Some(self.tau_v),
            lambda_c: Some(self.lambda_c),
            lambda_m: Some(self.lambda_m),
            tau_m: Some(self.tau_m),
            max_interventions: Some(self.max_interventions),
            cooldown_steps: Some(self.cooldown_steps),
            budget_without_trigger: Some(self.budget_without_trigger),
            counter_policy: Some(self.counter_policy),
            peak_policy: Some(self.peak_policy),
            prefix_progress: Some(self.prefix_progress),
            reset_progress: Some(self.reset_progress),
            displacement: Some(self.displacement),
            gripper: Some(self.gripper),
            reference_observations: Some(self.reference_observations),
            history_capacity: Some(self.history_capacity),
            view_downscale: Some(self.view_downscale),
        }
    }
}

impl FareSettings {
    /// The controller's structured config for these settings, the session's action layout
    /// and its views at the working resolution.
    pub fn config(&self, layout: ActionLayout, views: Vec<ViewSpec>) -> FareConfig {
        let s = self;
        let has = |h| s.hypotheses.contains(&h);
        FareConfig {
            trigger: TriggerConfig {
                enabled: s.trigger,
                epsilon_p: f64::from(s.epsilon_p),
                n_s: s.n_s,
                n_k: s.n_k,
                tau_a: f64::from(s.tau_a),
                tau_g: f64::from(s.tau_g),
                max_interventions: s.max_interventions,
                budget_without_trigger: s.budget_without_trigger,
                cooldown_steps: s.cooldown_steps,
            },
            anchor: AnchorConfig {
                r_min: s.r_min as usize,
                tau_v: f64::from(s.tau_v),
                reference_observations: s.reference_observations as usize,
            },
            verification: VerificationConfig {
                enabled: s.verification,
                hypotheses: HypothesisSet {
                    continue_: has(HypothesisKind::Continue),
                    prefix: s.prefix && has(HypothesisKind::Prefix),
                    reset: has(HypothesisKind::Reset),
                },
                terms: ScoreTerms {
                    progress: s.score_progress,
                    visual: s.score_visual,
                    motion: s.score_motion,
                },
                lambda_c: f64::from(s.lambda_c),
                lambda_m: f64::from(s.lambda_m),
                tau_m: f64::from(s.tau_m),
            },
            after_recovery: AfterRecoveryConfig {
                counters: s.counter_policy,
                peak: s.peak_policy,
                prefix_progress: s.prefix_progress,
                reset_progress: s.reset_progress,
            },
            motion: MotionConfig {
                layout,
                displacement: s.displacement,
                gripper: s.gripper,
                // Pinned chunks are shorter: their pinned steps are not actions.
                action_steps: None,
            },
            observation: ObservationConfig {
                views,
                history_capacity: s.history_capacity as usize,
            },
        }
    }
}

/// Upper bound of `fare.history_capacity`: each history chunk holds one working-resolution
/// observation in the controller and one replay record in the model's cache, per session.
pub const MAX_HISTORY_CAPACITY: u32 = 256;
/// Upper bound of `fare.reference_observations` (observations the controller keeps).
pub const MAX_REFERENCE_OBSERVATIONS: u32 = 64;
/// Upper bound of the step counts `fare.n_s`, `fare.n_k` and `fare.r_min`.
pub const MAX_FARE_STEPS: u32 = 1024;
/// Upper bound of `fare.view_downscale`.
pub const MAX_VIEW_DOWNSCALE: u32 = 64;

impl FareSettings {
    /// Checks every setting's range; the error names `<prefix>.<key>`. The one check of the
    /// FaRe settings: `[fare]` of the server's file, and a session's settings after its
    /// overrides (CreateSession's `fare`, the websocket's `fare`, `--fare KEY=VALUE`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let key = |k: &str| format!("{prefix}.{k}");
        let f = self;
        if !f.hypotheses.contains(&HypothesisKind::Continue) {
            return Err(ConfigError::new(
                key("hypotheses"),
                "must contain \"continue\"",
            ));
        }
        for (i, h) in f.hypotheses.iter().enumerate() {
            if f.hypotheses[..i].contains(h) {
                return Err(ConfigError::new(
                    key("hypotheses"),
                    format!("duplicate {h:?}"),
                ));
            }
        }
        for (k, v) in [("epsilon_p", f.epsilon_p), ("tau_v", f.tau_v)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(ConfigError::new(
                    key(k),
                    format!("must be in [0, 1], got {v}"),
                ));
            }
        }
        for (k, v) in [
            ("tau_a", f.tau_a),
            ("tau_g", f.tau_g),
            ("lambda_c", f.lambda_c),
            ("lambda_m", f.lambda_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ConfigError::new(
                    key(k),
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if !(f.tau_m.is_finite() && f.tau_m > 0.0) {
            return Err(ConfigError::new(
                key("tau_m"),
                format!("must be finite and > 0, got {}", f.tau_m),
            ));
        }
        for (k, v, max) in [
            ("n_s", f.n_s, MAX_FARE_STEPS),
            ("n_k", f.n_k, MAX_FARE_STEPS),
            ("r_min", f.r_min, MAX_FARE_STEPS),
            (
                "reference_observations",
                f.reference_observations,
                MAX_REFERENCE_OBSERVATIONS,
            ),
            ("history_capacity", f.history_capacity, MAX_HISTORY_CAPACITY),
            ("view_downscale", f.view_downscale, MAX_VIEW_DOWNSCALE),
        ] {
            if !(1..=max).contains(&v) {
                return Err(ConfigError::new(
                    key(k),
                    format!("must be in [1, {max}], got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// `fare.view_downscale` of the paper's setting: the controller's MSEs at a quarter of each
/// camera's size (see the [`crate::config`] module docs, "Working resolution").
pub const VIEW_DOWNSCALE: u32 = 4;

impl Default for FareSettings {
    /// The paper's setting (§IV-B), as `config/default.toml` writes it.
    fn default() -> Self {
        use crate::config as c;
        Self {
            enabled: true,
            trigger: true,
            prefix: true,
            verification: true,
            hypotheses: HypothesisKind::ALL.to_vec(),
            score_progress: true,
            score_visual: true,
            score_motion: true,
            epsilon_p: c::EPSILON_P as f32,
            n_s: c::N_S,
            n_k: c::N_K,
            tau_a: c::TAU_A as f32,
            tau_g: c::TAU_G as f32,
            max_interventions: c::MAX_INTERVENTIONS,
            r_min: c::R_MIN as u32,
            tau_v: c::TAU_V as f32,
            lambda_c: c::LAMBDA_C as f32,
            lambda_m: c::LAMBDA_M as f32,
            tau_m: c::TAU_M as f32,
            cooldown_steps: 0,
            budget_without_trigger: false,
            counter_policy: CounterPolicy::default(),
            peak_policy: PeakPolicy::default(),
            prefix_progress: PrefixProgressPolicy::default(),
            reset_progress: ResetProgressPolicy::default(),
            displacement: DisplacementMeasure::default(),
            gripper: GripperMeasure::default(),
            reference_observations: c::REFERENCE_OBSERVATIONS as u32,
            history_capacity: c::HISTORY_CAPACITY as u32,
            view_downscale: VIEW_DOWNSCALE,
            score_horizon: ScoreHorizon::default(),
            hypothesis_noise: HypothesisNoise::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_map_onto_the_controllers_defaults() {
        let s = FareSettings::default();
        s.validate("fare").unwrap();
        let layout = ActionLayout::default();
        let views = FareConfig::default().observation.views;
        let mut want = FareConfig::default();
        want.motion.layout = layout.clone();
        // The settings are f32 (the wire's float): compare the thresholds at that precision.
        let through_f32 = |c: &mut FareConfig| {
            for x in [
                &mut c.trigger.epsilon_p,
                &mut c.trigger.tau_a,
                &mut c.trigger.tau_g,
                &mut c.anchor.tau_v,
                &mut c.verification.lambda_c,
                &mut c.verification.lambda_m,
                &mut c.verification.tau_m,
            ] {
                *x = f64::from(*x as f32);
            }
        };
        let mut got = s.config(layout, views);
        through_f32(&mut got);
        through_f32(&mut want);
        assert_eq!(got, want);
    }

    #[test]
    fn validate_names_the_key_under_its_prefix() {
        type Spoil = fn(&mut FareSettings);
        let cases: [(&str, Spoil); 10] = [
            ("fare.hypotheses", |s| {
                s.hypotheses = vec![HypothesisKind::Prefix]
            }),
            ("fare.hypotheses", |s| {
                s.hypotheses = vec![HypothesisKind::Continue, HypothesisKind::Continue]
            }),
            ("fare.epsilon_p", |s| s.epsilon_p = -0.1),
            ("fare.tau_v", |s| s.tau_v = 1.5),
            ("fare.tau_g", |s| s.tau_g = f32::NAN),
            ("fare.tau_m", |s| s.tau_m = 0.0),
            ("fare.n_k", |s| s.n_k = 0),
            ("fare.r_min", |s| s.r_min = MAX_FARE_STEPS + 1),
            ("fare.history_capacity", |s| s.history_capacity = u32::MAX),
            ("fare.view_downscale", |s| s.view_downscale = 0),
        ];
        for (key, spoil) in cases {
            let mut s = FareSettings::default();
            spoil(&mut s);
            let e = s.validate("fare").unwrap_err();
            assert_eq!(e.field, key, "{e:?}");
        }
        let s = FareSettings {
            n_s: 0,
            ..FareSettings::default()
        };
        assert_eq!(
            s.validate("session.fare").unwrap_err().field,
            "session.fare.n_s"
        );
    }

    #[test]
    fn overrides_apply_field_by_field_and_round_trip() {
        let base = FareSettings::default();
        let o = FareOverrides {
            tau_g: Some(0.05),
            hypotheses: Some(vec![HypothesisKind::Continue, HypothesisKind::Reset]),
            ..FareOverrides::default()
        };
        let s = base.with_overrides(&o, Some(false));
        assert_eq!((s.tau_g, s.enabled), (0.05, false));
        assert_eq!(s.hypotheses.len(), 2);
        assert_eq!(s.n_s, base.n_s);
        // Every field as an override gives the settings back.
        assert_eq!(base.with_overrides(&base.as_overrides(), None), base);
        // No Prefix in the set: the controller generates none.
        let views = FareConfig::default().observation.views;
        assert!(
            !s.config(ActionLayout::default(), views)
                .verification
                .hypotheses
                .prefix
        );
    }
}
