//! Conversions between wire messages (`crate::v1`) and domain types (`crate::domain`).
//!
//! Wire -> domain validates everything and names the offending field in the error; it never
//! panics on any input. Domain -> wire is infallible.

use std::io::Cursor;
use std::sync::Arc;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits, RgbImage};

use crate::domain::{
    ActionChunk, AnchorCandidate, ArmMotion, CameraSpec, CandidateStatus, ChoiceBasis,
    CounterPolicy, DecisionRecord, DisplacementMeasure, FareOverrides, FieldError, GripperMeasure,
    HypothesisKind, HypothesisScore, Keyframe, Observation, ObservationKind, ObservationSpec,
    PeakPolicy, PostCommit, PrefixProgressPolicy, ResetProgressPolicy, ScoreTerms, SessionRequest,
    SkipReason, StepOutput, TermStatus, Timing, TriggerReason,
};
use crate::v1;

/// Bytes per pixel of raw RGB8.
const RGB8_CHANNELS: usize = 3;
/// Longest instruction accepted, in bytes (the real text encoder truncates at 512 tokens;
/// this only guards against absurd payloads).
pub const MAX_INSTRUCTION_BYTES: usize = 16 * 1024;

type Result<T> = std::result::Result<T, FieldError>;

/// Largest side of a view accepted at a size other than its camera's
/// ([`ObservationSpec::any_view_size`]).
pub const MAX_RESIZED_VIEW_SIDE: u32 = 4096;

/// Decodes and checks one image against the camera it must come from. With `any_size` a view
/// of another size (1 ..= [`MAX_RESIZED_VIEW_SIDE`] a side) is accepted as it is: the encoder
/// resizes it to the camera's size (float bilinear, align_corners false, as LingBot-VA does).
pub fn decode_view(
    img: &v1::Image,
    cam: &CameraSpec,
    field: &str,
    any_size: bool,
) -> Result<RgbImage> {
    if !any_size {
        return decode_image(img, cam, field);
    }
    for (side, v) in [("height", img.height), ("width", img.width)] {
        if v == 0 || v > MAX_RESIZED_VIEW_SIDE {
            return Err(FieldError::new(
                format!("{field}.{side}"),
                format!(
                    "is {}x{} (height x width): each side must be in 1..={MAX_RESIZED_VIEW_SIDE}",
                    img.height, img.width
                ),
            ));
        }
    }
    let sized = CameraSpec {
        name: cam.name.clone(),
        height: img.height,
        width: img.width,
    };
    decode_image(img, &sized, field)
}

/// Decodes and checks one image against the camera it must come from.
pub fn decode_image(img: &v1::Image, cam: &CameraSpec, field: &str) -> Result<RgbImage> {
    if img.height != cam.height {
        return Err(FieldError::new(
            format!("{field}.height"),
            format!("expected {}, got {}", cam.height, img.height),
        ));
    }
    if img.width != cam.width {
        return Err(FieldError::new(
            format!("{field}.width"),
            format!("expected {}, got {}", cam.width, img.width),
        ));
    }
    let encoding = v1::ImageEncoding::try_from(img.encoding).map_err(|_| {
        FieldError::new(
            format!("{field}.encoding"),
            format!("unknown image encoding {}", img.encoding),
        )
    })?;
    let (w, h) = (img.width, img.height);
    match encoding {
        v1::ImageEncoding::Unspecified => Err(FieldError::new(
            format!("{field}.encoding"),
            "must be set (RGB8, JPEG or PNG)",
        )),
        v1::ImageEncoding::Rgb8 => {
            let expected = w as usize * h as usize * RGB8_CHANNELS;
            if img.data.len() != expected {
                return Err(FieldError::new(
                    format!("{field}.data"),
                    format!(
                        "RGB8 {h}x{w} needs {expected} bytes (height * width * 3), got {}",
                        img.data.len()
                    ),
                ));
            }
            RgbImage::from_raw(w, h, img.data.clone())
                .ok_or_else(|| FieldError::new(format!("{field}.data"), "not a valid RGB8 buffer"))
        }
        v1::ImageEncoding::Jpeg => decode_compressed(img, ImageFormat::Jpeg, field),
        v1::ImageEncoding::Png => decode_compressed(img, ImageFormat::Png, field),
    }
}

