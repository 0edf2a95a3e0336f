//! The internal SIMD layer: one small vector trait, implemented for 16 lanes (AVX-512F),
//! 8 lanes (AVX2 + FMA) and 1 lane (portable scalar), so every kernel is written once.
//!
//! Kernels are `#[inline(always)] unsafe fn k<V: F32x>(..)`; the [`simd_entry!`] macro makes a
//! safe entry point per kernel that picks the instruction set and calls `k::<V>` from a function
//! compiled with the matching `#[target_feature]`, so the intrinsics inline into it.
//!
//! Lane-wise results never depend on where an element sits in a slice: tails are processed with
//! the same vector code on partial loads, so chunking work differently cannot change a value.

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

/// Widest vector, in lanes (AVX-512).
pub(crate) const MAX_LANES: usize = 16;

/// A vector of `LANES` f32 values. All methods are `unsafe`: the caller guarantees the CPU
/// supports the instruction set of the implementing type (the entry macro checks it), and
/// pointer methods need `LANES` (or `n`) readable/writable elements.
pub(crate) trait F32x: Copy {
    /// Number of lanes.
    const LANES: usize;
    /// All lanes `x`.
    unsafe fn splat(x: f32) -> Self;
    /// Loads `LANES` elements (no alignment needed).
    unsafe fn load(p: *const f32) -> Self;
    /// Loads `n < LANES` elements, the other lanes set to `fill`.
    unsafe fn load_partial(p: *const f32, n: usize, fill: f32) -> Self;
    /// Loads `LANES` bf16 values (their bit patterns, no alignment needed) widened to f32:
    /// exact, since every bf16 is an f32 with the low 16 mantissa bits zero.
    unsafe fn load_bf16(p: *const u16) -> Self;
    /// Stores `LANES` elements.
    unsafe fn store(self, p: *mut f32);
    /// Stores the first `n < LANES` lanes.
    unsafe fn store_partial(self, p: *mut f32, n: usize);
    unsafe fn add(self, o: Self) -> Self;
    unsafe fn sub(self, o: Self) -> Self;
    unsafe fn mul(self, o: Self) -> Self;
    unsafe fn div(self, o: Self) -> Self;
    /// `self * b + c`, fused (one rounding) on AVX2/AVX-512, two roundings on scalar.
    unsafe fn mul_add(self, b: Self, c: Self) -> Self;
    /// `if self < o { self } else { o }` per lane: with a NaN in either operand, `o`.
    unsafe fn min(self, o: Self) -> Self;
    /// `if self > o { self } else { o }` per lane: with a NaN in either operand, `o`.
    unsafe fn max(self, o: Self) -> Self;
    /// Rounds to the nearest integer, ties to even.
    unsafe fn round(self) -> Self;
    /// `self * 2^n` for integer-valued `n` in `[-150, 129]` (overflow gives inf, underflow 0).
    unsafe fn scale_pow2(self, n: Self) -> Self;

    /// Transposes the `LANES x LANES` block whose row `r` starts at `rows[r] + offset` (LANES
    /// readable elements each) and stores its columns contiguously:
    /// `dst[x * LANES + r] = rows[r][offset + x]`.
    unsafe fn transpose_block(rows: &[*const f32], offset: usize, dst: *mut f32);

    /// Hints that the cache line holding `p` will be read soon: fetched into L2 (x86
    /// `prefetcht1`). Never faults, whatever `p` is; a no-op on the scalar path.
    #[inline(always)]
    unsafe fn prefetch_l2(p: *const f32) {
        let _ = p;
    }

    /// Sum of the lanes in lane order, in f64.
    #[inline(always)]
    unsafe fn hsum_f64(self) -> f64 {
        let mut buf = [0.0f32; MAX_LANES];
        // SAFETY: buf holds MAX_LANES >= LANES elements.
        unsafe { self.store(buf.as_mut_ptr()) };
        buf[..Self::LANES].iter().map(|&v| f64::from(v)).sum()
    }
}

/// An element type a packed operand may be stored in: `f32`, or `bf16` (half the bytes, widened
/// to f32 as it is loaded; the arithmetic stays f32).
pub(crate) trait Elem: Copy + Default + Send + Sync + 'static {
    /// Elements per cache line.
    const PER_LINE: usize;
    /// Loads `V::LANES` elements at `p` as f32.
    ///
    /// # Safety
    /// As [`F32x::load`]: `V`'s instruction set is available and `V::LANES` elements are
    /// readable at `p`.
    unsafe fn load<V: F32x>(p: *const Self) -> V;
    /// `x` in this type: itself, or rounded to the nearest bf16 (ties to even; NaN stays NaN).
    fn from_f32(x: f32) -> Self;
    /// `self` as f32 (exact).
    fn to_f32(self) -> f32;
}

