//! Wire observations for an engine's layout, uniform in colour: the requests of the
//! server's own tests and of the end-to-end tests of the `tests/` member.

use fare_proto::convert::rgb8_to_proto;
use fare_proto::v1;
use image::{Rgb, RgbImage};

use crate::engine::EngineInfo;

/// A raw RGB8 image of `h` × `w` filled with `v`.
pub fn image(h: u32, w: u32, v: u8) -> v1::Image {
    rgb8_to_proto(&RgbImage::from_pixel(w, h, Rgb([v, v, v])))
}

/// One keyframe of every camera, filled with `v`, captured at `t`.
pub fn keyframe(info: &EngineInfo, v: u8, t: f64) -> v1::Keyframe {
    v1::Keyframe {
        views: info
            .cameras
            .iter()
            .map(|c| image(c.height, c.width, v))
            .collect(),
        capture_time_s: t,
    }
}

/// The observation of step `k` (0: the initial frame alone) with pixel value `v` and the
/// client-reported progress `p`: a chunk's keyframes are captured 0.01 s apart from `k` s,
/// its executed actions are all 0.01, and it names `k` as its `expected_chunk_index`.
pub fn observation(info: &EngineInfo, k: u64, v: u8, p: Option<f32>) -> v1::Observation {
    if k == 0 {
        return v1::Observation {
            keyframes: vec![keyframe(info, v, 0.0)],
            ..Default::default()
        };
    }
    let steps = info.actions_per_chunk();
    let channels = info.channels.len();
    v1::Observation {
        keyframes: (0..info.keyframes_per_chunk)
            .map(|i| keyframe(info, v, k as f64 + f64::from(i) * 0.01))
            .collect(),
        executed_actions: Some(v1::ActionChunk {
            data: vec![0.01; steps * channels],
            steps: steps as u32,
            channels: channels as u32,
        }),
        robot_state: None,
        client_progress: p,
        expected_chunk_index: Some(k),
    }
}