/// Decoder memory a compressed view may use, per byte of its RGB8 pixels (H x W x 3).
/// 4, because the widest pixel format a PNG decodes to (16-bit RGBA, 8 bytes per pixel) is
/// 2.7 times RGB8, and converting it to RGB8 needs its own output buffer.
pub const DECODE_ALLOC_PER_RGB8_BYTE: u64 = 4;
/// ...plus this much for metadata (a PNG's ICC profile and text chunks, inflated) and the
/// decoders' row buffers. Real ICC profiles are a few KiB; 1 MiB leaves ample room.
pub const DECODE_ALLOC_SLACK_BYTES: u64 = 1 << 20;

/// The most memory decoding one `width` x `height` JPEG or PNG view may allocate:
/// `width * height * 3 * DECODE_ALLOC_PER_RGB8_BYTE + DECODE_ALLOC_SLACK_BYTES`. A stream
/// that needs more (a decompression bomb: an `iCCP` chunk that inflates to gigabytes, a
/// header claiming 60000x60000) is refused before the memory is allocated.
pub fn decode_alloc_limit(width: u32, height: u32) -> u64 {
    u64::from(width)
        .saturating_mul(u64::from(height))
        .saturating_mul(RGB8_CHANNELS as u64 * DECODE_ALLOC_PER_RGB8_BYTE)
        .saturating_add(DECODE_ALLOC_SLACK_BYTES)
}

/// The decoder limits for one view of the expected size: at most that size, and at most
/// [`decode_alloc_limit`] bytes of decoder memory.
fn decode_limits(width: u32, height: u32) -> Limits {
    let mut limits = Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    limits.max_alloc = Some(decode_alloc_limit(width, height));
    limits
}

/// JPEG end-of-image marker.
const JPEG_EOI: [u8; 2] = [0xFF, 0xD9];
/// The IEND chunk that ends every PNG: empty, so always these 12 bytes (length, type, CRC).
const PNG_IEND: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
/// The 8-byte PNG signature.
const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1A, b'\n'];

/// Whether a PNG stream has an `iCCP` chunk before its image data (where the PNG spec puts
/// it). Walks the chunk headers only; a malformed stream is left to the decoder to reject.
fn png_has_iccp(data: &[u8]) -> bool {
    let Some(mut rest) = data.strip_prefix(&PNG_SIGNATURE[..]) else {
        return false;
    };
    while rest.len() >= 8 {
        let len = u32::from_be_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
        match &rest[4..8] {
            b"iCCP" => return true,
            b"IDAT" | b"IEND" => return false,
            _ => {}
        }
        // length, type, data, CRC
        let Some(next) = len.checked_add(12).and_then(|n| rest.get(n..)) else {
            return false;
        };
        rest = next;
    }
    false
}

fn decode_compressed(img: &v1::Image, format: ImageFormat, field: &str) -> Result<RgbImage> {
    let name = if format == ImageFormat::Jpeg {
        "JPEG"
    } else {
        "PNG"
    };
    let data_field = || format!("{field}.data");
    let (w, h) = (img.width, img.height);
    let max_alloc = decode_alloc_limit(w, h);
    let bad = |e: image::ImageError| match e {
        image::ImageError::Limits(e) => FieldError::new(
            data_field(),
            format!(
                "{name} exceeds the decode limits of a {h}x{w} view (at most {max_alloc} bytes \
                 of decoder memory; a larger header or inflated metadata is refused): {e}"
            ),
        ),
        e => FieldError::new(data_field(), format!("invalid {name}: {e}")),
    };
    // zune-jpeg (through image) fills a truncated scan in with grey instead of failing;
    // every complete JPEG ends with its EOI marker. Inside entropy-coded data 0xFF is always
    // followed by 0x00 or a restart marker, so a stream cut inside a scan cannot end in it.
    if format == ImageFormat::Jpeg && !img.data.ends_with(&JPEG_EOI) {
        return Err(FieldError::new(
            data_field(),
            "invalid JPEG: truncated (it does not end with the end-of-image marker FF D9)",
        ));
    }
    // The PNG decoder stops at the end of the image data and never looks for IEND, so a
    // stream cut after its pixels would pass; require the whole stream.
    if format == ImageFormat::Png && !img.data.ends_with(&PNG_IEND) {
        return Err(FieldError::new(
            data_field(),
            "invalid PNG: truncated (it does not end with the IEND chunk)",
        ));
    }
    let mut reader = ImageReader::with_format(Cursor::new(&img.data), format);
    reader.limits(decode_limits(w, h));
    // The header is read first (and, for a PNG, every chunk before the image data), so a
    // mismatched or huge image is refused before any pixel buffer is allocated.
    let mut decoder = reader.into_decoder().map_err(bad)?;
    let (dw, dh) = decoder.dimensions();
    if (dw, dh) != (w, h) {
        return Err(FieldError::new(
            data_field(),
            format!("{name} is {dh}x{dw} (height x width) but the message says {h}x{w}"),
        ));
    }
    // The PNG decoder inflates an ICC profile only up to the allocation limit and then
    // drops it silently; a profile that did not fit is a decompression bomb (or corrupt).
    if format == ImageFormat::Png
        && png_has_iccp(&img.data)
        && decoder.icc_profile().map_err(bad)?.is_none()
    {
        return Err(FieldError::new(
            data_field(),
            format!(
                "invalid PNG: its iCCP (ICC profile) chunk is corrupt or inflates past the \
                 decode limit of {max_alloc} bytes for a {h}x{w} view"
            ),
        ));
    }
    if decoder.total_bytes() > max_alloc {
        return Err(FieldError::new(
            data_field(),
            format!(
                "{name} decodes to {} bytes, more than the limit of {max_alloc} for a {h}x{w} view",
                decoder.total_bytes()
            ),
        ));
    }
    let decoded = DynamicImage::from_decoder(decoder).map_err(bad)?;
    Ok(decoded.into_rgb8())
}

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

