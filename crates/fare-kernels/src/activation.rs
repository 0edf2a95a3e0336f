//! Elementwise activations: GELU (tanh approximation), SiLU and `exp`.
//!
//! Accuracy (tested against f64 on dense grids and random inputs, every instruction set):
//! - `exp`: relative error <= 1e-6 where the result is a normal f32; subnormal results are
//!   gradually rounded; `exp(-inf) = 0`, `exp(+inf) = inf`, overflow gives inf.
//! - `silu(x) = x / (1 + e^-x)`: relative error <= 1e-6.
//! - `gelu_tanh(x) = 0.5 x (1 + tanh(u))`, `u = sqrt(2/pi) (x + 0.044715 x^3)`, computed as
//!   `x / (1 + e^(-2u))` (the same function, without the cancellation of `1 + tanh(u)` for
//!   negative `x`): `|err| <= 1e-6 |ref| + 1e-7 |x|`. For `x >= -2` that is a relative error
//!   below 1e-6; further left the result is tiny and its relative error grows with `|u|`
//!   because `u` itself carries an f32 rounding error (PyTorch's f32 kernel is far worse there:
//!   it returns -2.98e-7 for gelu(-5) = -2.30e-7).
//!
//! Special values, chosen to match PyTorch: NaN in gives NaN out; `gelu(+inf) = silu(+inf) =
//! +inf`; `gelu(-inf) = silu(-inf) = NaN` (PyTorch: `-inf * 0`); large negative finite inputs
//! give `-0.0`; `gelu(-0.0) = -0.0`.
//!
//! Determinism: each output depends only on its input value and the instruction set.

use crate::par::for_chunks;
use crate::simd::{exp, map_inplace, simd_entry, F32x, Map};
use crate::Isa;

/// `2 sqrt(2/pi)`: GELU's `2u = x (GELU_Z1 + GELU_Z3 x^2)`.
const GELU_Z1: f32 = (std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::SQRT_2) as f32;
/// `2 sqrt(2/pi) * 0.044715`.
const GELU_Z3: f32 =
    (std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::SQRT_2 * GELU_CUBIC) as f32;
/// The cubic coefficient of the tanh approximation (PyTorch, Hendrycks & Gimpel).
pub(crate) const GELU_CUBIC: f64 = 0.044715;

/// GELU (tanh approximation) of one vector.
#[inline(always)]
pub(crate) unsafe fn gelu_v<V: F32x>(x: V) -> V {
    // SAFETY: lane arithmetic; the caller guarantees the instruction set.
    unsafe {
        let z = x.mul(x.mul(x).mul_add(V::splat(GELU_Z3), V::splat(GELU_Z1)));
        let e = exp(V::splat(0.0).sub(z));
        x.div(V::splat(1.0).add(e))
    }
}

/// SiLU of one vector.
#[inline(always)]
pub(crate) unsafe fn silu_v<V: F32x>(x: V) -> V {
    // SAFETY: lane arithmetic; the caller guarantees the instruction set.
    unsafe {
        let e = exp(V::splat(0.0).sub(x));
        x.div(V::splat(1.0).add(e))
    }
}

/// The three activations as [`Map`] operations.
struct GeluOp;
struct SiluOp;
struct ExpOp;

impl<V: F32x> Map<V> for GeluOp {
    #[inline(always)]
    unsafe fn apply(&self, v: V) -> V {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { gelu_v(v) }
    }
}

impl<V: F32x> Map<V> for SiluOp {
    #[inline(always)]
    unsafe fn apply(&self, v: V) -> V {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { silu_v(v) }
    }
}

impl<V: F32x> Map<V> for ExpOp {
    #[inline(always)]
    unsafe fn apply(&self, v: V) -> V {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { exp(v) }
    }
}

#[inline(always)]
unsafe fn gelu_slice<V: F32x>(x: &mut [f32]) {
    // SAFETY: forwarded instruction-set guarantee.
    unsafe { map_inplace::<V, _>(x, &GeluOp) }
}

#[inline(always)]
unsafe fn silu_slice<V: F32x>(x: &mut [f32]) {
    // SAFETY: forwarded instruction-set guarantee.
    unsafe { map_inplace::<V, _>(x, &SiluOp) }
}

