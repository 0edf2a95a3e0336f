//! Decoding a decompression bomb must not allocate what it inflates to. A counting global
//! allocator measures the peak of live heap bytes during each decode. This binary holds a
//! single test so that nothing else allocates concurrently.

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use fare_proto::convert::{decode_alloc_limit, decode_image};
use fare_proto::v1;
use image::ImageFormat;
use support::*;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = LIVE.fetch_add(layout.size(), Ordering::SeqCst) + layout.size();
            PEAK.fetch_max(now, Ordering::SeqCst);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Peak live heap bytes above the level at the start of `f`.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let base = LIVE.load(Ordering::SeqCst);
    PEAK.store(base, Ordering::SeqCst);
    let out = f();
    (out, PEAK.load(Ordering::SeqCst) - base)
}

#[test]
fn bombs_are_refused_or_ignored_without_the_allocation() {
    // A camera-sized view: the bomb chunk fits its limit, so the profile does get inflated
    // (up to the limit).
    const W: u32 = 640;
    const H: u32 = 480;
    let png = encode(&picture(W, H), ImageFormat::Png);
    let cam = camera(W, H);
    // The input itself is copied once by the JPEG/PNG readers at most; everything beyond
    // the limit would be the bomb.
    let budget = |input: usize| 2 * input + decode_alloc_limit(W, H) as usize;
    for (name, extra, refused) in [
        ("iCCP", iccp_chunk(BOMB_BYTES), true),
        ("zTXt", ztxt_chunk(BOMB_BYTES), false),
        ("iTXt", itxt_chunk(BOMB_BYTES), false),
    ] {
        let img = wire(
            insert_after_ihdr(&png, &extra),
            v1::ImageEncoding::Png,
            W,
            H,
        );
        let input = img.data.len();
        let (result, peak) = peak_during(|| decode_image(&img, &cam, "x"));
        eprintln!(
            "{name}: {input}-byte PNG, peak {peak} bytes, ok = {}",
            result.is_ok()
        );
        assert_eq!(result.is_err(), refused, "{name}: {result:?}");
        assert!(
            peak < budget(input),
            "{name}: decoding a {input}-byte PNG peaked at {peak} bytes (budget {})",
            budget(input)
        );
    }
}
