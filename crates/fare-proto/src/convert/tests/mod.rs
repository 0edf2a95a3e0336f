//! Unit tests of the conversions, one file per module of `convert`; the shared fixtures
//! (a two-camera spec, raw RGB8 views, keyframes and a chunk-boundary observation) are here.

use image::{Rgb, RgbImage};

use super::{observation_from_proto, rgb8_to_proto};
use crate::domain::{CameraSpec, ObservationKind, ObservationSpec};
use crate::v1;

mod images;
mod observation;
mod record;
mod session;

fn spec() -> ObservationSpec {
    ObservationSpec {
        cameras: vec![
            CameraSpec {
                name: "cam_high".into(),
                height: 8,
                width: 10,
            },
            CameraSpec {
                name: "cam_left_wrist".into(),
                height: 4,
                width: 5,
            },
        ],
        keyframes_per_chunk: 3,
        actions_per_chunk: 4,
        action_channels: 2,
        any_view_size: false,
    }
}

/// A raw RGB8 image of `h` × `w` filled with `v`.
fn rgb(h: u32, w: u32, v: u8) -> v1::Image {
    rgb8_to_proto(&RgbImage::from_pixel(w, h, Rgb([v, v, v])))
}

fn keyframe(t: f64) -> v1::Keyframe {
    v1::Keyframe {
        views: vec![rgb(8, 10, 1), rgb(4, 5, 2)],
        capture_time_s: t,
    }
}

fn chunk_obs() -> v1::Observation {
    v1::Observation {
        keyframes: vec![keyframe(0.0), keyframe(0.1), keyframe(0.2)],
        executed_actions: Some(v1::ActionChunk {
            data: vec![0.0; 8],
            steps: 4,
            channels: 2,
        }),
        client_progress: Some(0.5),
        expected_chunk_index: None,
        robot_state: None,
    }
}

fn err(obs: &v1::Observation, kind: ObservationKind) -> String {
    observation_from_proto(obs, &spec(), kind, "observation")
        .unwrap_err()
        .to_string()
}