impl From<&ActionChunk> for v1::ActionChunk {
    fn from(a: &ActionChunk) -> Self {
        Self {
            data: a.data.clone(),
            steps: a.steps as u32,
            channels: a.channels as u32,
        }
    }
}

impl From<TriggerReason> for v1::TriggerReason {
    fn from(r: TriggerReason) -> Self {
        match r {
            TriggerReason::None => Self::None,
            TriggerReason::Stagnation => Self::Stagnation,
            TriggerReason::PeakStall => Self::PeakStall,
            TriggerReason::Both => Self::Both,
            TriggerReason::Always => Self::Always,
        }
    }
}

impl From<SkipReason> for v1::SkipReason {
    fn from(r: SkipReason) -> Self {
        match r {
            SkipReason::NoValidProgress => Self::NoValidProgress,
            SkipReason::BudgetSpent => Self::BudgetSpent,
            SkipReason::Inadmissible => Self::Inadmissible,
            SkipReason::Disabled => Self::Disabled,
            SkipReason::FirstObservation => Self::FirstObservation,
            SkipReason::Cooldown => Self::Cooldown,
        }
    }
}

impl From<&ArmMotion> for v1::ArmMotion {
    fn from(a: &ArmMotion) -> Self {
        Self {
            arm: a.arm.clone(),
            displacement: a.displacement,
            gripper_variation: a.gripper_variation,
            blocks: a.blocks,
        }
    }
}

impl From<CandidateStatus> for v1::CandidateStatus {
    fn from(s: CandidateStatus) -> Self {
        match s {
            CandidateStatus::Chosen => Self::Chosen,
            CandidateStatus::Outranked => Self::Outranked,
            CandidateStatus::NoProgressBoundary => Self::NoProgressBoundary,
            CandidateStatus::AfterProgressBoundary => Self::AfterProgressBoundary,
            CandidateStatus::TooRecent => Self::TooRecent,
            CandidateStatus::TooDissimilar => Self::TooDissimilar,
        }
    }
}

impl From<&AnchorCandidate> for v1::AnchorCandidate {
    fn from(a: &AnchorCandidate) -> Self {
        Self {
            index: a.index,
            distance: a.distance,
            within_threshold: a.within_threshold,
            step: a.step,
            progress: a.progress,
            status: v1::CandidateStatus::from(a.status) as i32,
        }
    }
}

impl From<TermStatus> for v1::TermStatus {
    fn from(s: TermStatus) -> Self {
        match s {
            TermStatus::Active => Self::Active,
            TermStatus::Disabled => Self::Disabled,
            TermStatus::Unavailable => Self::Unavailable,
        }
    }
}

impl From<&ScoreTerms> for v1::ScoreTerms {
    fn from(t: &ScoreTerms) -> Self {
        Self {
            progress: v1::TermStatus::from(t.progress) as i32,
            visual: v1::TermStatus::from(t.visual) as i32,
            motion: v1::TermStatus::from(t.motion) as i32,
        }
    }
}

