//! Which instruction set the kernels run on: detected once at run time, capped by an
//! environment variable for debugging and comparisons.

use std::sync::OnceLock;

/// Environment variable that caps the instruction set: `scalar`, `avx2` or `avx512`. A cap the
/// CPU does not support falls back to the best supported set below it; unknown values are ignored.
pub const ISA_ENV_VAR: &str = "FARE_KERNELS_ISA";

/// An instruction set the kernels are compiled for. Every kernel exists for each; results are
/// deterministic for one instruction set but may differ in the last bits between them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable Rust, one lane, no fused multiply-add: always compiled and tested.
    Scalar,
    /// x86-64 AVX2 with FMA, 8 lanes.
    Avx2,
    /// x86-64 AVX-512F, 16 lanes.
    Avx512,
}

impl Isa {
    /// All instruction sets, slowest first.
    pub const ALL: [Isa; 3] = [Isa::Scalar, Isa::Avx2, Isa::Avx512];

    /// Whether this CPU can run the kernels built for `self`.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx2")
                    && is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The instruction set every public kernel uses: the best one this CPU supports, capped by
    /// [`ISA_ENV_VAR`] when that is set. Detected on first use and fixed for the process, so
    /// results never change between calls. (Each kernel reads it once per call, on the calling
    /// thread; only this crate's own unit tests can pin another one for a thread, to run the
    /// public kernels on every instruction set.)
    pub fn active() -> Isa {
        #[cfg(test)]
        if let Some(isa) = PINNED.with(std::cell::Cell::get) {
            return isa;
        }
        static ACTIVE: OnceLock<Isa> = OnceLock::new();
        *ACTIVE.get_or_init(|| {
            let cap = std::env::var(ISA_ENV_VAR)
                .ok()
                .and_then(|v| Isa::parse(&v))
                .unwrap_or(Isa::Avx512);
            Isa::ALL
                .into_iter()
                .rev()
                .find(|isa| *isa <= cap && isa.is_supported())
                .unwrap_or(Isa::Scalar)
        })
    }

    /// Runs `f` with [`Isa::active`] returning `self` on this thread (for this crate's tests).
    #[cfg(test)]
    pub(crate) fn pinned<R>(self, f: impl FnOnce() -> R) -> R {
        let old = PINNED.with(|p| p.replace(Some(self)));
        let r = f();
        PINNED.with(|p| p.set(old));
        r
    }

    /// The supported instruction sets (for tests and benchmarks that compare them).
    pub fn supported() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    /// Parses `scalar`, `avx2` or `avx512` (case-insensitive).
    pub fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "scalar" => Some(Isa::Scalar),
            "avx2" => Some(Isa::Avx2),
            "avx512" => Some(Isa::Avx512),
            _ => None,
        }
    }

    /// The name [`Isa::parse`] accepts.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

#[cfg(test)]
thread_local! {
    /// The calling thread's instruction set while a test runs [`Isa::pinned`].
    static PINNED: std::cell::Cell<Option<Isa>> = const { std::cell::Cell::new(None) };
}