#[inline(always)]
unsafe fn exp_slice<V: F32x>(x: &mut [f32]) {
    // SAFETY: forwarded instruction-set guarantee.
    unsafe { map_inplace::<V, _>(x, &ExpOp) }
}

simd_entry!(fn gelu_isa(x: &mut [f32]) => gelu_slice);
simd_entry!(fn silu_isa(x: &mut [f32]) => silu_slice);
simd_entry!(fn exp_isa(x: &mut [f32]) => exp_slice);

/// `x <- gelu_tanh(x)`, PyTorch's `gelu(x, approximate='tanh')`. Parallel over fixed chunks.
pub fn gelu_tanh_inplace(x: &mut [f32]) {
    let isa = Isa::active();
    for_chunks(x, |c| gelu_isa(isa, c));
}

/// `x <- x * sigmoid(x)`, PyTorch's `silu`. Parallel over fixed chunks.
pub fn silu_inplace(x: &mut [f32]) {
    let isa = Isa::active();
    for_chunks(x, |c| silu_isa(isa, c));
}

/// `x <- e^x`, the vectorised exponential the attention softmax uses.
pub fn exp_inplace(x: &mut [f32]) {
    let isa = Isa::active();
    for_chunks(x, |c| exp_isa(isa, c));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{grid, Rng};

    fn gelu_ref(x: f64) -> f64 {
        let u = (2.0 / std::f64::consts::PI).sqrt() * (x + GELU_CUBIC * x * x * x);
        // 0.5 x (1 + tanh u) == x / (1 + e^-2u), the latter without cancellation.
        x / (1.0 + (-2.0 * u).exp())
    }

    fn silu_ref(x: f64) -> f64 {
        x / (1.0 + (-x).exp())
    }

    fn inputs() -> Vec<f32> {
        let mut v = grid(-30.0, 30.0, 200_003);
        let mut rng = Rng::new(7);
        v.extend((0..10_007).map(|_| rng.normal() * 3.0));
        v.extend([
            0.0, -0.0, 1e-30, -1e-30, 1e-6, -1e-6, 88.0, -88.0, 1e4, -1e4,
        ]);
        v
    }

    #[test]
    fn gelu_matches_f64_reference_on_every_isa() {
        let xs = inputs();
        for isa in Isa::supported() {
            let mut y = xs.clone();
            isa.pinned(|| gelu_tanh_inplace(&mut y));
            for (&x, &y) in xs.iter().zip(&y) {
                let r = gelu_ref(f64::from(x));
                let err = (f64::from(y) - r).abs();
                let bound = 1e-6 * r.abs() + 1e-7 * f64::from(x).abs() + 1e-45;
                assert!(
                    err <= bound,
                    "{isa:?} gelu({x}) = {y}, ref {r}, err {err:e}"
                );
                if x >= -2.0 && r != 0.0 {
                    assert!(
                        err <= 1e-6 * r.abs(),
                        "{isa:?} gelu({x}) rel err {:e}",
                        err / r.abs()
                    );
                }
            }
        }
    }

    #[test]
    fn gelu_also_matches_the_tanh_form() {
        // The textbook form, where it has no cancellation (x > -3).
        for isa in Isa::supported() {
            let xs = grid(-3.0, 12.0, 30_001);
            let mut y = xs.clone();
            isa.pinned(|| gelu_tanh_inplace(&mut y));
            for (&x, &y) in xs.iter().zip(&y) {
                let x = f64::from(x);
                let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
                let r = 0.5 * x * (1.0 + u.tanh());
                assert!((f64::from(y) - r).abs() <= 2e-6 * r.abs() + 1e-7 * x.abs());
            }
        }
    }

    #[test]
    fn silu_matches_f64_reference_on_every_isa() {
        let xs = inputs();
        for isa in Isa::supported() {
            let mut y = xs.clone();
            isa.pinned(|| silu_inplace(&mut y));
            for (&x, &y) in xs.iter().zip(&y) {
                let r = silu_ref(f64::from(x));
                let err = (f64::from(y) - r).abs();
                assert!(
                    err <= 1e-6 * r.abs() + 1e-45,
                    "{isa:?} silu({x}) = {y}, ref {r}"
                );
            }
        }
    }

    #[test]
    fn exp_matches_f64_reference_on_every_isa() {
        let mut xs = grid(-87.0, 88.7, 400_009);
        xs.extend(grid(-1.0, 1.0, 10_001));
        for isa in Isa::supported() {
            let mut y = xs.clone();
            isa.pinned(|| exp_inplace(&mut y));
            for (&x, &y) in xs.iter().zip(&y) {
                let r = f64::from(x).exp();
                let rel = (f64::from(y) - r).abs() / r;
                assert!(rel <= 1e-6, "{isa:?} exp({x}) = {y}, ref {r}, rel {rel:e}");
            }
        }
    }

    #[test]
    fn special_values_match_pytorch_conventions() {
        let xs = [
            f32::NEG_INFINITY,
            -1e30,
            -100.0,
            -0.0,
            0.0,
            1e30,
            f32::INFINITY,
            f32::NAN,
        ];
        for isa in Isa::supported() {
            let mut g = xs;
            isa.pinned(|| gelu_tanh_inplace(&mut g));
            let mut s = xs;
            isa.pinned(|| silu_inplace(&mut s));
            let mut e = xs;
            isa.pinned(|| exp_inplace(&mut e));
            for (i, v) in [g, s].into_iter().enumerate() {
                assert!(v[0].is_nan(), "{isa:?} #{i} at -inf: {}", v[0]);
                assert!(
                    v[1] == 0.0 && v[1].is_sign_negative(),
                    "{isa:?} #{i}: {}",
                    v[1]
                );
                assert!(v[2] == 0.0 || v[2].abs() < 1e-37, "{isa:?} #{i}: {}", v[2]);
                assert!(v[3] == 0.0 && v[3].is_sign_negative());
                assert!(v[4] == 0.0 && v[4].is_sign_positive());
                assert_eq!(v[5], 1e30);
                assert_eq!(v[6], f32::INFINITY);
                assert!(v[7].is_nan());
            }
            assert_eq!(e[0], 0.0);
            assert_eq!(e[1], 0.0);
            assert!(e[2] > 0.0 && e[2] < 1e-43, "exp(-100) = {}", e[2]);
            assert_eq!(e[3], 1.0);
            assert_eq!(e[4], 1.0);
            assert_eq!(e[5], f32::INFINITY);
            assert_eq!(e[6], f32::INFINITY);
            assert!(e[7].is_nan());
        }
    }

    #[test]
    fn exp_subnormal_range_is_gradual() {
        for isa in Isa::supported() {
            let xs = grid(-103.0, -87.5, 1001);
            let mut y = xs.clone();
            isa.pinned(|| exp_inplace(&mut y));
            for (&x, &y) in xs.iter().zip(&y) {
                let r = f64::from(x).exp();
                // Subnormals keep an absolute accuracy of about one subnormal step.
                assert!(
                    (f64::from(y) - r).abs() <= 2.0 * 1.4013e-45 + 1e-6 * r,
                    "exp({x})={y}"
                );
            }
        }
    }

    #[test]
    fn result_does_not_depend_on_position_or_length() {
        // Tails run through the same vector code: an element's value is the same wherever it is.
        let mut rng = Rng::new(3);
        let xs: Vec<f32> = (0..103).map(|_| rng.normal() * 4.0).collect();
        for isa in Isa::supported() {
            let mut full = xs.clone();
            isa.pinned(|| gelu_tanh_inplace(&mut full));
            for start in 0..20 {
                for len in [1, 5, 16, 17, 33] {
                    let mut part = xs[start..start + len].to_vec();
                    isa.pinned(|| gelu_tanh_inplace(&mut part));
                    assert_eq!(
                        part.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                        full[start..start + len]
                            .iter()
                            .map(|v| v.to_bits())
                            .collect::<Vec<_>>()
                    );
                }
            }
        }
    }

    #[test]
    fn empty_slices_are_fine() {
        gelu_tanh_inplace(&mut []);
        silu_inplace(&mut []);
        exp_inplace(&mut []);
    }
}
