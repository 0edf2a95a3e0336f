//! A CreateSession request from the wire (instruction, goal, FaRe overrides), hypotheses
//! both ways, and FaRe overrides both ways (enum numbers decoded and named by their field;
//! ranges are left to `FareSettings::validate`).

use super::{keyframe_from_proto, Result};
use crate::domain::{
    CameraSpec, CounterPolicy, DisplacementMeasure, FareOverrides, FieldError, GripperMeasure,
    HypothesisKind, PeakPolicy, PrefixProgressPolicy, ResetProgressPolicy, SessionRequest,
};
use crate::v1;

/// Longest instruction accepted, in bytes (the real text encoder truncates at 512 tokens;
/// this only guards against absurd payloads).
pub const MAX_INSTRUCTION_BYTES: usize = 16 * 1024;

/// Converts a wire hypothesis to the domain enum.
pub fn hypothesis_from_proto(h: i32, field: &str) -> Result<HypothesisKind> {
    match v1::Hypothesis::try_from(h) {
        Ok(v1::Hypothesis::Continue) => Ok(HypothesisKind::Continue),
        Ok(v1::Hypothesis::Prefix) => Ok(HypothesisKind::Prefix),
        Ok(v1::Hypothesis::Reset) => Ok(HypothesisKind::Reset),
        Ok(v1::Hypothesis::Unspecified) => Err(FieldError::new(field, "must not be UNSPECIFIED")),
        Err(_) => Err(FieldError::new(field, format!("unknown hypothesis {h}"))),
    }
}

/// FaRe overrides from the wire (enum numbers decoded, each named by its field). Their
/// ranges are checked on the settings they give, by `FareSettings::validate`.
pub fn fare_from_proto(s: &v1::FareSettings, field: &str) -> Result<FareOverrides> {
    let f = |name: &str| format!("{field}.{name}");
    // Only the wire's own decoding here (enum numbers); the ranges and the hypothesis set
    // are checked once, on the settings the overrides give (fare-controller's
    // `FareSettings::validate`, which names the same `fare.<key>`).
    let hypotheses = if s.hypotheses.is_empty() {
        None
    } else {
        let set = s
            .hypotheses
            .iter()
            .enumerate()
            .map(|(i, h)| hypothesis_from_proto(*h, &format!("{field}.hypotheses[{i}]")))
            .collect::<Result<Vec<_>>>()?;
        Some(set)
    };
    Ok(FareOverrides {
        trigger: s.trigger,
        prefix: s.prefix,
        verification: s.verification,
        hypotheses,
        score_progress: s.score_progress,
        score_visual: s.score_visual,
        score_motion: s.score_motion,
        epsilon_p: s.epsilon_p,
        n_s: s.n_s,
        n_k: s.n_k,
        tau_a: s.tau_a,
        tau_g: s.tau_g,
        r_min: s.r_min,
        tau_v: s.tau_v,
        lambda_c: s.lambda_c,
        lambda_m: s.lambda_m,
        tau_m: s.tau_m,
        max_interventions: s.max_interventions,
        cooldown_steps: s.cooldown_steps,
        budget_without_trigger: s.budget_without_trigger,
        counter_policy: enum_from_proto(s.counter_policy, &f("counter_policy"), |v| {
            match v1::CounterPolicy::try_from(v).ok()? {
                v1::CounterPolicy::Unspecified => Some(None),
                v1::CounterPolicy::Reset => Some(Some(CounterPolicy::Reset)),
                v1::CounterPolicy::Keep => Some(Some(CounterPolicy::Keep)),
            }
        })?,
        peak_policy: enum_from_proto(s.peak_policy, &f("peak_policy"), |v| {
            match v1::PeakPolicy::try_from(v).ok()? {
                v1::PeakPolicy::Unspecified => Some(None),
                v1::PeakPolicy::ResetToCurrent => Some(Some(PeakPolicy::ResetToCurrent)),
                v1::PeakPolicy::Keep => Some(Some(PeakPolicy::Keep)),
            }
        })?,
        prefix_progress: enum_from_proto(s.prefix_progress, &f("prefix_progress"), |v| {
            match v1::PrefixProgressPolicy::try_from(v).ok()? {
                v1::PrefixProgressPolicy::PrefixProgressUnspecified => Some(None),
                v1::PrefixProgressPolicy::PrefixProgressKeep => {
                    Some(Some(PrefixProgressPolicy::Keep))
                }
                v1::PrefixProgressPolicy::PrefixProgressRollBackToAnchor => {
                    Some(Some(PrefixProgressPolicy::RollBackToAnchor))
                }
            }
        })?,
        reset_progress: enum_from_proto(s.reset_progress, &f("reset_progress"), |v| {
            match v1::ResetProgressPolicy::try_from(v).ok()? {
                v1::ResetProgressPolicy::ResetProgressUnspecified => Some(None),
                v1::ResetProgressPolicy::ResetProgressKeep => Some(Some(ResetProgressPolicy::Keep)),
                v1::ResetProgressPolicy::ResetProgressZero => Some(Some(ResetProgressPolicy::Zero)),
            }
        })?,
        displacement: enum_from_proto(s.displacement, &f("displacement"), |v| {
            match v1::DisplacementMeasure::try_from(v).ok()? {
                v1::DisplacementMeasure::Unspecified => Some(None),
                v1::DisplacementMeasure::MaxExcursion => {
                    Some(Some(DisplacementMeasure::MaxExcursion))
                }
                v1::DisplacementMeasure::Net => Some(Some(DisplacementMeasure::Net)),
                v1::DisplacementMeasure::PathLength => Some(Some(DisplacementMeasure::PathLength)),
            }
        })?,
        gripper: enum_from_proto(
            s.gripper,
            &f("gripper"),
            |v| match v1::GripperMeasure::try_from(v).ok()? {
                v1::GripperMeasure::Unspecified => Some(None),
                v1::GripperMeasure::Range => Some(Some(GripperMeasure::Range)),
                v1::GripperMeasure::Net => Some(Some(GripperMeasure::Net)),
                v1::GripperMeasure::TotalVariation => Some(Some(GripperMeasure::TotalVariation)),
            },
        )?,
        reference_observations: s.reference_observations,
        history_capacity: s.history_capacity,
        view_downscale: s.view_downscale,
    })
}

