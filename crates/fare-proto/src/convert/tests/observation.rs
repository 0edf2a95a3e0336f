//! Tests of `convert::observation`: valid observations decode; bad views, keyframes,
//! actions, robot state and progress are refused, naming the field.

use super::{chunk_obs, err, keyframe, rgb, spec};
use crate::convert::observation_from_proto;
use crate::domain::ObservationKind;
use crate::v1;

#[test]
fn valid_chunk_observation_decodes() {
    let o = observation_from_proto(
        &chunk_obs(),
        &spec(),
        ObservationKind::ChunkBoundary,
        "observation",
    )
    .unwrap();
    assert_eq!(o.keyframes.len(), 3);
    assert_eq!(o.current().views[1].dimensions(), (5, 4));
    assert_eq!(o.current().views[1].get_pixel(0, 0).0, [2, 2, 2]);
    assert_eq!(o.executed_actions.unwrap().steps, 4);
}

#[test]
fn wrong_height_names_the_field() {
    let mut o = chunk_obs();
    o.keyframes[2].views[1] = rgb(3, 5, 0);
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.keyframes[2].views[1].height: expected 4, got 3"
    );
}

#[test]
fn rgb8_length_and_encoding_are_checked() {
    let mut o = chunk_obs();
    o.keyframes[0].views[0].data.pop();
    assert!(err(&o, ObservationKind::ChunkBoundary)
        .starts_with("observation.keyframes[0].views[0].data: RGB8 8x10 needs 240 bytes"));
    let mut o = chunk_obs();
    o.keyframes[1].views[0].encoding = 0;
    assert!(err(&o, ObservationKind::ChunkBoundary)
        .starts_with("observation.keyframes[1].views[0].encoding: must be set"));
    o.keyframes[1].views[0].encoding = 42;
    assert!(err(&o, ObservationKind::ChunkBoundary)
        .starts_with("observation.keyframes[1].views[0].encoding: unknown"));
}

#[test]
fn initial_observation_rules() {
    let first = v1::Observation {
        keyframes: vec![keyframe(0.0)],
        ..Default::default()
    };
    assert!(
        observation_from_proto(&first, &spec(), ObservationKind::Initial, "observation").is_ok()
    );
    assert!(err(&chunk_obs(), ObservationKind::Initial)
        .starts_with("observation.keyframes: expected 1 keyframes"));
    let mut with_actions = first.clone();
    with_actions.executed_actions = chunk_obs().executed_actions;
    assert!(err(&with_actions, ObservationKind::Initial)
        .starts_with("observation.executed_actions: must be absent"));
    let mut with_progress = first;
    with_progress.client_progress = Some(0.1);
    assert!(err(&with_progress, ObservationKind::Initial)
        .starts_with("observation.client_progress: must be absent"));
}

#[test]
fn robot_state_has_the_shape_of_the_executed_actions() {
    let state = |steps: u32, data: Vec<f32>| v1::ActionChunk {
        data,
        steps,
        channels: 2,
    };
    let mut o = chunk_obs();
    o.robot_state = Some(state(4, (0..8).map(|i| i as f32).collect()));
    let d =
        observation_from_proto(&o, &spec(), ObservationKind::ChunkBoundary, "observation").unwrap();
    assert_eq!(d.robot_state.unwrap().step(3), &[6.0, 7.0]);
    assert_eq!(
        observation_from_proto(
            &chunk_obs(),
            &spec(),
            ObservationKind::ChunkBoundary,
            "observation"
        )
        .unwrap()
        .robot_state,
        None
    );
    o.robot_state = Some(state(3, vec![0.0; 6]));
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.robot_state.steps: expected 4, got 3"
    );
    let mut bad = vec![0.0; 8];
    bad[7] = f32::INFINITY;
    o.robot_state = Some(state(4, bad));
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.robot_state.data[7]: must be finite, got inf"
    );
    let first = v1::Observation {
        keyframes: vec![keyframe(0.0)],
        robot_state: Some(state(4, vec![0.0; 8])),
        ..Default::default()
    };
    assert!(err(&first, ObservationKind::Initial)
        .starts_with("observation.robot_state: must be absent on the first observation"));
}

#[test]
fn actions_and_progress_are_checked() {
    let mut o = chunk_obs();
    o.executed_actions = None;
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.executed_actions: required after the first observation"
    );
    let mut o = chunk_obs();
    o.executed_actions.as_mut().unwrap().steps = 3;
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.executed_actions.steps: expected 4, got 3"
    );
    let mut o = chunk_obs();
    o.executed_actions.as_mut().unwrap().data[5] = f32::NAN;
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.executed_actions.data[5]: must be finite, got NaN"
    );
    let mut o = chunk_obs();
    o.client_progress = Some(1.5);
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.client_progress: must be in [-1, 1], got 1.5"
    );
    let mut o = chunk_obs();
    o.keyframes[2].capture_time_s = 0.05;
    assert!(err(&o, ObservationKind::ChunkBoundary).starts_with(
        "observation.keyframes[2].capture_time_s: keyframes must be in capture order"
    ));
    let mut o = chunk_obs();
    o.keyframes[1].views.pop();
    assert_eq!(
        err(&o, ObservationKind::ChunkBoundary),
        "observation.keyframes[1].views: expected 2 views (cam_high, cam_left_wrist), got 1"
    );
}
