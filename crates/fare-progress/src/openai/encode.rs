//! Views → JPEG data URLs, downscaled to fit GRM's image budget, with a bounded cache keyed
//! by a 128-bit hash of the pixels. Images that repeat within an episode (the reference
//! start in every request, BEFORE = the previous AFTER, a hypothesis' BEFORE = o_t) are
//! therefore sent as the very same bytes, which lets vLLM's prefix cache hit.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use base64::Engine as _;
use image::{Rgb, RgbImage};
use jpeg_encoder::{ColorType, Encoder, SamplingFactor};
use xxhash_rust::xxh3::Xxh3;

use crate::error::ProgressError;
use crate::imaging::resize_triangle;

/// The data-URL prefix of a base64 JPEG.
pub const JPEG_DATA_URL_PREFIX: &str = "data:image/jpeg;base64,";

/// The largest size with the aspect ratio of `(w, h)` that fits in `(max_w, max_h)`; the
/// size itself when it already fits (images are never upscaled). Sides are rounded down, so
/// the result never exceeds the bounds, and are at least 1.
pub fn fit_within(w: u32, h: u32, max_w: u32, max_h: u32) -> (u32, u32) {
    if w <= max_w && h <= max_h {
        return (w, h);
    }
    // Compare max_w/w with max_h/h without floats: the tighter bound wins.
    if u64::from(max_w) * u64::from(h) <= u64::from(max_h) * u64::from(w) {
        let nh = (u64::from(h) * u64::from(max_w) / u64::from(w)).max(1);
        (max_w, nh as u32)
    } else {
        let nw = (u64::from(w) * u64::from(max_h) / u64::from(h)).max(1);
        (nw as u32, max_h)
    }
}

/// Encode one view: downscale to fit `(max_w, max_h)` (triangle filter), baseline JPEG at
/// `quality` with 4:2:0 chroma subsampling (what cameras and PIL produce by default),
/// base64, data URL. Deterministic: equal pixels give equal bytes.
///
/// The JPEG encoder is the `jpeg-encoder` crate (AVX2 where the CPU has it): about 4× faster
/// than `image`'s own encoder at this size, which keeps the per-estimate overhead small.
pub fn encode_data_url(
    img: &RgbImage,
    max_w: u32,
    max_h: u32,
    quality: u8,
) -> Result<String, ProgressError> {
    let (w, h) = fit_within(img.width(), img.height(), max_w, max_h);
    let resized;
    let src = if (w, h) == img.dimensions() {
        img
    } else {
        resized = resize_triangle(img, w, h);
        &resized
    };
    let too_big = || ProgressError::Encode {
        detail: format!("{w}x{h} exceeds the JPEG limit of 65535 per side"),
    };
    let (jw, jh) = (
        u16::try_from(w).map_err(|_| too_big())?,
        u16::try_from(h).map_err(|_| too_big())?,
    );
    let mut jpeg = Vec::with_capacity(src.as_raw().len() / 8);
    let mut encoder = Encoder::new(&mut jpeg, quality);
    encoder.set_sampling_factor(SamplingFactor::R_4_2_0);
    encoder
        .encode(src.as_raw(), jw, jh, ColorType::Rgb)
        .map_err(|e| ProgressError::Encode {
            detail: e.to_string(),
        })?;
    let engine = base64::engine::general_purpose::STANDARD;
    let mut url = String::with_capacity(JPEG_DATA_URL_PREFIX.len() + jpeg.len() * 4 / 3 + 4);
    url.push_str(JPEG_DATA_URL_PREFIX);
    engine.encode_string(&jpeg, &mut url);
    Ok(url)
}

/// A 128-bit content key of an image (dimensions + pixels).
pub fn image_key(img: &RgbImage) -> u128 {
    let mut h = Xxh3::new();
    h.update(&img.width().to_le_bytes());
    h.update(&img.height().to_le_bytes());
    h.update(img.as_raw());
    h.digest128()
}

/// A view to encode: one image of an observation's shared view list.
#[derive(Debug, Clone)]
pub(crate) struct ViewRef {
    pub views: Arc<[RgbImage]>,
    pub index: usize,
}

impl ViewRef {
    fn image(&self) -> &RgbImage {
        &self.views[self.index]
    }
}

#[derive(Debug)]
struct Entry {
    url: Arc<str>,
    last_used: u64,
}

#[derive(Debug, Default)]
struct Lru {
    map: HashMap<u128, Entry>,
    tick: u64,
}

