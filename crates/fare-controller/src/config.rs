//! The controller's configuration with the paper's defaults (§IV-B), the choices the
//! paper leaves open as named values, and every ablation of Tables III-V as a switch.
//!
//! All structs deserialize with `#[serde(default)]`, so a TOML/JSON override only needs
//! the fields it changes; unknown fields are rejected so a typo cannot silently fall back
//! to a default.
//!
//! # Choices the paper leaves open, and why the defaults are what they are
//!
//! - **What counts as an intervention** ([`TriggerConfig::max_interventions`]): every
//!   decision step at which recovery runs (`r_t = 1`), whichever hypothesis wins. §IV-D
//!   bounds the *verification* cost by "at most five such interventions per episode",
//!   so the budget counts verification rounds, not only Prefix/Reset commits.
//! - **Budget without the trigger** ([`TriggerConfig::budget_without_trigger`], default
//!   `false`): Table III (i) "generates and verifies recovery hypotheses at every decision
//!   step"; a budget of 5 would turn that into "at the first five steps", which is not
//!   what the row describes.
//! - **Admissibility without the trigger**: the trigger of §III-A is stagnation *and*
//!   admissibility (`r_t = z_t g_t`); removing it removes both, so `g_t` is recorded but
//!   does not gate. A cool-down does not gate either (it belongs to the trigger).
//! - **Missing progress** (`p = None`): the step carries no evidence, so `P`, `P*`, `s`
//!   and `k` are held, `z_t = 0`, and the record says `no_valid_progress`.
//! - **Counters after a recovery** ([`AfterRecoveryConfig::counters`], default
//!   [`CounterPolicy::Keep`]): §III-A defines `s_t` as "the number of consecutive steps
//!   ending at `t` for which `p_i <= epsilon_p`" and `k_t` likewise, so both are functions
//!   of the progress history alone and a recovery does not touch them. In a persistent
//!   stall the trigger then fires at every step once `N_s` is reached (steps 2, 3, 4, 5, 6
//!   with `N_s = 2`) until the budget of five is spent: the paper's reading, where each
//!   further intervention is another chance to recover and the budget bounds the cost.
//!   [`CounterPolicy::Reset`] (`s = k = 0` after every recovery step, even when Continue
//!   wins) is the alternative: persistence must build up again before the next
//!   intervention, so a stall fires every `N_s` steps (2, 4, 6, 8, 10) and the budget lasts
//!   longer.
//! - **The peak after a recovery** ([`AfterRecoveryConfig::peak`], default
//!   [`PeakPolicy::Keep`]): §III-A defines `P*_t = max_{j <= t} P_j`, the episode's running
//!   peak; a recovery does not change it. [`PeakPolicy::ResetToCurrent`] (`P* := P`) is the
//!   alternative: after a recovery `k` then asks "does the new plan improve on where the
//!   robot is now?", instead of re-triggering after `N_k` steps unless the robot regains
//!   the whole peak the failure lost.
//! - **`P` after a Prefix** ([`AfterRecoveryConfig::prefix_progress`], default
//!   [`PrefixProgressPolicy::Keep`]) and **after a Reset**
//!   ([`AfterRecoveryConfig::reset_progress`], default [`ResetProgressPolicy::Keep`]): a
//!   cache revision does not move the robot; `P` integrates the progress model's view of
//!   the *real* transitions, which are unchanged, so it is kept (Eq. 3 as written). Rolling
//!   back to the anchor's `P` or zeroing on Reset are available as switches.
//! - **Cool-down** ([`TriggerConfig::cooldown_steps`], default 0): the paper has none. A
//!   positive value blocks that many further decision steps after a recovery.
//! - **Indices of the anchor search**: the paper writes `beta_t = max{i < t : p_i >
//!   epsilon_p}` and "at least `r_min` action chunks away from the current step" in episode
//!   steps, for a history that was never revised. Here they are cache positions (chunks
//!   since the episode start or the last committed Reset): after a committed Prefix with
//!   anchor `i*` the discarded suffix is gone from the cache and cannot be an anchor, the
//!   new chunk is position `i* + 1`, and "`r_min` chunks back" counts retained chunks, so it
//!   always leaves at least one chunk of history to drop.
//! - **Motion from proprioception, else from commanded actions**: the paper measures
//!   `M_{t,b}`, `G_{t,b}` "from the recent proprioceptive dynamics of the arm and gripper"
//!   and `m_q` over "the predicted action chunk". The controller measures both on chunks in
//!   the action layout: the gate on the measured robot state over `a_{t-1}` when the step
//!   input carries it ([`crate::StepInput::robot_state`]), else on the executed chunk the
//!   client reports (what the robot was commanded and ran after its own limits); `m_q` on
//!   the predicted chunk, measured from the last measured pose when there is one (so a chunk
//!   that starts away from the arm counts that jump), else from its own first step.
//! - **`ō_t`** uses the latest real observations whatever the cache holds (they are the
//!   physical state); [`AnchorConfig::reference_observations`] = 2 as in §IV-B.
//! - **Working resolution** ([`ObservationConfig::views`]): the paper does not say at
//!   which resolution the MSEs are taken. Default: a quarter of the RoboTwin camera
//!   sizes (cam_high 80x64, wrists 40x32, WxH), area-averaged; MSEs of area-averaged
//!   images change little for the low-frequency differences that `tau_v` and `e_q` are
//!   meant to catch, and 64 chunks of history then take 5.9 MB per session.
//! - **Uniform score terms**: a term that cannot be computed for one hypothesis (its
//!   `p̂` or first frame is missing) is dropped for all hypotheses of the step, so the
//!   scores stay comparable; the record marks it `unavailable`.
//! - **Ties** go to the hypothesis that revises less: Continue, then Prefix, then Reset.

