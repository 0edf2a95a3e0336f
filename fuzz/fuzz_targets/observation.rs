//! Protobuf bytes as the server receives them: byte 0 picks the message (an Observation of
//! either kind, or a CreateSessionRequest with its goal images and FaRe overrides), the rest
//! is decoded by prost and validated by fare-proto's conversions. They must never panic,
//! every error names a field, and what they accept has the spec's shape.
#![no_main]

use fare_proto::convert::{observation_from_proto, session_from_proto};
use fare_proto::domain::{CameraSpec, ObservationKind, ObservationSpec};
use fare_proto::v1;
use libfuzzer_sys::fuzz_target;
use prost::Message;

/// The spec; `any_view_size` as the websocket front end's sessions have it.
fn spec(any_view_size: bool) -> ObservationSpec {
    ObservationSpec {
        cameras: vec![
            CameraSpec {
                name: "cam_high".into(),
                height: 12,
                width: 16,
            },
            CameraSpec {
                name: "cam_left_wrist".into(),
                height: 6,
                width: 8,
            },
        ],
        keyframes_per_chunk: 2,
        actions_per_chunk: 4,
        action_channels: 2,
        any_view_size,
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&selector, payload)) = data.split_first() else {
        return;
    };
    // The selector's top bit: views at any size (resized) or at their camera's only.
    let spec = spec(selector & 0x80 != 0);
    match selector % 3 {
        0 | 1 => {
            let Ok(obs) = v1::Observation::decode(payload) else {
                return;
            };
            let kind = if selector % 3 == 0 {
                ObservationKind::Initial
            } else {
                ObservationKind::ChunkBoundary
            };
            match observation_from_proto(&obs, &spec, kind, "observation") {
                Ok(o) => {
                    let want = match kind {
                        ObservationKind::Initial => 1,
                        ObservationKind::ChunkBoundary => spec.keyframes_per_chunk,
                    };
                    assert_eq!(o.keyframes.len(), want);
                    for k in o.keyframes.iter() {
                        assert_eq!(k.views.len(), spec.cameras.len());
                        for (view, cam) in k.views.iter().zip(&spec.cameras) {
                            if !spec.any_view_size {
                                assert_eq!(view.dimensions(), (cam.width, cam.height));
                            }
                        }
                    }
                    if let Some(a) = &o.executed_actions {
                        assert_eq!(a.data.len(), spec.actions_per_chunk * spec.action_channels);
                        assert!(a.data.iter().all(|v| v.is_finite()));
                    }
                }
                Err(e) => assert!(e.field.starts_with("observation"), "{e}"),
            }
        }
        _ => {
            let Ok(req) = v1::CreateSessionRequest::decode(payload) else {
                return;
            };
            if let Err(e) = session_from_proto(&req, &spec.cameras) {
                assert!(!e.field.is_empty(), "{e}");
            }
        }
    }
});