impl From<ChoiceBasis> for v1::ChoiceBasis {
    fn from(b: ChoiceBasis) -> Self {
        match b {
            ChoiceBasis::Nominal => Self::Nominal,
            ChoiceBasis::Verified => Self::Verified,
            ChoiceBasis::OnlyCandidate => Self::OnlyCandidate,
            ChoiceBasis::Unverified => Self::Unverified,
        }
    }
}

impl From<&PostCommit> for v1::PostCommit {
    fn from(p: &PostCommit) -> Self {
        Self {
            accumulated_progress: p.accumulated_progress,
            peak_progress: p.peak_progress,
            stagnation_steps: p.stagnation_steps,
            peak_stall_steps: p.peak_stall_steps,
            cache_chunks: p.cache_chunks,
            cooldown_remaining: p.cooldown_remaining,
        }
    }
}

impl From<&HypothesisScore> for v1::HypothesisScore {
    fn from(h: &HypothesisScore) -> Self {
        Self {
            hypothesis: hypothesis_to_proto(h.hypothesis) as i32,
            predicted_progress: h.predicted_progress,
            visual_discrepancy: h.visual_discrepancy,
            motion: h.motion,
            score: h.score,
            kept_chunks: h.kept_chunks,
            progress_term: h.progress_term,
            visual_term: h.visual_term,
            motion_term: h.motion_term,
        }
    }
}

impl From<&DecisionRecord> for v1::DecisionRecord {
    fn from(d: &DecisionRecord) -> Self {
        Self {
            progress: d.progress,
            progress_backend: d.progress_backend.clone(),
            accumulated_progress: d.accumulated_progress,
            peak_progress: d.peak_progress,
            stagnation_steps: d.stagnation_steps,
            peak_stall_steps: d.peak_stall_steps,
            stagnating: d.stagnating,
            admissible: d.admissible,
            arms: d.arms.iter().map(Into::into).collect(),
            triggered: d.triggered,
            trigger_reason: v1::TriggerReason::from(d.trigger_reason) as i32,
            skip_reasons: d
                .skip_reasons
                .iter()
                .map(|r| v1::SkipReason::from(*r) as i32)
                .collect(),
            beta: d.beta,
            anchor_candidates: d.anchor_candidates.iter().map(Into::into).collect(),
            anchor: d.anchor,
            hypotheses: d.hypotheses.iter().map(Into::into).collect(),
            choice: hypothesis_to_proto(d.choice) as i32,
            interventions: d.interventions,
            notes: d.notes.clone(),
            step: d.step,
            cache_chunks_before: d.cache_chunks_before,
            peak_progress_before: d.peak_progress_before,
            interventions_budget: d.interventions_budget,
            choice_basis: v1::ChoiceBasis::from(d.choice_basis) as i32,
            hypotheses_requested: d
                .hypotheses_requested
                .iter()
                .map(|h| hypothesis_to_proto(*h) as i32)
                .collect(),
            score_terms: d.score_terms.as_ref().map(Into::into),
            anchor_current_position: d.anchor_current_position,
            progress_invalid_reason: d.progress_invalid_reason.clone(),
            after: d.after.as_ref().map(Into::into),
        }
    }
}

impl From<&Timing> for v1::Timing {
    fn from(t: &Timing) -> Self {
        Self {
            encode_ms: t.encode_ms,
            model_ms: t.model_ms,
            progress_ms: t.progress_ms,
            queue_ms: t.queue_ms,
            total_ms: t.total_ms,
        }
    }
}

impl From<&StepOutput> for v1::StepResponse {
    fn from(s: &StepOutput) -> Self {
        Self {
            session_id: s.session_id.clone(),
            chunk_index: s.chunk_index,
            actions: Some((&s.actions).into()),
            decision: Some((&s.decision).into()),
            timing: Some((&s.timing).into()),
            cache_chunks: s.cache_chunks,
            cache_bytes: s.cache_bytes,
            pinned_steps: s.pinned_steps,
            next_keyframes: s.next_keyframes,
            next_action_steps: s.next_action_steps,
            replayed: s.replayed,
        }
    }
}

/// Encodes a decoded keyframe back to raw RGB8 wire images (used by clients and tests).
pub fn keyframe_to_proto(k: &Keyframe) -> v1::Keyframe {
    v1::Keyframe {
        views: k.views.iter().map(rgb8_to_proto).collect(),
        capture_time_s: k.capture_time_s,
    }
}