impl Elem for f32 {
    const PER_LINE: usize = crate::aligned::LINE_F32;
    #[inline(always)]
    unsafe fn load<V: F32x>(p: *const f32) -> V {
        // SAFETY: forwarded.
        unsafe { V::load(p) }
    }
    #[inline(always)]
    fn from_f32(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
}

impl Elem for half::bf16 {
    const PER_LINE: usize = crate::aligned::CACHE_LINE / 2;
    #[inline(always)]
    unsafe fn load<V: F32x>(p: *const half::bf16) -> V {
        // SAFETY: forwarded; `bf16` is a transparent `u16` (its bit pattern).
        unsafe { V::load_bf16(p.cast::<u16>()) }
    }
    #[inline(always)]
    fn from_f32(x: f32) -> half::bf16 {
        half::bf16::from_f32(x)
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        // The same widening as `load_bf16`: the bits in the high half.
        f32::from_bits(u32::from(self.to_bits()) << 16)
    }
}

/// Lane-pair operations used by the interleaved RoPE (vectors of at least 2 lanes; the scalar
/// path rotates its pairs without them).
pub(crate) trait PairOps: F32x {
    /// Loads `LANES / 2` elements into the low half (the high half is unspecified).
    unsafe fn load_half(p: *const f32) -> Self;
    /// `[a0, a0, a1, a1, ..]` from the low half of the lanes.
    unsafe fn dup_low_pairs(self) -> Self;
    /// `[a1, a0, a3, a2, ..]`.
    unsafe fn swap_pairs(self) -> Self;
    /// Even lanes `self * b - c`, odd lanes `self * b + c`, fused.
    unsafe fn fmaddsub(self, b: Self, c: Self) -> Self;
}

/// The portable one-lane "vector".
#[derive(Clone, Copy)]
pub(crate) struct Scalar(pub f32);

impl F32x for Scalar {
    const LANES: usize = 1;
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Scalar(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: the caller guarantees one readable element.
        Scalar(unsafe { *p })
    }
    #[inline(always)]
    unsafe fn load_partial(_p: *const f32, _n: usize, fill: f32) -> Self {
        // n < LANES = 1, so no element is read.
        Scalar(fill)
    }
    #[inline(always)]
    unsafe fn load_bf16(p: *const u16) -> Self {
        // SAFETY: the caller guarantees one readable element.
        Scalar(f32::from_bits(u32::from(unsafe { *p }) << 16))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: the caller guarantees one writable element.
        unsafe { *p = self.0 }
    }
    #[inline(always)]
    unsafe fn store_partial(self, _p: *mut f32, _n: usize) {}
    #[inline(always)]
    unsafe fn add(self, o: Self) -> Self {
        Scalar(self.0 + o.0)
    }
    #[inline(always)]
    unsafe fn sub(self, o: Self) -> Self {
        Scalar(self.0 - o.0)
    }
    #[inline(always)]
    unsafe fn mul(self, o: Self) -> Self {
        Scalar(self.0 * o.0)
    }
    #[inline(always)]
    unsafe fn div(self, o: Self) -> Self {
        Scalar(self.0 / o.0)
    }
    #[inline(always)]
    unsafe fn mul_add(self, b: Self, c: Self) -> Self {
        Scalar(self.0 * b.0 + c.0)
    }
    #[inline(always)]
    unsafe fn min(self, o: Self) -> Self {
        if self.0 < o.0 {
            self
        } else {
            o
        }
    }
    #[inline(always)]
    unsafe fn max(self, o: Self) -> Self {
        if self.0 > o.0 {
            self
        } else {
            o
        }
    }
    #[inline(always)]
    unsafe fn round(self) -> Self {
        Scalar(self.0.round_ties_even())
    }
    #[inline(always)]
    unsafe fn transpose_block(rows: &[*const f32], offset: usize, dst: *mut f32) {
        // SAFETY: one readable element at rows[0] + offset, one writable at dst (contract).
        unsafe { *dst = *rows[0].add(offset) }
    }
    #[inline(always)]
    unsafe fn scale_pow2(self, n: Self) -> Self {
        // `as` saturates and maps NaN to 0; a NaN `n` only comes with a NaN `self`.
        let n = n.0 as i32;
        let n1 = n >> 1;
        let n2 = n - n1;
        Scalar(self.0 * pow2_bits(n1) * pow2_bits(n2))
    }
}

/// `2^n` for `n` in `[-126, 127]`, built from its exponent bits.
#[inline(always)]
pub(crate) fn pow2_bits(n: i32) -> f32 {
    f32::from_bits(((n + F32_EXP_BIAS) as u32) << F32_MANTISSA_BITS)
}

/// IEEE-754 single precision exponent bias.
pub(crate) const F32_EXP_BIAS: i32 = 127;
/// IEEE-754 single precision stored mantissa bits.
pub(crate) const F32_MANTISSA_BITS: u32 = 23;

/// Generates an entry point `$name(isa, args..)` for the generic kernel `$generic::<V>`:
/// AVX-512 and AVX2 variants are compiled with their `#[target_feature]`s; an unsupported `isa`
/// falls back to the best supported one below it, so the entry point is safe for any `isa`
/// (the `unsafe fn` form is for kernels that take raw pointers; its caller upholds their
/// contract).
macro_rules! simd_entry {
    ($(#[$meta:meta])* $vis:vis fn $name:ident ( $($arg:ident : $ty:ty),* $(,)? ) $(-> $ret:ty)? => $generic:ident) => {
        $crate::simd::simd_entry!(@emit [] $(#[$meta])* $vis fn $name($($arg: $ty),*) $(-> $ret)? => $generic,
            // SAFETY: the scalar "vector" needs no CPU feature; other contracts are the caller's.
            scalar_body unsafe { $generic::<$crate::simd::Scalar>($($arg),*) });
    };
    ($(#[$meta:meta])* $vis:vis unsafe fn $name:ident ( $($arg:ident : $ty:ty),* $(,)? ) $(-> $ret:ty)? => $generic:ident) => {
        $crate::simd::simd_entry!(@emit [unsafe] $(#[$meta])* $vis fn $name($($arg: $ty),*) $(-> $ret)? => $generic,
            // SAFETY: the scalar "vector" needs no CPU feature; other contracts are the caller's.
            scalar_body unsafe { $generic::<$crate::simd::Scalar>($($arg),*) });
    };
    (@emit [$($q:tt)*] $(#[$meta:meta])* $vis:vis fn $name:ident ( $($arg:ident : $ty:ty),* ) $(-> $ret:ty)? => $generic:ident, scalar_body $scalar_body:expr) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis $($q)* fn $name(isa: $crate::Isa, $($arg: $ty),*) $(-> $ret)? {
            let isa = $crate::simd::usable(isa);
            match isa {
                #[cfg(target_arch = "x86_64")]
                $crate::Isa::Avx512 => {
                    #[target_feature(enable = "avx512f,avx2,fma")]
                    #[allow(clippy::too_many_arguments)]
                    unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: forwarded from the caller (features checked by `usable`).
                        unsafe { $generic::<$crate::simd::x86::F32x16>($($arg),*) }
                    }
                    // SAFETY: `usable` returned Avx512 only after detecting avx512f, avx2, fma;
                    // other contracts are forwarded from the caller.
                    unsafe { avx512($($arg),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::Isa::Avx2 => {
                    #[target_feature(enable = "avx2,fma")]
                    #[allow(clippy::too_many_arguments)]
                    unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: forwarded from the caller (features checked by `usable`).
                        unsafe { $generic::<$crate::simd::x86::F32x8>($($arg),*) }
                    }
                    // SAFETY: `usable` returned Avx2 only after detecting avx2 and fma; other
                    // contracts are forwarded from the caller.
                    unsafe { avx2($($arg),*) }
                }
                _ => $scalar_body,
            }
        }
    };
}
pub(crate) use simd_entry;

/// `isa` if this CPU supports it, else the best supported instruction set below it.
#[inline]
pub(crate) fn usable(isa: crate::Isa) -> crate::Isa {
    if isa == crate::Isa::Scalar || isa.is_supported() {
        return isa;
    }
    crate::Isa::ALL
        .into_iter()
        .rev()
        .find(|i| *i < isa && i.is_supported())
        .unwrap_or(crate::Isa::Scalar)
}

// ---------------------------------------------------------------------------------------------
// Shared vector math.

/// `log2(e)`.
const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// High part of `ln 2` for the Cody-Waite reduction: 355/512 has 9 significant bits, so
/// `n * LN2_HI` is exact for every `|n| <= 150` the clamp allows.
const LN2_HI: f32 = 355.0 / 512.0;
/// `ln 2 - LN2_HI`.
const LN2_LO: f32 = -2.121_944_4e-4; // ln 2 = 0.693_147_180_559_945_3
/// Inputs above this give +inf (`exp(88.73)` already exceeds `f32::MAX`).
const EXP_CLAMP_HI: f32 = 88.8;
/// Inputs below this give 0 (`exp(-103.98)` is below half the smallest subnormal).
const EXP_CLAMP_LO: f32 = -104.0;
/// Taylor coefficients `1/k!` for `k = 2..=7`: on the reduced range `|r| <= ln(2)/2` the
/// truncation error is below `r^8/8! < 5.2e-9`, far under f32 rounding.
const EXP_C: [f32; 6] = [
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
];

/// `e^x` per lane: Cody-Waite reduction `x = n ln2 + r`, a degree-7 polynomial in `r`, then
/// scaling by `2^n`. Max error about 2 ulp for normal results; subnormal results are rounded
/// (gradually), `exp(+inf) = +inf`, `exp(-inf) = 0`, NaN in, NaN out.
#[inline(always)]
pub(crate) unsafe fn exp<V: F32x>(x: V) -> V {
    // SAFETY: (the whole body) lane arithmetic only; the caller guarantees the instruction set.
    unsafe {
        // Operand order keeps NaN: min/max return their second operand on NaN.
        let x = V::splat(EXP_CLAMP_HI).min(x);
        let x = V::splat(EXP_CLAMP_LO).max(x);
        let n = x.mul(V::splat(LOG2_E)).round();
        let r = n.mul_add(V::splat(-LN2_HI), x);
        let r = n.mul_add(V::splat(-LN2_LO), r);
        let mut p = V::splat(EXP_C[5]);
        p = p.mul_add(r, V::splat(EXP_C[4]));
        p = p.mul_add(r, V::splat(EXP_C[3]));
        p = p.mul_add(r, V::splat(EXP_C[2]));
        p = p.mul_add(r, V::splat(EXP_C[1]));
        p = p.mul_add(r, V::splat(EXP_C[0]));
        p = p.mul_add(r, V::splat(1.0));
        p = p.mul_add(r, V::splat(1.0));
        p.scale_pow2(n)
    }
}

/// An elementwise vector operation. A trait (not a closure) so that `#[inline(always)]`
/// reaches the intrinsics: closures are compiled without the caller's target features.
pub(crate) trait Map<V: F32x> {
    /// The operation on one vector.
    unsafe fn apply(&self, v: V) -> V;
}

/// Applies `op` to every element of `x` in place, `V::LANES` at a time; the tail goes through
/// the same `op` on a partial vector, so each result depends only on its input value.
#[inline(always)]
pub(crate) unsafe fn map_inplace<V: F32x, M: Map<V>>(x: &mut [f32], op: &M) {
    let n = x.len();
    let p = x.as_mut_ptr();
    let mut i = 0;
    // SAFETY: every access is within x: full vectors while i + LANES <= n, then n - i < LANES.
    unsafe {
        while i + V::LANES <= n {
            op.apply(V::load(p.add(i))).store(p.add(i));
            i += V::LANES;
        }
        if i < n {
            op.apply(V::load_partial(p.add(i), n - i, 0.0))
                .store_partial(p.add(i), n - i);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;

    #[inline(always)]
    unsafe fn transpose_one<V: F32x>(src: &[f32], dst: &mut [f32]) {
        let l = V::LANES;
        let rows: Vec<*const f32> = (0..l).map(|r| src[r * l..].as_ptr()).collect();
        // SAFETY: src holds l*l floats (rows of l), dst l*l.
        unsafe { V::transpose_block(&rows, 0, dst.as_mut_ptr()) }
    }

    simd_entry!(fn transpose_isa(src: &[f32], dst: &mut [f32]) => transpose_one);

    #[test]
    fn transpose_block_is_a_transpose() {
        for (isa, l) in [(Isa::Scalar, 1), (Isa::Avx2, 8), (Isa::Avx512, 16)] {
            if !isa.is_supported() {
                continue;
            }
            let src: Vec<f32> = (0..l * l).map(|i| i as f32).collect();
            let mut dst = vec![-1.0; l * l];
            transpose_isa(isa, &src, &mut dst);
            for r in 0..l {
                for x in 0..l {
                    assert_eq!(dst[x * l + r], src[r * l + x], "{isa:?} ({r},{x})");
                }
            }
        }
    }

    #[test]
    fn usable_falls_back() {
        assert_eq!(usable(Isa::Scalar), Isa::Scalar);
        assert!(usable(Isa::Avx512).is_supported());
    }
}
