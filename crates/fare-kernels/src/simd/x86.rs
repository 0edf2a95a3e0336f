//! x86-64 implementations of the vector trait: [`F32x16`] (AVX-512F) and [`F32x8`] (AVX2+FMA).
//!
//! Every method is an `unsafe fn` whose contract is that the CPU supports the instruction set;
//! pointer methods additionally need the stated number of valid elements behind the pointer.

use super::{F32x, PairOps, F32_EXP_BIAS, F32_MANTISSA_BITS};
use std::arch::x86_64::*;

/// Rounding mode for `round`: to nearest (ties to even), exceptions suppressed.
const ROUND_NEAREST: i32 = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;

/// 16 f32 lanes in a zmm register (AVX-512F).
#[derive(Clone, Copy)]
pub(crate) struct F32x16(__m512);

/// Mask with the low `n` bits set (`n < 16`).
#[inline(always)]
fn low_mask16(n: usize) -> __mmask16 {
    ((1u32 << n) - 1) as __mmask16
}

impl F32x for F32x16 {
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: avx512f is available per the trait contract.
        F32x16(unsafe { _mm512_set1_ps(x) })
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: 16 readable elements per the trait contract; loadu needs no alignment.
        F32x16(unsafe { _mm512_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn load_partial(p: *const f32, n: usize, fill: f32) -> Self {
        // SAFETY: the masked load touches only the first n elements, which are readable.
        F32x16(unsafe { _mm512_mask_loadu_ps(_mm512_set1_ps(fill), low_mask16(n), p) })
    }
    #[inline(always)]
    unsafe fn load_bf16(p: *const u16) -> Self {
        // SAFETY: 16 readable u16 per the trait contract; zero-extend each to 32 bits and move
        // it to the high half, which is the f32 of the same value.
        unsafe {
            let h = _mm256_loadu_si256(p.cast());
            F32x16(_mm512_castsi512_ps(_mm512_slli_epi32::<16>(
                _mm512_cvtepu16_epi32(h),
            )))
        }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: 16 writable elements per the trait contract.
        unsafe { _mm512_storeu_ps(p, self.0) }
    }
    #[inline(always)]
    unsafe fn store_partial(self, p: *mut f32, n: usize) {
        // SAFETY: the masked store writes only the first n elements, which are writable.
        unsafe { _mm512_mask_storeu_ps(p, low_mask16(n), self.0) }
    }
    #[inline(always)]
    unsafe fn add(self, o: Self) -> Self {
        // SAFETY: avx512f per the trait contract (same for the lane operations below).
        F32x16(unsafe { _mm512_add_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn sub(self, o: Self) -> Self {
        // SAFETY: see `add`.
        F32x16(unsafe { _mm512_sub_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn mul(self, o: Self) -> Self {
        // SAFETY: see `add`.
        F32x16(unsafe { _mm512_mul_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn div(self, o: Self) -> Self {
        // SAFETY: see `add`.
        F32x16(unsafe { _mm512_div_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn mul_add(self, b: Self, c: Self) -> Self {
        // SAFETY: see `add`.
        F32x16(unsafe { _mm512_fmadd_ps(self.0, b.0, c.0) })
    }
    #[inline(always)]
    unsafe fn min(self, o: Self) -> Self {
        // SAFETY: see `add`. vminps returns the second operand when either is NaN.
        F32x16(unsafe { _mm512_min_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn max(self, o: Self) -> Self {
        // SAFETY: see `add`. vmaxps returns the second operand when either is NaN.
        F32x16(unsafe { _mm512_max_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn round(self) -> Self {
        // SAFETY: see `add`.
        F32x16(unsafe { _mm512_roundscale_ps::<ROUND_NEAREST>(self.0) })
    }
    #[inline(always)]
    unsafe fn scale_pow2(self, n: Self) -> Self {
        // SAFETY: see `add`. vscalefps computes self * 2^floor(n) with one rounding.
        F32x16(unsafe { _mm512_scalef_ps(self.0, n.0) })
    }
    #[inline(always)]
    unsafe fn prefetch_l2(p: *const f32) {
        // SAFETY: a prefetch never faults and has no architectural effect (SSE, part of x86-64).
        unsafe { _mm_prefetch::<_MM_HINT_T1>(p.cast::<i8>()) }
    }
    #[inline(always)]
    unsafe fn transpose_block(rows: &[*const f32], offset: usize, dst: *mut f32) {
        // SAFETY: 16 rows of 16 readable elements (from offset) and 256 writable elements at dst (trait
        // contract); the rest is register shuffling. Stage 1 interleaves row pairs, stage 2
        // row quads (b[4k+j] holds, per 128-bit lane l, column 4l+j of rows 4k..4k+3), stage 3
        // gathers those 128-bit pieces into whole columns.
        unsafe {
            // Plain loops, not closures: closures would not inherit the target features.
            let mut r = [_mm512_setzero_ps(); 16];
            for i in 0..16 {
                r[i] = _mm512_loadu_ps(rows[i].add(offset));
            }
            let mut a = [_mm512_setzero_ps(); 16];
            for k in 0..8 {
                a[2 * k] = _mm512_unpacklo_ps(r[2 * k], r[2 * k + 1]);
                a[2 * k + 1] = _mm512_unpackhi_ps(r[2 * k], r[2 * k + 1]);
            }
            let mut b = [_mm512_setzero_ps(); 16];
            for k in 0..4 {
                let (a0, a1) = (_mm512_castps_pd(a[4 * k]), _mm512_castps_pd(a[4 * k + 1]));
                let (a2, a3) = (
                    _mm512_castps_pd(a[4 * k + 2]),
                    _mm512_castps_pd(a[4 * k + 3]),
                );
                b[4 * k] = _mm512_castpd_ps(_mm512_unpacklo_pd(a0, a2));
                b[4 * k + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a0, a2));
                b[4 * k + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(a1, a3));
                b[4 * k + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(a1, a3));
            }
            for j in 0..4 {
                let p = _mm512_shuffle_f32x4::<0x44>(b[j], b[4 + j]);
                let q = _mm512_shuffle_f32x4::<0xEE>(b[j], b[4 + j]);
                let p2 = _mm512_shuffle_f32x4::<0x44>(b[8 + j], b[12 + j]);
                let q2 = _mm512_shuffle_f32x4::<0xEE>(b[8 + j], b[12 + j]);
                _mm512_storeu_ps(dst.add(j * 16), _mm512_shuffle_f32x4::<0x88>(p, p2));
                _mm512_storeu_ps(dst.add((4 + j) * 16), _mm512_shuffle_f32x4::<0xDD>(p, p2));
                _mm512_storeu_ps(dst.add((8 + j) * 16), _mm512_shuffle_f32x4::<0x88>(q, q2));
                _mm512_storeu_ps(dst.add((12 + j) * 16), _mm512_shuffle_f32x4::<0xDD>(q, q2));
            }
        }
    }
    #[inline(always)]
    unsafe fn hsum_f64(self) -> f64 {
        // SAFETY: see `add`. Widen both halves to f64 and add them in a fixed order.
        unsafe {
            let lo = _mm512_cvtps_pd(_mm512_castps512_ps256(self.0));
            let hi = _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(
                _mm512_castps_pd(self.0),
            )));
            _mm512_reduce_add_pd(_mm512_add_pd(lo, hi))
        }
    }
}

impl PairOps for F32x16 {
    #[inline(always)]
    unsafe fn load_half(p: *const f32) -> Self {
        // SAFETY: 8 readable elements per the trait contract.
        F32x16(unsafe { _mm512_castps256_ps512(_mm256_loadu_ps(p)) })
    }
    #[inline(always)]
    unsafe fn dup_low_pairs(self) -> Self {
        // SAFETY: see `add`.
        unsafe {
            let idx = _mm512_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7);
            F32x16(_mm512_permutexvar_ps(idx, self.0))
        }
    }
    #[inline(always)]
    unsafe fn swap_pairs(self) -> Self {
        // SAFETY: see `add`. 0b10_11_00_01 swaps each adjacent pair inside each 128-bit lane.
        F32x16(unsafe { _mm512_permute_ps::<0b1011_0001>(self.0) })
    }
    #[inline(always)]
    unsafe fn fmaddsub(self, b: Self, c: Self) -> Self {
        // SAFETY: see `add`.
        F32x16(unsafe { _mm512_fmaddsub_ps(self.0, b.0, c.0) })
    }
}

/// 8 f32 lanes in a ymm register (AVX2 + FMA).
#[derive(Clone, Copy)]
pub(crate) struct F32x8(__m256);

impl F32x for F32x8 {
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: avx2 is available per the trait contract.
        F32x8(unsafe { _mm256_set1_ps(x) })
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: 8 readable elements per the trait contract; loadu needs no alignment.
        F32x8(unsafe { _mm256_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn load_partial(p: *const f32, n: usize, fill: f32) -> Self {
        let mut buf = [fill; 8];
        // SAFETY: n < 8 readable elements at p; buf has room for 8.
        unsafe {
            std::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), n);
            F32x8(_mm256_loadu_ps(buf.as_ptr()))
        }
    }
    #[inline(always)]
    unsafe fn load_bf16(p: *const u16) -> Self {
        // SAFETY: 8 readable u16 per the trait contract; as the AVX-512 version.
        unsafe {
            let h = _mm_loadu_si128(p.cast());
            F32x8(_mm256_castsi256_ps(_mm256_slli_epi32::<16>(
                _mm256_cvtepu16_epi32(h),
            )))
        }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: 8 writable elements per the trait contract.
        unsafe { _mm256_storeu_ps(p, self.0) }
    }
    #[inline(always)]
    unsafe fn store_partial(self, p: *mut f32, n: usize) {
        let mut buf = [0.0f32; 8];
        // SAFETY: buf has room for 8; n < 8 writable elements at p.
        unsafe {
            _mm256_storeu_ps(buf.as_mut_ptr(), self.0);
            std::ptr::copy_nonoverlapping(buf.as_ptr(), p, n);
        }
    }
    #[inline(always)]
    unsafe fn add(self, o: Self) -> Self {
        // SAFETY: avx2 per the trait contract (same for the lane operations below).
        F32x8(unsafe { _mm256_add_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn sub(self, o: Self) -> Self {
        // SAFETY: see `add`.
        F32x8(unsafe { _mm256_sub_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn mul(self, o: Self) -> Self {
        // SAFETY: see `add`.
        F32x8(unsafe { _mm256_mul_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn div(self, o: Self) -> Self {
        // SAFETY: see `add`.
        F32x8(unsafe { _mm256_div_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn mul_add(self, b: Self, c: Self) -> Self {
        // SAFETY: see `add`; fma is part of the contract for this type.
        F32x8(unsafe { _mm256_fmadd_ps(self.0, b.0, c.0) })
    }
    #[inline(always)]
    unsafe fn min(self, o: Self) -> Self {
        // SAFETY: see `add`. vminps returns the second operand when either is NaN.
        F32x8(unsafe { _mm256_min_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn max(self, o: Self) -> Self {
        // SAFETY: see `add`. vmaxps returns the second operand when either is NaN.
        F32x8(unsafe { _mm256_max_ps(self.0, o.0) })
    }
    #[inline(always)]
    unsafe fn prefetch_l2(p: *const f32) {
        // SAFETY: a prefetch never faults and has no architectural effect (SSE, part of x86-64).
        unsafe { _mm_prefetch::<_MM_HINT_T1>(p.cast::<i8>()) }
    }
    #[inline(always)]
    unsafe fn transpose_block(rows: &[*const f32], offset: usize, dst: *mut f32) {
        // SAFETY: forwarded trait contract.
        unsafe { F32x8::transpose8(rows, offset, dst) }
    }
    #[inline(always)]
    unsafe fn round(self) -> Self {
        // SAFETY: see `add`.
        F32x8(unsafe { _mm256_round_ps::<ROUND_NEAREST>(self.0) })
    }
    #[inline(always)]
    unsafe fn scale_pow2(self, n: Self) -> Self {
        // SAFETY: see `add`. 2^n is split as 2^(n>>1) * 2^(n - n>>1) so both factors stay
        // normal for n in [-150, 129]; overflow and underflow then happen in the multiplies.
        unsafe {
            let ni = _mm256_cvtps_epi32(n.0);
            let n1 = _mm256_srai_epi32::<1>(ni);
            let n2 = _mm256_sub_epi32(ni, n1);
            let bias = _mm256_set1_epi32(F32_EXP_BIAS);
            let f1 = _mm256_castsi256_ps(_mm256_slli_epi32::<{ F32_MANTISSA_BITS as i32 }>(
                _mm256_add_epi32(n1, bias),
            ));
            let f2 = _mm256_castsi256_ps(_mm256_slli_epi32::<{ F32_MANTISSA_BITS as i32 }>(
                _mm256_add_epi32(n2, bias),
            ));
            F32x8(_mm256_mul_ps(_mm256_mul_ps(self.0, f1), f2))
        }
    }
}

impl F32x8 {
    /// The 8x8 transpose behind [`F32x::transpose_block`].
    #[inline(always)]
    unsafe fn transpose8(rows: &[*const f32], offset: usize, dst: *mut f32) {
        // SAFETY: 8 rows of 8 readable elements (from offset) and 64 writable elements at dst (trait
        // contract); stage 1 interleaves row pairs, stage 2 row quads (b[4k+j] holds, per
        // 128-bit lane l, column 4l+j of rows 4k..4k+3), stage 3 joins the two halves.
        unsafe {
            // Plain loops, not closures: closures would not inherit the target features.
            let mut r = [_mm256_setzero_ps(); 8];
            for i in 0..8 {
                r[i] = _mm256_loadu_ps(rows[i].add(offset));
            }
            let mut a = [_mm256_setzero_ps(); 8];
            for k in 0..4 {
                a[2 * k] = _mm256_unpacklo_ps(r[2 * k], r[2 * k + 1]);
                a[2 * k + 1] = _mm256_unpackhi_ps(r[2 * k], r[2 * k + 1]);
            }
            let mut b = [_mm256_setzero_ps(); 8];
            for k in 0..2 {
                let (a0, a1) = (_mm256_castps_pd(a[4 * k]), _mm256_castps_pd(a[4 * k + 1]));
                let (a2, a3) = (
                    _mm256_castps_pd(a[4 * k + 2]),
                    _mm256_castps_pd(a[4 * k + 3]),
                );
                b[4 * k] = _mm256_castpd_ps(_mm256_unpacklo_pd(a0, a2));
                b[4 * k + 1] = _mm256_castpd_ps(_mm256_unpackhi_pd(a0, a2));
                b[4 * k + 2] = _mm256_castpd_ps(_mm256_unpacklo_pd(a1, a3));
                b[4 * k + 3] = _mm256_castpd_ps(_mm256_unpackhi_pd(a1, a3));
            }
            for j in 0..4 {
                _mm256_storeu_ps(
                    dst.add(j * 8),
                    _mm256_permute2f128_ps::<0x20>(b[j], b[4 + j]),
                );
                _mm256_storeu_ps(
                    dst.add((4 + j) * 8),
                    _mm256_permute2f128_ps::<0x31>(b[j], b[4 + j]),
                );
            }
        }
    }
}

impl PairOps for F32x8 {
    #[inline(always)]
    unsafe fn load_half(p: *const f32) -> Self {
        // SAFETY: 4 readable elements per the trait contract.
        F32x8(unsafe { _mm256_castps128_ps256(_mm_loadu_ps(p)) })
    }
    #[inline(always)]
    unsafe fn dup_low_pairs(self) -> Self {
        // SAFETY: see `add`.
        unsafe {
            let idx = _mm256_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3);
            F32x8(_mm256_permutevar8x32_ps(self.0, idx))
        }
    }
    #[inline(always)]
    unsafe fn swap_pairs(self) -> Self {
        // SAFETY: see `add`. 0b10_11_00_01 swaps each adjacent pair inside each 128-bit lane.
        F32x8(unsafe { _mm256_permute_ps::<0b1011_0001>(self.0) })
    }
    #[inline(always)]
    unsafe fn fmaddsub(self, b: Self, c: Self) -> Self {
        // SAFETY: see `add`.
        F32x8(unsafe { _mm256_fmaddsub_ps(self.0, b.0, c.0) })
    }
}