/// Maps a wire enum value: `map` returns `None` for an unknown number, `Some(None)` for
/// UNSPECIFIED (keep the server's setting).
fn enum_from_proto<T>(
    v: i32,
    field: &str,
    map: impl FnOnce(i32) -> Option<Option<T>>,
) -> Result<Option<T>> {
    map(v).ok_or_else(|| FieldError::new(field, format!("unknown enum value {v}")))
}

/// Domain overrides back to the wire (used for ServerInfo and SessionInfo).
pub fn fare_to_proto(o: &FareOverrides) -> v1::FareSettings {
    v1::FareSettings {
        trigger: o.trigger,
        prefix: o.prefix,
        verification: o.verification,
        hypotheses: o
            .hypotheses
            .as_deref()
            .unwrap_or_default()
            .iter()
            .map(|h| hypothesis_to_proto(*h) as i32)
            .collect(),
        score_progress: o.score_progress,
        score_visual: o.score_visual,
        score_motion: o.score_motion,
        epsilon_p: o.epsilon_p,
        n_s: o.n_s,
        n_k: o.n_k,
        tau_a: o.tau_a,
        tau_g: o.tau_g,
        r_min: o.r_min,
        tau_v: o.tau_v,
        lambda_c: o.lambda_c,
        lambda_m: o.lambda_m,
        tau_m: o.tau_m,
        max_interventions: o.max_interventions,
        cooldown_steps: o.cooldown_steps,
        budget_without_trigger: o.budget_without_trigger,
        counter_policy: o.counter_policy.map_or(0, |p| match p {
            CounterPolicy::Reset => v1::CounterPolicy::Reset as i32,
            CounterPolicy::Keep => v1::CounterPolicy::Keep as i32,
        }),
        peak_policy: o.peak_policy.map_or(0, |p| match p {
            PeakPolicy::ResetToCurrent => v1::PeakPolicy::ResetToCurrent as i32,
            PeakPolicy::Keep => v1::PeakPolicy::Keep as i32,
        }),
        prefix_progress: o.prefix_progress.map_or(0, |p| match p {
            PrefixProgressPolicy::Keep => v1::PrefixProgressPolicy::PrefixProgressKeep as i32,
            PrefixProgressPolicy::RollBackToAnchor => {
                v1::PrefixProgressPolicy::PrefixProgressRollBackToAnchor as i32
            }
        }),
        reset_progress: o.reset_progress.map_or(0, |p| match p {
            ResetProgressPolicy::Keep => v1::ResetProgressPolicy::ResetProgressKeep as i32,
            ResetProgressPolicy::Zero => v1::ResetProgressPolicy::ResetProgressZero as i32,
        }),
        displacement: o.displacement.map_or(0, |p| match p {
            DisplacementMeasure::MaxExcursion => v1::DisplacementMeasure::MaxExcursion as i32,
            DisplacementMeasure::Net => v1::DisplacementMeasure::Net as i32,
            DisplacementMeasure::PathLength => v1::DisplacementMeasure::PathLength as i32,
        }),
        gripper: o.gripper.map_or(0, |p| match p {
            GripperMeasure::Range => v1::GripperMeasure::Range as i32,
            GripperMeasure::Net => v1::GripperMeasure::Net as i32,
            GripperMeasure::TotalVariation => v1::GripperMeasure::TotalVariation as i32,
        }),
        reference_observations: o.reference_observations,
        history_capacity: o.history_capacity,
        view_downscale: o.view_downscale,
    }
}

/// Validates a CreateSession request. The goal, when present, must have every camera.
pub fn session_from_proto(
    req: &v1::CreateSessionRequest,
    cameras: &[CameraSpec],
) -> Result<SessionRequest> {
    let instruction = req.instruction.trim();
    if instruction.is_empty() {
        return Err(FieldError::new("instruction", "must not be empty"));
    }
    if instruction.len() > MAX_INSTRUCTION_BYTES {
        return Err(FieldError::new(
            "instruction",
            format!(
                "too long: {} bytes, at most {MAX_INSTRUCTION_BYTES}",
                instruction.len()
            ),
        ));
    }
    let goal = req
        .goal
        .as_ref()
        .map(|g| keyframe_from_proto(g, cameras, "goal"))
        .transpose()?;
    let fare = req
        .fare
        .as_ref()
        .map(|s| fare_from_proto(s, "fare"))
        .transpose()?
        .unwrap_or_default();
    Ok(SessionRequest {
        instruction: instruction.to_owned(),
        seed: req.seed,
        goal,
        fare,
        fare_enabled: req.fare_enabled,
        any_view_size: false,
    })
}

/// Domain hypothesis to wire.
pub fn hypothesis_to_proto(h: HypothesisKind) -> v1::Hypothesis {
    match h {
        HypothesisKind::Continue => v1::Hypothesis::Continue,
        HypothesisKind::Prefix => v1::Hypothesis::Prefix,
        HypothesisKind::Reset => v1::Hypothesis::Reset,
    }
}
