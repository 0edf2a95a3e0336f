//! One image view from the wire: raw RGB8, JPEG or PNG, decoded and checked against the
//! camera it must come from (or, for a view of any size, against the side limit), under
//! decoder limits that refuse decompression bombs and truncated streams before allocating;
//! and a decoded image back to a raw RGB8 wire image.

use std::io::Cursor;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits, RgbImage};

use super::Result;
use crate::domain::{CameraSpec, FieldError};
use crate::v1;

/// Bytes per pixel of raw RGB8.
const RGB8_CHANNELS: usize = 3;

/// Largest side of a view accepted at a size other than its camera's
/// ([`ObservationSpec::any_view_size`](crate::domain::ObservationSpec::any_view_size)).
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

/// One decoded image as a raw RGB8 wire image.
pub fn rgb8_to_proto(img: &RgbImage) -> v1::Image {
    v1::Image {
        width: img.width(),
        height: img.height(),
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: img.as_raw().clone(),
    }
}
