//! Raw bytes as one view's data: byte 0 picks the encoding (PNG, JPEG, RGB8), the rest is
//! the payload, decoded against a 32x24 camera. `decode_image` must never panic, must stay
//! within its memory limit (libFuzzer's -rss_limit_mb / -malloc_limit_mb catch a bomb), and
//! anything it accepts has the camera's size.
#![no_main]

use fare_proto::convert::decode_image;
use fare_proto::domain::CameraSpec;
use fare_proto::v1;
use libfuzzer_sys::fuzz_target;

const W: u32 = 32;
const H: u32 = 24;

fuzz_target!(|data: &[u8]| {
    let Some((&selector, payload)) = data.split_first() else {
        return;
    };
    let encoding = match selector % 3 {
        0 => v1::ImageEncoding::Png,
        1 => v1::ImageEncoding::Jpeg,
        _ => v1::ImageEncoding::Rgb8,
    };
    let cam = CameraSpec {
        name: "cam_high".into(),
        height: H,
        width: W,
    };
    let img = v1::Image {
        width: W,
        height: H,
        encoding: encoding as i32,
        data: payload.to_vec(),
    };
    match decode_image(&img, &cam, "x") {
        Ok(rgb) => assert_eq!(rgb.dimensions(), (W, H)),
        Err(e) => assert!(e.field.starts_with("x."), "{e}"),
    }
});
