//! Tests of `convert::images`: PNG and JPEG decode, and their sizes must match the message.

use std::io::Cursor;

use image::{ImageFormat, RgbImage};

use super::spec;
use crate::convert::decode_image;
use crate::v1;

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