/// One decoded image as a raw RGB8 wire image.
pub fn rgb8_to_proto(img: &RgbImage) -> v1::Image {
    v1::Image {
        width: img.width(),
        height: img.height(),
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: img.as_raw().clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    fn rgb(h: u32, w: u32, v: u8) -> v1::Image {
        v1::Image {
            width: w,
            height: h,
            encoding: v1::ImageEncoding::Rgb8 as i32,
            data: vec![v; (h * w * 3) as usize],
        }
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
    fn png_and_jpeg_decode_and_sizes_must_match() {
        let img = RgbImage::from_fn(10, 8, |x, y| image::Rgb([x as u8 * 20, y as u8 * 30, 7]));
        let mut png = Vec::new();
        img.write_to(&mut Cursor::new(&mut png), ImageFormat::Png)
            .unwrap();
        let mut jpg = Vec::new();
        img.write_to(&mut Cursor::new(&mut jpg), ImageFormat::Jpeg)
            .unwrap();
        let cam = &spec().cameras[0];
        let wire = |data: Vec<u8>, enc: v1::ImageEncoding, w: u32| v1::Image {
            width: w,
            height: 8,
            encoding: enc as i32,
            data,
        };
        let back = decode_image(&wire(png.clone(), v1::ImageEncoding::Png, 10), cam, "x").unwrap();
        assert_eq!(back, img);
        let j = decode_image(&wire(jpg, v1::ImageEncoding::Jpeg, 10), cam, "x").unwrap();
        assert_eq!(j.dimensions(), (10, 8));
        // Declared size fine but the PNG itself is another size.
        let small = RgbImage::new(5, 8);
        let mut png2 = Vec::new();
        small
            .write_to(&mut Cursor::new(&mut png2), ImageFormat::Png)
            .unwrap();
        let e = decode_image(&wire(png2, v1::ImageEncoding::Png, 10), cam, "x").unwrap_err();
        assert_eq!(e.field, "x.data");
        assert!(e.message.contains("PNG is 8x5"), "{e}");
        let e = decode_image(
            &wire(b"not a png".to_vec(), v1::ImageEncoding::Png, 10),
            cam,
            "x",
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("x.data: invalid PNG"), "{e}");
    }

    #[test]
    fn initial_observation_rules() {
        let first = v1::Observation {
            keyframes: vec![keyframe(0.0)],
            ..Default::default()
        };
        assert!(
            observation_from_proto(&first, &spec(), ObservationKind::Initial, "observation")
                .is_ok()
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
        let d = observation_from_proto(&o, &spec(), ObservationKind::ChunkBoundary, "observation")
            .unwrap();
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

    #[test]
    fn session_validation() {
        let cams = spec().cameras;
        let mut req = v1::CreateSessionRequest {
            instruction: "  ".into(),
            ..Default::default()
        };
        assert_eq!(
            session_from_proto(&req, &cams).unwrap_err().to_string(),
            "instruction: must not be empty"
        );
        req.instruction = "stack the blocks".into();
        // The wire only decodes: an unknown hypothesis number is named by its index; the
        // set itself and the ranges are FareSettings::validate's (fare-controller).
        req.fare = Some(v1::FareSettings {
            hypotheses: vec![1, 9],
            ..Default::default()
        });
        assert_eq!(
            session_from_proto(&req, &cams).unwrap_err().to_string(),
            "fare.hypotheses[1]: unknown hypothesis 9"
        );
        req.fare = Some(v1::FareSettings {
            hypotheses: vec![v1::Hypothesis::Prefix as i32],
            epsilon_p: Some(-0.1),
            ..Default::default()
        });
        let o = session_from_proto(&req, &cams).unwrap().fare;
        assert_eq!(
            (o.hypotheses, o.epsilon_p),
            (Some(vec![HypothesisKind::Prefix]), Some(-0.1))
        );
        req.fare = None;
        req.goal = Some(v1::Keyframe {
            views: vec![rgb(8, 10, 0), rgb(4, 6, 0)],
            capture_time_s: 0.0,
        });
        assert_eq!(
            session_from_proto(&req, &cams).unwrap_err().to_string(),
            "goal.views[1].width: expected 5, got 6"
        );
        req.goal = Some(keyframe(0.0));
        req.fare = Some(v1::FareSettings {
            hypotheses: vec![1, 3],
            lambda_c: Some(1.0),
            ..Default::default()
        });
        let s = session_from_proto(&req, &cams).unwrap();
        assert_eq!(s.instruction, "stack the blocks");
        assert!(s.goal.is_some());
        assert_eq!(
            s.fare.hypotheses,
            Some(vec![HypothesisKind::Continue, HypothesisKind::Reset])
        );
        assert_eq!(fare_to_proto(&s.fare).hypotheses, vec![1, 3]);
    }

    #[test]
    fn decision_record_round_trips_to_wire() {
        let mut d = DecisionRecord::continue_only("client", vec![SkipReason::BudgetSpent]);
        d.progress = Some(0.25);
        d.choice = HypothesisKind::Prefix;
        d.hypotheses.push(HypothesisScore {
            hypothesis: HypothesisKind::Prefix,
            predicted_progress: None,
            visual_discrepancy: Some(0.1),
            motion: 0.2,
            score: -0.2,
            kept_chunks: 3,
            progress_term: None,
            visual_term: Some(-0.2),
            motion_term: Some(0.0),
        });
        d.choice_basis = ChoiceBasis::Verified;
        d.score_terms = Some(ScoreTerms {
            progress: TermStatus::Unavailable,
            visual: TermStatus::Active,
            motion: TermStatus::Active,
        });
        d.anchor_candidates.push(AnchorCandidate {
            index: 1,
            distance: None,
            within_threshold: false,
            step: 1,
            progress: Some(0.2),
            status: CandidateStatus::TooRecent,
        });
        let w = v1::DecisionRecord::from(&d);
        assert_eq!(w.choice, v1::Hypothesis::Prefix as i32);
        assert_eq!(w.skip_reasons, vec![v1::SkipReason::BudgetSpent as i32]);
        assert_eq!(w.hypotheses[0].kept_chunks, 3);
        assert_eq!(w.hypotheses[0].visual_term, Some(-0.2));
        assert_eq!(w.progress, Some(0.25));
        assert_eq!(w.choice_basis, v1::ChoiceBasis::Verified as i32);
        assert_eq!(
            w.score_terms.unwrap().progress,
            v1::TermStatus::Unavailable as i32
        );
        assert_eq!(
            w.anchor_candidates[0].status,
            v1::CandidateStatus::TooRecent as i32
        );
        assert_eq!(w.anchor_candidates[0].distance, None);
    }

    #[test]
    fn open_choice_overrides_round_trip_and_bad_enums_name_the_field() {
        let wire = v1::FareSettings {
            cooldown_steps: Some(2),
            budget_without_trigger: Some(true),
            counter_policy: v1::CounterPolicy::Keep as i32,
            peak_policy: v1::PeakPolicy::Keep as i32,
            prefix_progress: v1::PrefixProgressPolicy::PrefixProgressRollBackToAnchor as i32,
            reset_progress: v1::ResetProgressPolicy::ResetProgressZero as i32,
            displacement: v1::DisplacementMeasure::PathLength as i32,
            gripper: v1::GripperMeasure::TotalVariation as i32,
            reference_observations: Some(3),
            history_capacity: Some(8),
            view_downscale: Some(2),
            ..Default::default()
        };
        let o = fare_from_proto(&wire, "fare").unwrap();
        assert_eq!(o.counter_policy, Some(CounterPolicy::Keep));
        assert_eq!(
            o.prefix_progress,
            Some(PrefixProgressPolicy::RollBackToAnchor)
        );
        assert_eq!(o.reset_progress, Some(ResetProgressPolicy::Zero));
        assert_eq!(o.displacement, Some(DisplacementMeasure::PathLength));
        assert_eq!(o.gripper, Some(GripperMeasure::TotalVariation));
        assert_eq!(o.view_downscale, Some(2));
        assert_eq!(fare_to_proto(&o), wire);
        // UNSPECIFIED keeps the server's setting.
        let o = fare_from_proto(&v1::FareSettings::default(), "fare").unwrap();
        assert_eq!((o.counter_policy, o.gripper), (None, None));
        let bad = v1::FareSettings {
            peak_policy: 9,
            ..Default::default()
        };
        assert_eq!(
            fare_from_proto(&bad, "fare").unwrap_err().to_string(),
            "fare.peak_policy: unknown enum value 9"
        );
    }
}