use crate::error::ConfigError;
use crate::motion::{ActionLayout, DisplacementMeasure, GripperMeasure};
use crate::types::ViewSpec;
use serde::{Deserialize, Serialize};

/// §IV-B: `epsilon_p`, the progress margin of `s_t`, `k_t` and `beta_t`.
pub const EPSILON_P: f64 = 0.03;
/// §IV-B: `N_s`, the stalled chunks in a row (`s_t`) that fire the trigger.
pub const N_S: u32 = 2;
/// §IV-B: `N_k`, the chunks in a row without a new peak `P*` (`k_t`) that fire the trigger.
pub const N_K: u32 = 3;
/// §IV-B: `tau_a`, arm-motion threshold of the admissibility gate.
pub const TAU_A: f64 = 1e-4;
/// §IV-B: `tau_g`, gripper-variation threshold of the admissibility gate.
pub const TAU_G: f64 = 0.002;
/// §IV-D ("Inference Latency"): at most five interventions per episode.
pub const MAX_INTERVENTIONS: u32 = 5;
/// §IV-B: `r_min`, chunks between the current step and the latest admissible anchor.
pub const R_MIN: usize = 2;
/// §IV-B: `tau_v`, the largest admissible visual discrepancy `d_i`.
pub const TAU_V: f64 = 0.06;
/// §IV-B: `ō_t` averages the two most recent real observations.
pub const REFERENCE_OBSERVATIONS: usize = 2;
/// §IV-B: `lambda_c`, weight of the visual-continuity term.
pub const LAMBDA_C: f64 = 2.0;
/// §IV-B: `lambda_m`, weight of the motion-validity term.
pub const LAMBDA_M: f64 = 0.10;
/// §IV-B: `tau_m`, the minimum effective motion.
pub const TAU_M: f64 = 0.01;
/// Default bound on stored history chunks (each holds one working-resolution observation).
pub const HISTORY_CAPACITY: usize = 64;

/// The whole controller configuration. `FareConfig::default()` is the paper's setting.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FareConfig {
    /// When to recover (§III-A).
    pub trigger: TriggerConfig,
    /// Where to revise the history (§III-B).
    pub anchor: AnchorConfig,
    /// Which hypothesis to commit (§III-C).
    pub verification: VerificationConfig,
    /// State updates after a recovery (left open by the paper).
    pub after_recovery: AfterRecoveryConfig,
    /// The action layout and motion measures.
    pub motion: MotionConfig,
    /// The working resolution of the views and the history bound.
    pub observation: ObservationConfig,
}

