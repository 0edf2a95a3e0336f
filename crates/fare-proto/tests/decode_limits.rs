//! Hostile compressed views: decompression bombs, huge headers and truncated
//! streams are refused with a FieldError naming the view's `data`, and well-formed images
//! with ordinary metadata still decode.

mod support;

use fare_proto::convert::{decode_alloc_limit, decode_image, observation_from_proto};
use fare_proto::domain::{ObservationKind, ObservationSpec};
use fare_proto::v1;
use image::ImageFormat;
use support::*;

const W: u32 = 64;
const H: u32 = 48;
/// A camera-sized view for the bombs: its decode limit (4.7 MB) holds the 1.7 MB bomb
/// chunk itself, so the limit trips while inflating the profile, as in the issue.
const BW: u32 = 640;
const BH: u32 = 480;

fn png() -> Vec<u8> {
    encode(&picture(W, H), ImageFormat::Png)
}

fn jpeg() -> Vec<u8> {
    encode(&picture(W, H), ImageFormat::Jpeg)
}

fn decode(data: Vec<u8>, enc: v1::ImageEncoding) -> Result<image::RgbImage, String> {
    decode_image(&wire(data, enc, W, H), &camera(W, H), "goal.views[0]").map_err(|e| {
        assert_eq!(e.field, "goal.views[0].data", "{e}");
        e.message
    })
}

#[test]
fn the_limit_is_a_few_times_the_view() {
    assert_eq!(decode_alloc_limit(W, H), 64 * 48 * 3 * 4 + (1 << 20));
    assert_eq!(decode_alloc_limit(u32::MAX, u32::MAX), u64::MAX);
}

fn big_png() -> Vec<u8> {
    encode(&picture(BW, BH), ImageFormat::Png)
}

fn decode_big(data: Vec<u8>) -> Result<image::RgbImage, String> {
    let img = wire(data, v1::ImageEncoding::Png, BW, BH);
    decode_image(&img, &camera(BW, BH), "observation.keyframes[0].views[0]").map_err(|e| {
        assert_eq!(e.field, "observation.keyframes[0].views[0].data", "{e}");
        e.message
    })
}

#[test]
fn a_png_whose_icc_profile_inflates_to_256_mib_is_refused() {
    let bomb = insert_after_ihdr(&big_png(), &iccp_chunk(BOMB_BYTES));
    let e = decode_big(bomb).unwrap_err();
    assert!(e.contains("iCCP"), "{e}");
    assert!(e.contains(&decode_alloc_limit(BW, BH).to_string()), "{e}");
    // On a small view the bomb chunk alone is over the limit: refused while reading it.
    let bomb = insert_after_ihdr(&png(), &iccp_chunk(BOMB_BYTES));
    let e = decode(bomb, v1::ImageEncoding::Png).unwrap_err();
    assert!(e.contains("exceeds the decode limits"), "{e}");
}

#[test]
fn an_ordinary_icc_profile_still_decodes() {
    // 64 KiB inflated: far above a real sRGB profile (3 KiB), far below the limit.
    let png = insert_after_ihdr(&png(), &iccp_chunk(64 << 10));
    assert_eq!(decode(png, v1::ImageEncoding::Png).unwrap(), picture(W, H));
    let png = insert_after_ihdr(&big_png(), &iccp_chunk(1 << 20));
    assert_eq!(decode_big(png).unwrap(), picture(BW, BH));
}

#[test]
fn text_chunk_bombs_are_never_inflated() {
    // zTXt / iTXt are not needed for pixels: they are kept compressed (or skipped), so a
    // bomb in them costs nothing and the image decodes (decode_memory.rs measures it).
    for extra in [ztxt_chunk(BOMB_BYTES), itxt_chunk(BOMB_BYTES)] {
        let png = insert_after_ihdr(&big_png(), &extra);
        assert_eq!(decode_big(png).unwrap(), picture(BW, BH));
    }
}

#[test]
fn a_png_header_claiming_60000_by_60000_is_refused() {
    let huge = with_header_size(&png(), 60_000, 60_000);
    let e = decode(huge, v1::ImageEncoding::Png).unwrap_err();
    assert!(e.contains("PNG"), "{e}");
    // Even where the message and the camera agree with the header, the limits hold: a
    // decoder allowed W x H never allocates for 60000 x 60000.
    let huge = with_header_size(&png(), 60_000, 60_000);
    let e = decode_image(
        &wire(huge, v1::ImageEncoding::Png, 60_000, 60_000),
        &camera(60_000, 60_000),
        "x",
    )
    .unwrap_err();
    assert_eq!(e.field, "x.data");
}

#[test]
fn a_jpeg_cut_in_half_is_refused() {
    let full = jpeg();
    assert!(decode(full.clone(), v1::ImageEncoding::Jpeg).is_ok());
    let half = full[..full.len() / 2].to_vec();
    let e = decode(half, v1::ImageEncoding::Jpeg).unwrap_err();
    assert!(e.contains("truncated"), "{e}");
}

#[test]
fn every_truncation_of_a_jpeg_or_png_is_refused() {
    for (data, enc) in [
        (jpeg(), v1::ImageEncoding::Jpeg),
        (png(), v1::ImageEncoding::Png),
    ] {
        for len in 0..data.len() {
            assert!(
                decode(data[..len].to_vec(), enc).is_err(),
                "{enc:?} cut to {len} of {} bytes was accepted",
                data.len()
            );
        }
    }
}

#[test]
fn bytes_after_the_jpeg_end_marker_are_refused() {
    let mut padded = jpeg();
    padded.extend_from_slice(&[0, 0, 0, 0]);
    let e = decode(padded, v1::ImageEncoding::Jpeg).unwrap_err();
    assert!(e.contains("FF D9"), "{e}");
}

#[test]
fn observation_keyframes_go_through_the_limits() {
    let spec = ObservationSpec {
        cameras: vec![camera(BW, BH)],
        keyframes_per_chunk: 1,
        actions_per_chunk: 1,
        action_channels: 1,
        any_view_size: false,
    };
    let bomb = insert_after_ihdr(&big_png(), &iccp_chunk(BOMB_BYTES));
    let obs = v1::Observation {
        keyframes: vec![v1::Keyframe {
            views: vec![wire(bomb, v1::ImageEncoding::Png, BW, BH)],
            capture_time_s: 0.0,
        }],
        ..Default::default()
    };
    let e =
        observation_from_proto(&obs, &spec, ObservationKind::Initial, "observation").unwrap_err();
    assert_eq!(e.field, "observation.keyframes[0].views[0].data");
}
