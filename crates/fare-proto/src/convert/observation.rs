//! Observations from the wire: keyframes (one view per camera, in capture order), action
//! chunks (the executed actions and the robot state, shape and values checked) and the whole
//! observation of a step, checked against the server's `ObservationSpec`; and a decoded
//! keyframe back to the wire.

use std::sync::Arc;

use super::{decode_view, rgb8_to_proto, Result};
use crate::domain::{
    ActionChunk, CameraSpec, FieldError, Keyframe, Observation, ObservationKind, ObservationSpec,
};
use crate::v1;

/// Decodes and checks one keyframe: one view per camera, in camera order.
pub fn keyframe_from_proto(
    kf: &v1::Keyframe,
    cameras: &[CameraSpec],
    field: &str,
) -> Result<Keyframe> {
    keyframe_from_proto_sized(kf, cameras, field, false)
}

/// [`keyframe_from_proto`], with views of any size when `any_size` (see [`decode_view`]).
pub fn keyframe_from_proto_sized(
    kf: &v1::Keyframe,
    cameras: &[CameraSpec],
    field: &str,
    any_size: bool,
) -> Result<Keyframe> {
    if kf.views.len() != cameras.len() {
        let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
        return Err(FieldError::new(
            format!("{field}.views"),
            format!(
                "expected {} views ({}), got {}",
                cameras.len(),
                names.join(", "),
                kf.views.len()
            ),
        ));
    }
    if !kf.capture_time_s.is_finite() {
        return Err(FieldError::new(
            format!("{field}.capture_time_s"),
            format!("must be finite, got {}", kf.capture_time_s),
        ));
    }
    let views = kf
        .views
        .iter()
        .zip(cameras)
        .enumerate()
        .map(|(i, (img, cam))| decode_view(img, cam, &format!("{field}.views[{i}]"), any_size))
        .collect::<Result<Vec<_>>>()?;
    Ok(Keyframe {
        views,
        capture_time_s: kf.capture_time_s,
    })
}

/// Checks an action chunk's shape and values.
pub fn actions_from_proto(
    a: &v1::ActionChunk,
    steps: usize,
    channels: usize,
    field: &str,
) -> Result<ActionChunk> {
    if a.steps as usize != steps {
        return Err(FieldError::new(
            format!("{field}.steps"),
            format!("expected {steps}, got {}", a.steps),
        ));
    }
    if a.channels as usize != channels {
        return Err(FieldError::new(
            format!("{field}.channels"),
            format!("expected {channels}, got {}", a.channels),
        ));
    }
    if a.data.len() != steps * channels {
        return Err(FieldError::new(
            format!("{field}.data"),
            format!(
                "expected {} values (steps {steps} * channels {channels}), got {}",
                steps * channels,
                a.data.len()
            ),
        ));
    }
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        return Err(FieldError::new(
            format!("{field}.data[{i}]"),
            format!("must be finite, got {}", a.data[i]),
        ));
    }
    Ok(ActionChunk {
        data: a.data.clone(),
        steps,
        channels,
    })
}

/// Validates and decodes an observation of the given kind against the server's spec.
/// `field` is the path of the observation in the request (usually `observation`).
pub fn observation_from_proto(
    obs: &v1::Observation,
    spec: &ObservationSpec,
    kind: ObservationKind,
    field: &str,
) -> Result<Observation> {
    let expected_keyframes = match kind {
        ObservationKind::Initial => 1,
        ObservationKind::ChunkBoundary => spec.keyframes_per_chunk,
    };
    if obs.keyframes.len() != expected_keyframes {
        let why = match kind {
            ObservationKind::Initial => "the first observation of a session is the initial frame",
            ObservationKind::ChunkBoundary => {
                "the previous response's next_keyframes: one per quarter latent frame executed"
            }
        };
        return Err(FieldError::new(
            format!("{field}.keyframes"),
            format!(
                "expected {expected_keyframes} keyframes ({why}), got {}",
                obs.keyframes.len()
            ),
        ));
    }
    let executed_actions = match (kind, &obs.executed_actions) {
        (ObservationKind::Initial, Some(_)) => {
            return Err(FieldError::new(
                format!("{field}.executed_actions"),
                "must be absent on the first observation (nothing was executed yet)",
            ))
        }
        (ObservationKind::Initial, None) => None,
        (ObservationKind::ChunkBoundary, None) => {
            return Err(FieldError::new(
                format!("{field}.executed_actions"),
                "required after the first observation",
            ))
        }
        (ObservationKind::ChunkBoundary, Some(a)) => Some(actions_from_proto(
            a,
            spec.actions_per_chunk,
            spec.action_channels,
            &format!("{field}.executed_actions"),
        )?),
    };
    let robot_state = match (&obs.robot_state, &executed_actions) {
        (None, _) => None,
        (Some(_), None) => {
            return Err(FieldError::new(
                format!("{field}.robot_state"),
                "must be absent on the first observation (nothing was executed yet)",
            ))
        }
        (Some(s), Some(a)) => Some(actions_from_proto(
            s,
            a.steps,
            spec.action_channels,
            &format!("{field}.robot_state"),
        )?),
    };
    if let Some(p) = obs.client_progress {
        if kind == ObservationKind::Initial {
            return Err(FieldError::new(
                format!("{field}.client_progress"),
                "must be absent on the first observation (no transition was executed yet)",
            ));
        }
        if !(-1.0..=1.0).contains(&p) {
            return Err(FieldError::new(
                format!("{field}.client_progress"),
                format!("must be in [-1, 1], got {p}"),
            ));
        }
    }
    let mut prev_time = f64::NEG_INFINITY;
    let mut keyframes = Vec::with_capacity(obs.keyframes.len());
    for (i, kf) in obs.keyframes.iter().enumerate() {
        let kf_field = format!("{field}.keyframes[{i}]");
        let k = keyframe_from_proto_sized(kf, &spec.cameras, &kf_field, spec.any_view_size)?;
        if k.capture_time_s < prev_time {
            return Err(FieldError::new(
                format!("{kf_field}.capture_time_s"),
                format!(
                    "keyframes must be in capture order: {} is before the previous {}",
                    k.capture_time_s, prev_time
                ),
            ));
        }
        prev_time = k.capture_time_s;
        keyframes.push(k);
    }
    Ok(Observation {
        keyframes: Arc::new(keyframes),
        executed_actions,
        robot_state,
        client_progress: obs.client_progress,
        expected_chunk_index: obs.expected_chunk_index,
    })
}

/// Encodes a decoded keyframe back to raw RGB8 wire images (used by clients and tests).
pub fn keyframe_to_proto(k: &Keyframe) -> v1::Keyframe {
    v1::Keyframe {
        views: k.views.iter().map(rgb8_to_proto).collect(),
        capture_time_s: k.capture_time_s,
    }
}
