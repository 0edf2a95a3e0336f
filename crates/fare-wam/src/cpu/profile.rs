//! Opt-in time accounting per kernel kind (`FARE_WAM_PROFILE=1`), for the benchmark's
//! breakdown; off by default and then costs one relaxed load per kernel call.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::Instant;

/// What a timed span was spent on: the kernel kinds, then whole passes by mode (which
/// overlap the kernels they run).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Linear layers (projections, FFN).
    Linear,
    /// Self-attention over the cache.
    Attention,
    /// Cross-attention to the text.
    CrossAttention,
    /// Layer and RMS norms, modulation.
    Norms,
    /// Rotary position embeddings.
    Rope,
    /// Everything else (activations).
    Other,
    /// Packing K/V for the cache.
    KvPacking,
    /// A whole video pass.
    VideoPass,
    /// A whole action pass.
    ActionPass,
}

impl Kind {
    /// The kernel kinds, in report order.
    pub const KERNELS: [Kind; 7] = [
        Kind::Linear,
        Kind::Attention,
        Kind::CrossAttention,
        Kind::Norms,
        Kind::Rope,
        Kind::Other,
        Kind::KvPacking,
    ];

    /// Its name in the benchmark's breakdown.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Linear => "linear",
            Kind::Attention => "attention",
            Kind::CrossAttention => "cross-attention",
            Kind::Norms => "norms",
            Kind::Rope => "rope",
            Kind::Other => "other",
            Kind::KvPacking => "kv packing",
            Kind::VideoPass => "video passes",
            Kind::ActionPass => "action passes",
        }
    }
}

static TOTALS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];
static ON: OnceLock<AtomicBool> = OnceLock::new();

fn on() -> bool {
    ON.get_or_init(|| AtomicBool::new(std::env::var_os("FARE_WAM_PROFILE").is_some()))
        .load(Ordering::Relaxed)
}

/// Times `f` under kind `k` when profiling is on.
#[inline]
pub(crate) fn time<R>(k: Kind, f: impl FnOnce() -> R) -> R {
    if !on() {
        return f();
    }
    let t = Instant::now();
    let r = f();
    TOTALS[k as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    r
}

static FLOPS: [AtomicU64; 2] = [const { AtomicU64::new(0) }; 2];

/// What executed FLOPs are counted under.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Flops {
    /// Linear layers.
    Linear,
    /// Attention (self and cross).
    Attention,
}

/// Counts floating-point operations of `kind`; always on.
#[inline]
pub(crate) fn flops(kind: Flops, n: u64) {
    FLOPS[kind as usize].fetch_add(n, Ordering::Relaxed);
}

/// (linear, attention) FLOPs executed since the last call, and resets them.
pub fn take_flops() -> (u64, u64) {
    (
        FLOPS[0].swap(0, Ordering::Relaxed),
        FLOPS[1].swap(0, Ordering::Relaxed),
    )
}

/// Accumulated seconds per kind since the last call, and resets them; then the seconds
/// spent in whole video passes and whole action passes.
pub fn take() -> (Vec<(&'static str, f64)>, [f64; 2]) {
    let secs = |k: Kind| TOTALS[k as usize].swap(0, Ordering::Relaxed) as f64 * 1e-9;
    let kinds = Kind::KERNELS.iter().map(|&k| (k.name(), secs(k))).collect();
    (kinds, [secs(Kind::VideoPass), secs(Kind::ActionPass)])
}