/// The encoder with its cache; shared by all sessions of one backend.
#[derive(Debug)]
pub(crate) struct ImageEncoder {
    max_w: u32,
    max_h: u32,
    quality: u8,
    capacity: usize,
    cache: Mutex<Lru>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl ImageEncoder {
    pub fn new(max_w: u32, max_h: u32, quality: u8, capacity: usize) -> Self {
        ImageEncoder {
            max_w,
            max_h,
            quality,
            capacity: capacity.max(1),
            cache: Mutex::new(Lru::default()),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Lru> {
        // The cache holds only finished entries; poisoning cannot leave one half-written.
        self.cache.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The size a `(w, h)` view is sent at.
    pub fn target_size(&self, w: u32, h: u32) -> (u32, u32) {
        fit_within(w, h, self.max_w, self.max_h)
    }

    /// (hits, misses) so far: a miss is one JPEG encode.
    pub fn counts(&self) -> (u64, u64) {
        (
            self.hits.load(Ordering::Relaxed),
            self.misses.load(Ordering::Relaxed),
        )
    }

    fn lookup(&self, key: u128) -> Option<Arc<str>> {
        let mut lru = self.lock();
        lru.tick += 1;
        let tick = lru.tick;
        lru.map.get_mut(&key).map(|e| {
            e.last_used = tick;
            e.url.clone()
        })
    }

    fn insert(&self, key: u128, url: Arc<str>) {
        let mut lru = self.lock();
        lru.tick += 1;
        let tick = lru.tick;
        if !lru.map.contains_key(&key) && lru.map.len() >= self.capacity {
            if let Some(oldest) = lru
                .map
                .iter()
                .min_by_key(|(_, e)| e.last_used)
                .map(|(k, _)| *k)
            {
                lru.map.remove(&oldest);
            }
        }
        lru.map.insert(
            key,
            Entry {
                url,
                last_used: tick,
            },
        );
    }

    /// Data URLs for `views`, in order. Cache misses are encoded concurrently on the
    /// blocking pool (JPEG encoding is CPU work that must not stall the async runtime);
    /// an image that appears twice in one call is encoded once.
    pub async fn data_urls(&self, views: &[ViewRef]) -> Result<Vec<Arc<str>>, ProgressError> {
        let keys: Vec<u128> = views.iter().map(|v| image_key(v.image())).collect();
        let mut urls: Vec<Option<Arc<str>>> = keys.iter().map(|&k| self.lookup(k)).collect();
        let mut jobs = Vec::new();
        for (i, key) in keys.iter().enumerate() {
            if urls[i].is_some() {
                self.hits.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            if jobs.iter().any(|(k, _)| k == key) {
                self.hits.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            self.misses.fetch_add(1, Ordering::Relaxed);
            let view = views[i].clone();
            let (max_w, max_h, q) = (self.max_w, self.max_h, self.quality);
            let job =
                tokio::task::spawn_blocking(move || encode_data_url(view.image(), max_w, max_h, q));
            jobs.push((*key, job));
        }
        for (key, job) in jobs {
            let url: Arc<str> = job
                .await
                .map_err(|e| ProgressError::Internal {
                    detail: e.to_string(),
                })??
                .into();
            self.insert(key, url.clone());
            for (i, k) in keys.iter().enumerate() {
                if *k == key {
                    urls[i] = Some(url.clone());
                }
            }
        }
        urls.into_iter()
            .map(|u| {
                u.ok_or_else(|| ProgressError::Internal {
                    detail: "an image was neither cached nor encoded".into(),
                })
            })
            .collect()
    }

    /// The data URL of a blank `(w, h)` image of colour `rgb`, through the same cache.
    pub fn placeholder(&self, w: u32, h: u32, rgb: [u8; 3]) -> Result<Arc<str>, ProgressError> {
        let img = RgbImage::from_pixel(w, h, Rgb(rgb));
        let key = image_key(&img);
        if let Some(url) = self.lookup(key) {
            self.hits.fetch_add(1, Ordering::Relaxed);
            return Ok(url);
        }
        self.misses.fetch_add(1, Ordering::Relaxed);
        let url: Arc<str> = encode_data_url(&img, self.max_w, self.max_h, self.quality)?.into();
        self.insert(key, url.clone());
        Ok(url)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(url: &str) -> RgbImage {
        let b64 = url.strip_prefix(JPEG_DATA_URL_PREFIX).unwrap();
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(b64)
            .unwrap();
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
            .unwrap()
            .to_rgb8()
    }

    #[test]
    fn fit() {
        assert_eq!(fit_within(320, 256, 320, 240), (300, 240));
        assert_eq!(fit_within(160, 128, 320, 240), (160, 128));
        assert_eq!(fit_within(640, 480, 320, 240), (320, 240));
        assert_eq!(fit_within(1000, 10, 320, 240), (320, 3));
        assert_eq!(fit_within(10, 10_000, 320, 240), (1, 240));
    }

    #[test]
    fn encodes_a_decodable_bounded_jpeg() {
        let img = RgbImage::from_fn(320, 256, |x, y| Rgb([(x % 256) as u8, (y % 256) as u8, 90]));
        let url = encode_data_url(&img, 320, 240, 90).unwrap();
        let back = decode(&url);
        assert_eq!(back.dimensions(), (300, 240));
        // Same pixels, same bytes.
        assert_eq!(url, encode_data_url(&img.clone(), 320, 240, 90).unwrap());
    }

    #[tokio::test]
    async fn cache_hits_dedupes_and_evicts() {
        let enc = ImageEncoder::new(320, 240, 80, 2);
        let mk = |v: u8| RgbImage::from_pixel(16, 16, Rgb([v, v, v]));
        let views: Arc<[RgbImage]> = vec![mk(1), mk(2), mk(1), mk(3)].into();
        let r = |i| ViewRef {
            views: views.clone(),
            index: i,
        };
        let urls = enc.data_urls(&[r(0), r(1), r(2)]).await.unwrap();
        assert_eq!(urls[0], urls[2]);
        assert_ne!(urls[0], urls[1]);
        assert_eq!(enc.counts(), (1, 2));
        let again = enc.data_urls(&[r(1)]).await.unwrap();
        assert!(Arc::ptr_eq(&again[0], &urls[1]));
        assert_eq!(enc.counts(), (2, 2));
        // Capacity 2: adding image 3 evicts the least recently used (image 1).
        enc.data_urls(&[r(3)]).await.unwrap();
        enc.data_urls(&[r(0)]).await.unwrap();
        assert_eq!(enc.counts(), (2, 4));
        let p1 = enc.placeholder(8, 8, [255, 255, 255]).unwrap();
        let p2 = enc.placeholder(8, 8, [255, 255, 255]).unwrap();
        assert!(Arc::ptr_eq(&p1, &p2));
        assert_eq!(decode(&p1).dimensions(), (8, 8));
    }
}