/// Trigger parameters (§III-A, defaults §IV-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TriggerConfig {
    /// `false` = Table III (i) "w/o Recovery Trigger": recover at every decision step.
    pub enabled: bool,
    /// `epsilon_p` (0.03).
    pub epsilon_p: f64,
    /// `N_s` (2).
    pub n_s: u32,
    /// `N_k` (3).
    pub n_k: u32,
    /// `tau_a` (1e-4), robot units of the position channels.
    pub tau_a: f64,
    /// `tau_g` (0.002), robot units of the gripper channel.
    pub tau_g: f64,
    /// Interventions per episode (5). See the module docs for what counts.
    pub max_interventions: u32,
    /// Whether the budget also binds when the trigger is disabled (default `false`).
    pub budget_without_trigger: bool,
    /// Decision steps blocked after each recovery (default 0 = none, as in the paper).
    pub cooldown_steps: u32,
}

impl Default for TriggerConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            epsilon_p: EPSILON_P,
            n_s: N_S,
            n_k: N_K,
            tau_a: TAU_A,
            tau_g: TAU_G,
            max_interventions: MAX_INTERVENTIONS,
            budget_without_trigger: false,
            cooldown_steps: 0,
        }
    }
}

/// Anchor retrieval parameters (§III-B, defaults §IV-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnchorConfig {
    /// `r_min` (2): candidates must satisfy `current - i >= r_min` (cache positions).
    pub r_min: usize,
    /// `tau_v` (0.06): candidates with `d_i > tau_v` are dropped.
    pub tau_v: f64,
    /// How many of the latest real observations `ō_t` averages (2).
    pub reference_observations: usize,
}

impl Default for AnchorConfig {
    fn default() -> Self {
        Self {
            r_min: R_MIN,
            tau_v: TAU_V,
            reference_observations: REFERENCE_OBSERVATIONS,
        }
    }
}

/// Which cache hypotheses are generated (Table IV; Table III (ii) is `{C, R}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HypothesisSet {
    /// Continue (full cache).
    #[serde(rename = "continue")]
    pub continue_: bool,
    /// Prefix (needs an anchor).
    pub prefix: bool,
    /// Reset (empty cache).
    pub reset: bool,
}

impl Default for HypothesisSet {
    fn default() -> Self {
        Self {
            continue_: true,
            prefix: true,
            reset: true,
        }
    }
}

/// Which terms of Eq. 6 are used (Table V).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreTerms {
    /// `p̂_q`, predicted progress.
    pub progress: bool,
    /// `-lambda_c e_q`, visual continuity.
    pub visual: bool,
    /// `-lambda_m [tau_m - m_q]_+ / tau_m`, motion validity.
    pub motion: bool,
}

impl Default for ScoreTerms {
    fn default() -> Self {
        Self {
            progress: true,
            visual: true,
            motion: true,
        }
    }
}

/// Verification parameters (§III-C, defaults §IV-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerificationConfig {
    /// `false` = Table III (iii) "w/o Hypothesis Verification": commit Prefix when an
    /// anchor exists, else Reset, without generating anything (among the enabled
    /// hypotheses: with Prefix disabled it is always Reset; with Reset disabled too,
    /// Continue).
    pub enabled: bool,
    /// The hypothesis subset (Table IV).
    pub hypotheses: HypothesisSet,
    /// The score-term subset (Table V).
    pub terms: ScoreTerms,
    /// `lambda_c` (2.0).
    pub lambda_c: f64,
    /// `lambda_m` (0.10).
    pub lambda_m: f64,
    /// `tau_m` (0.01), robot units of the position channels.
    pub tau_m: f64,
}

impl Default for VerificationConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            hypotheses: HypothesisSet::default(),
            terms: ScoreTerms::default(),
            lambda_c: LAMBDA_C,
            lambda_m: LAMBDA_M,
            tau_m: TAU_M,
        }
    }
}

