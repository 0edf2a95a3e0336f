//! Hand-made hostile images for the decode-limit tests: PNG chunk surgery and a tiny DEFLATE
//! writer that makes streams of any inflated size (no compressor needed).

#![allow(dead_code)] // each test binary uses a different subset

use std::io::Cursor;

use fare_proto::domain::CameraSpec;
use fare_proto::v1;
use image::{ImageFormat, RgbImage};

/// The camera the tests decode against.
pub fn camera(width: u32, height: u32) -> CameraSpec {
    CameraSpec {
        name: "cam_high".into(),
        height,
        width,
    }
}

/// A wire image of the given encoding and declared size.
pub fn wire(data: Vec<u8>, encoding: v1::ImageEncoding, width: u32, height: u32) -> v1::Image {
    v1::Image {
        width,
        height,
        encoding: encoding as i32,
        data,
    }
}

/// A noisy test picture (so that JPEG scans carry real entropy-coded data).
pub fn picture(width: u32, height: u32) -> RgbImage {
    let mut state = 0x2545_f491_u32;
    RgbImage::from_fn(width, height, |x, y| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let n = (state & 0x3f) as u8;
        image::Rgb([(x * 7) as u8 ^ n, (y * 11) as u8 ^ n, ((x + y) * 3) as u8])
    })
}

/// `img` encoded in `format`.
pub fn encode(img: &RgbImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), format)
        .expect("encode");
    out
}

/// CRC-32 (ISO-HDLC, as PNG uses), bit by bit.
pub fn crc32(parts: &[&[u8]]) -> u32 {
    let mut crc = 0xFFFF_FFFF_u32;
    for part in parts {
        for &b in *part {
            crc ^= u32::from(b);
            for _ in 0..8 {
                let mask = (crc & 1).wrapping_neg();
                crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
            }
        }
    }
    !crc
}

/// One PNG chunk: length, type, data, CRC.
pub fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + 12);
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    out.extend_from_slice(&crc32(&[kind, data]).to_be_bytes());
    out
}

/// Offset just past the IHDR chunk (signature 8 + IHDR 25).
pub const AFTER_IHDR: usize = 33;

/// `png` with `extra` spliced in right after IHDR.
pub fn insert_after_ihdr(png: &[u8], extra: &[u8]) -> Vec<u8> {
    assert_eq!(&png[12..16], b"IHDR");
    let mut out = png[..AFTER_IHDR].to_vec();
    out.extend_from_slice(extra);
    out.extend_from_slice(&png[AFTER_IHDR..]);
    out
}

/// `png` with its IHDR claiming `width` x `height` (CRC fixed up).
pub fn with_header_size(png: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = png.to_vec();
    out[16..20].copy_from_slice(&width.to_be_bytes());
    out[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32(&[&out[12..29]]);
    out[29..33].copy_from_slice(&crc.to_be_bytes());
    out
}

/// LSB-first bit writer, as DEFLATE packs its bits.
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn new() -> Self {
        Bits {
            out: Vec::new(),
            acc: 0,
            n: 0,
        }
    }

    /// `nbits` bits of `value`, least significant first (header fields, extra bits).
    fn value(&mut self, value: u64, nbits: u32) {
        self.acc |= value << self.n;
        self.n += nbits;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    /// A Huffman code, most significant bit first.
    fn code(&mut self, code: u32, nbits: u32) {
        let reversed = code.reverse_bits() >> (32 - nbits);
        self.value(u64::from(reversed), nbits);
    }

    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// A zlib stream that inflates to `1 + 258 * matches` zero bytes: one fixed-Huffman block
/// with a literal 0 and then `matches` copies of (length 258, distance 1), 13 bits each.
pub fn zlib_zeros(matches: usize) -> Vec<u8> {
    let mut bits = Bits::new();
    bits.value(1, 1); // BFINAL
    bits.value(1, 2); // BTYPE = fixed Huffman
    bits.code(0x30, 8); // literal 0
    for _ in 0..matches {
        bits.code(0b1100_0101, 8); // length symbol 285: 258, no extra bits
        bits.code(0, 5); // distance symbol 0: 1
    }
    bits.code(0, 7); // end of block (256)
    let mut out = vec![0x78, 0x01];
    out.extend(bits.finish());
    let total = 1 + 258 * matches as u64;
    let adler = ((total % 65_521) << 16) | 1;
    out.extend_from_slice(&(adler as u32).to_be_bytes());
    out
}

/// Matches of [`zlib_zeros`] that inflate to at least `bytes`.
pub fn matches_for(bytes: usize) -> usize {
    bytes.div_ceil(258)
}

/// An `iCCP` chunk whose profile inflates to at least `bytes` zero bytes.
pub fn iccp_chunk(bytes: usize) -> Vec<u8> {
    let mut data = b"bomb\0\0".to_vec(); // profile name, NUL, compression method 0
    data.extend(zlib_zeros(matches_for(bytes)));
    chunk(b"iCCP", &data)
}

/// A `zTXt` chunk whose text inflates to at least `bytes` zero bytes.
pub fn ztxt_chunk(bytes: usize) -> Vec<u8> {
    let mut data = b"Comment\0\0".to_vec(); // keyword, NUL, compression method 0
    data.extend(zlib_zeros(matches_for(bytes)));
    chunk(b"zTXt", &data)
}

/// An `iTXt` chunk (compressed) whose text inflates to at least `bytes` zero bytes.
pub fn itxt_chunk(bytes: usize) -> Vec<u8> {
    // keyword NUL, compression flag 1, method 0, language tag NUL, translated keyword NUL
    let mut data = b"Comment\0\x01\0\0\0".to_vec();
    data.extend(zlib_zeros(matches_for(bytes)));
    chunk(b"iTXt", &data)
}

/// 256 MiB, the size of the bomb the issue found.
pub const BOMB_BYTES: usize = 256 << 20;