/// Over which frames and action steps the hypotheses of a step are scored (`fare.score_horizon`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoreHorizon {
    /// The horizon every hypothesis has (paper §III-C: they differ only in their history):
    /// p^_q judges the frame at the end of the frames all of them generate, m_q the action
    /// steps all of them send. A pinned hypothesis (Prefix, Reset) spends latent frame 0 on
    /// o_t, so with F latent frames per chunk that is F-1 latent frames of Continue's F.
    #[default]
    Common,
    /// Each hypothesis' own last frame and all of its steps.
    Full,
}

/// What happens to `s` and `k` after a recovery step (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CounterPolicy {
    /// `s = k = 0`: persistence must build up again before the next intervention.
    Reset,
    /// Keep counting: `s_t`, `k_t` are functions of the progress history (§III-A; default).
    #[default]
    Keep,
}

/// What happens to `P*` after a recovery step (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PeakPolicy {
    /// `P* = P` (after the progress policy below).
    ResetToCurrent,
    /// `P*_t = max_{j <= t} P_j`, the episode's peak (§III-A; default).
    #[default]
    Keep,
}

/// What happens to `P` when a Prefix is committed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixProgressPolicy {
    /// Keep `P` (default).
    #[default]
    Keep,
    /// `P` = the value it had right after the anchor chunk's transition.
    RollBackToAnchor,
}

/// What happens to `P` when a Reset is committed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResetProgressPolicy {
    /// Keep `P` (default).
    #[default]
    Keep,
    /// `P = 0`, as at the episode start.
    Zero,
}

/// State updates after a recovery (see the module docs for the reasoning).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AfterRecoveryConfig {
    /// `s`, `k` after any recovery step.
    pub counters: CounterPolicy,
    /// `P*` after any recovery step.
    pub peak: PeakPolicy,
    /// `P` after a committed Prefix.
    pub prefix_progress: PrefixProgressPolicy,
    /// `P` after a committed Reset.
    pub reset_progress: ResetProgressPolicy,
}

/// Action layout and motion measures.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    /// Arm layout of the action vector (default: RoboTwin 16 channels).
    pub layout: ActionLayout,
    /// How `M_b` and `m_q` measure displacement.
    pub displacement: DisplacementMeasure,
    /// How `G_b` measures gripper variation.
    pub gripper: GripperMeasure,
    /// Fixed chunk length `T` to enforce, if any (RoboTwin LingBot-VA: 32). `None`
    /// accepts any `T >= 1`.
    pub action_steps: Option<usize>,
}

/// Working resolution of the views and the history bound.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObservationConfig {
    /// One entry per camera, in the order the server sends views.
    pub views: Vec<ViewSpec>,
    /// Most history chunks kept (each stores one observation). Older chunks are
    /// forgotten: they cannot become anchors.
    pub history_capacity: usize,
}

/// RGB.
const RGB: usize = 3;

impl Default for ObservationConfig {
    fn default() -> Self {
        let spec = |name: &str, width, height| ViewSpec {
            name: name.into(),
            width,
            height,
            channels: RGB,
        };
        Self {
            // RoboTwin cameras (HxW) cam_high 256x320, wrists 128x160, at a quarter size.
            views: vec![
                spec("cam_high", 80, 64),
                spec("cam_left_wrist", 40, 32),
                spec("cam_right_wrist", 40, 32),
            ],
            history_capacity: HISTORY_CAPACITY,
        }
    }
}

/// One row of the paper's ablation tables, as a config transformation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ablation {
    /// The full method.
    Full,
    /// Table III (i): no trigger, recover at every decision step.
    NoTrigger,
    /// Table III (ii): no Prefix hypothesis (Continue and Reset only).
    NoPrefix,
    /// Table III (iii): no verification (Prefix if an anchor exists, else Reset).
    NoVerification,
    /// Table IV: `{Continue}`.
    HypothesesC,
    /// Table IV: `{Continue, Prefix}`.
    HypothesesCP,
    /// Table IV: `{Continue, Reset}`.
    HypothesesCR,
    /// Table IV: `{Continue, Prefix, Reset}` (= full).
    HypothesesCPR,
    /// Table V: progress only.
    TermsP,
    /// Table V: progress + visual.
    TermsPV,
    /// Table V: progress + motion.
    TermsPM,
    /// Table V: all three terms (= full).
    TermsPVM,
}

impl Ablation {
    /// Every row of Tables III-V.
    pub const ALL: [Ablation; 12] = [
        Ablation::Full,
        Ablation::NoTrigger,
        Ablation::NoPrefix,
        Ablation::NoVerification,
        Ablation::HypothesesC,
        Ablation::HypothesesCP,
        Ablation::HypothesesCR,
        Ablation::HypothesesCPR,
        Ablation::TermsP,
        Ablation::TermsPV,
        Ablation::TermsPM,
        Ablation::TermsPVM,
    ];

    /// Applies the row to a config (other fields untouched).
    pub fn apply(self, config: &mut FareConfig) {
        let v = &mut config.verification;
        let set = |c, p, r| HypothesisSet {
            continue_: c,
            prefix: p,
            reset: r,
        };
        let terms = |progress, visual, motion| ScoreTerms {
            progress,
            visual,
            motion,
        };
        match self {
            Ablation::Full => {}
            Ablation::NoTrigger => config.trigger.enabled = false,
            Ablation::NoPrefix | Ablation::HypothesesCR => v.hypotheses = set(true, false, true),
            Ablation::NoVerification => v.enabled = false,
            Ablation::HypothesesC => v.hypotheses = set(true, false, false),
            Ablation::HypothesesCP => v.hypotheses = set(true, true, false),
            Ablation::HypothesesCPR => v.hypotheses = set(true, true, true),
            Ablation::TermsP => v.terms = terms(true, false, false),
            Ablation::TermsPV => v.terms = terms(true, true, false),
            Ablation::TermsPM => v.terms = terms(true, false, true),
            Ablation::TermsPVM => v.terms = terms(true, true, true),
        }
    }
}

impl FareConfig {
    /// The paper's configuration with one ablation row applied.
    pub fn with_ablation(mut self, ablation: Ablation) -> Self {
        ablation.apply(&mut self);
        self
    }

    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let t = &self.trigger;
        non_negative("trigger.epsilon_p", t.epsilon_p)?;
        non_negative("trigger.tau_a", t.tau_a)?;
        non_negative("trigger.tau_g", t.tau_g)?;
        if t.n_s == 0 {
            return Err(ConfigError::new("trigger.n_s", "must be >= 1"));
        }
        if t.n_k == 0 {
            return Err(ConfigError::new("trigger.n_k", "must be >= 1"));
        }
        let a = &self.anchor;
        if a.r_min == 0 {
            return Err(ConfigError::new(
                "anchor.r_min",
                "must be >= 1 (an anchor at the current step is not in the history)",
            ));
        }
        non_negative("anchor.tau_v", a.tau_v)?;
        if a.reference_observations == 0 {
            return Err(ConfigError::new(
                "anchor.reference_observations",
                "must be >= 1",
            ));
        }
        let v = &self.verification;
        non_negative("verification.lambda_c", v.lambda_c)?;
        non_negative("verification.lambda_m", v.lambda_m)?;
        if !(v.tau_m.is_finite() && v.tau_m > 0.0) {
            return Err(ConfigError::new(
                "verification.tau_m",
                format!("must be finite and > 0 (it divides), got {}", v.tau_m),
            ));
        }
        if !(v.hypotheses.continue_ || v.hypotheses.reset) {
            return Err(ConfigError::new(
                "verification.hypotheses",
                "Continue or Reset must be enabled (Prefix alone is unavailable without an anchor)",
            ));
        }
        let m = &self.motion;
        m.layout.validate("motion.layout")?;
        if m.action_steps == Some(0) {
            return Err(ConfigError::new("motion.action_steps", "must be >= 1"));
        }
        let o = &self.observation;
        if o.views.is_empty() {
            return Err(ConfigError::new(
                "observation.views",
                "at least one view is needed",
            ));
        }
        for (i, s) in o.views.iter().enumerate() {
            if s.width == 0 || s.height == 0 || s.channels == 0 {
                return Err(ConfigError::new(
                    format!("observation.views[{i}]"),
                    format!(
                        "size {}x{}x{} has a zero dimension",
                        s.width, s.height, s.channels
                    ),
                ));
            }
        }
        if o.history_capacity == 0 {
            return Err(ConfigError::new(
                "observation.history_capacity",
                "must be >= 1",
            ));
        }
        Ok(())
    }
}

fn non_negative(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be finite and >= 0, got {value}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = FareConfig::default();
        assert!(c.validate().is_ok());
        assert_eq!(c.trigger.epsilon_p, 0.03);
        assert_eq!((c.trigger.n_s, c.trigger.n_k), (2, 3));
        assert_eq!((c.trigger.tau_a, c.trigger.tau_g), (1e-4, 0.002));
        assert_eq!(c.trigger.max_interventions, 5);
        assert_eq!((c.anchor.r_min, c.anchor.tau_v), (2, 0.06));
        assert_eq!(c.anchor.reference_observations, 2);
        assert_eq!(
            (
                c.verification.lambda_c,
                c.verification.lambda_m,
                c.verification.tau_m
            ),
            (2.0, 0.10, 0.01)
        );
        assert_eq!(c.motion.layout, ActionLayout::robotwin());
        // §III-A: P*_t = max_{j<=t} P_j and s_t, k_t are functions of the progress history.
        assert_eq!(c.after_recovery.counters, CounterPolicy::Keep);
        assert_eq!(c.after_recovery.peak, PeakPolicy::Keep);
        assert_eq!(c.after_recovery.prefix_progress, PrefixProgressPolicy::Keep);
        assert_eq!(c.after_recovery.reset_progress, ResetProgressPolicy::Keep);
        assert_eq!(c.trigger.cooldown_steps, 0);
        let names: serde_json::Value = serde_json::to_value(c.after_recovery).unwrap();
        assert_eq!(names["counters"], "keep");
        assert_eq!(names["peak"], "keep");
    }

    #[test]
    fn partial_override_and_unknown_fields() {
        let c: FareConfig = serde_json::from_str(
            r#"{"trigger":{"n_k":4},"verification":{"hypotheses":{"prefix":false}}}"#,
        )
        .unwrap();
        assert_eq!(c.trigger.n_k, 4);
        assert_eq!(c.trigger.n_s, 2);
        assert!(!c.verification.hypotheses.prefix);
        assert!(c.verification.hypotheses.continue_);
        let err = serde_json::from_str::<FareConfig>(r#"{"trigger":{"nk":4}}"#);
        assert!(err.is_err());
        // Round trip.
        let s = serde_json::to_string(&FareConfig::default()).unwrap();
        let back: FareConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, FareConfig::default());
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = FareConfig::default();
        c.verification.tau_m = 0.0;
        assert_eq!(c.validate().unwrap_err().field, "verification.tau_m");
        let mut c = FareConfig::default();
        c.trigger.epsilon_p = f64::NAN;
        assert_eq!(c.validate().unwrap_err().field, "trigger.epsilon_p");
        let mut c = FareConfig::default();
        c.verification.hypotheses = HypothesisSet {
            continue_: false,
            prefix: true,
            reset: false,
        };
        assert_eq!(c.validate().unwrap_err().field, "verification.hypotheses");
        let mut c = FareConfig::default();
        c.anchor.r_min = 0;
        assert_eq!(c.validate().unwrap_err().field, "anchor.r_min");
        let mut c = FareConfig::default();
        c.observation.views[1].height = 0;
        assert_eq!(c.validate().unwrap_err().field, "observation.views[1]");
    }

    #[test]
    fn every_ablation_is_valid_and_distinct_where_it_should_be() {
        for a in Ablation::ALL {
            let c = FareConfig::default().with_ablation(a);
            assert!(c.validate().is_ok(), "{a:?}");
        }
        let full = FareConfig::default();
        assert_eq!(full.clone().with_ablation(Ablation::HypothesesCPR), full);
        assert_eq!(full.clone().with_ablation(Ablation::TermsPVM), full);
        assert_eq!(
            full.clone().with_ablation(Ablation::NoPrefix),
            full.clone().with_ablation(Ablation::HypothesesCR)
        );
        assert!(
            !full
                .clone()
                .with_ablation(Ablation::NoTrigger)
                .trigger
                .enabled
        );
        assert!(
            !full
                .clone()
                .with_ablation(Ablation::NoVerification)
                .verification
                .enabled
        );
    }
}
