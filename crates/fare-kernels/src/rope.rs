//! Interleaved rotary position embedding, in place.
//!
//! Each head's `head_dim` values are `head_dim / 2` adjacent pairs `(x0, x1)`; pair `j` of row
//! `r` is rotated by the angle whose cosine and sine are `cos[r * head_dim/2 + j]`,
//! `sin[..]`, as the complex product `(x0 + i x1)(cos + i sin)`. The same table row applies to
//! every head of the row (q and k share it). Tables are computed by the caller (in f64).
//!
//! Accuracy: per pair, `|err| <= 2.5e-7 * |(x0, x1)|` against f64 (fused multiply-add on
//! AVX2/AVX-512). Determinism: elementwise per row; fixed row groups per task.

use crate::error::{exact, mul, positive, strided, KernelError};
use crate::norm::{load_at, store_at};
use crate::par::for_row_chunks;
use crate::simd::{simd_entry, PairOps, Scalar};
use crate::Isa;

/// Rotates one head's `head_dim` values (`xh`) by one table row (`c_row`, `s_row`:
/// `head_dim / 2` entries each): the vector kernel on AVX2 / AVX-512, the plain formula on the
/// scalar path, where one lane cannot hold a pair. A trait, not a closure, so the intrinsics
/// inline.
trait RotateHead {
    /// # Safety
    /// The instruction set of `Self` is available; `head_dim` is even.
    unsafe fn rotate(xh: &mut [f32], c_row: &[f32], s_row: &[f32]);
}

impl<V: PairOps> RotateHead for V {
    #[inline(always)]
    unsafe fn rotate(xh: &mut [f32], c_row: &[f32], s_row: &[f32]) {
        let head_dim = xh.len();
        let l = V::LANES;
        let mut j = 0;
        while j < head_dim {
            let cnt = l.min(head_dim - j);
            // SAFETY: j + cnt <= head_dim and (j + cnt) / 2 <= half, so every load and store
            // is in bounds (cnt is even); the instruction set is forwarded.
            unsafe {
                let (cv, sv) = if cnt == l {
                    (
                        V::load_half(c_row.as_ptr().add(j / 2)),
                        V::load_half(s_row.as_ptr().add(j / 2)),
                    )
                } else {
                    (
                        V::load_partial(c_row.as_ptr().add(j / 2), cnt / 2, 0.0),
                        V::load_partial(s_row.as_ptr().add(j / 2), cnt / 2, 0.0),
                    )
                };
                let xv = load_at::<V>(xh, j, cnt);
                let rot = xv.fmaddsub(cv.dup_low_pairs(), xv.swap_pairs().mul(sv.dup_low_pairs()));
                store_at(rot, xh, j, cnt);
            }
            j += cnt;
        }
    }
}

impl RotateHead for Scalar {
    #[inline(always)]
    unsafe fn rotate(xh: &mut [f32], c_row: &[f32], s_row: &[f32]) {
        for ((p, &c), &s) in xh.chunks_exact_mut(2).zip(c_row).zip(s_row) {
            let (x0, x1) = (p[0], p[1]);
            p[0] = x0 * c - x1 * s;
            p[1] = x1 * c + x0 * s;
        }
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn rope_rows<R: RotateHead>(
    x: &mut [f32],
    n_rows: usize,
    row_stride: usize,
    heads: usize,
    head_dim: usize,
    cos: &[f32],
    sin: &[f32],
    first_row: usize,
) {
    let half = head_dim / 2;
    for i in 0..n_rows {
        let r = first_row + i;
        let c_row = &cos[r * half..(r + 1) * half];
        let s_row = &sin[r * half..(r + 1) * half];
        let row = &mut x[i * row_stride..i * row_stride + heads * head_dim];
        for xh in row.chunks_exact_mut(head_dim) {
            // SAFETY: forwarded instruction-set guarantee; head_dim is even (validated).
            unsafe { R::rotate(xh, c_row, s_row) }
        }
    }
}

simd_entry!(fn rope_isa(x: &mut [f32], n_rows: usize, row_stride: usize, heads: usize,
    head_dim: usize, cos: &[f32], sin: &[f32], first_row: usize) => rope_rows);

/// Rotates `heads` interleaved-pair heads of each of `rows` rows of `x` (rows `row_stride`
/// apart, head `h` at columns `h*head_dim..(h+1)*head_dim`) by the `[rows, head_dim/2]`
/// tables `cos`, `sin`. `head_dim` must be even.
#[allow(clippy::too_many_arguments)]
pub fn rope_interleaved_inplace(
    x: &mut [f32],
    rows: usize,
    row_stride: usize,
    heads: usize,
    head_dim: usize,
    cos: &[f32],
    sin: &[f32],
) -> Result<(), KernelError> {
    positive("heads", heads)?;
    positive("head_dim", head_dim)?;
    if !head_dim.is_multiple_of(2) {
        return Err(KernelError::Dim {
            name: "head_dim",
            value: head_dim,
            requirement: "even (pairs are rotated)",
        });
    }
    let used = mul(heads, head_dim, "x")?;
    strided(
        || "x".into(),
        || "row_stride".into(),
        x.len(),
        rows,
        row_stride,
        used,
    )?;
    let table = mul(rows, head_dim / 2, "cos")?;
    exact("cos", cos.len(), table)?;
    exact("sin", sin.len(), table)?;
    let isa = Isa::active();
    for_row_chunks(x, rows, row_stride, |first, n, chunk| {
        rope_isa(isa, chunk, n, row_stride, heads, head_dim, cos, sin, first)
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{bits, in_pool, Rng};

    fn tables(rng: &mut Rng, rows: usize, half: usize) -> (Vec<f32>, Vec<f32>, Vec<f64>) {
        let theta: Vec<f64> = (0..rows * half)
            .map(|_| (rng.uniform() - 0.5) * 40.0)
            .collect();
        let c = theta.iter().map(|t| t.cos() as f32).collect();
        let s = theta.iter().map(|t| t.sin() as f32).collect();
        (c, s, theta)
    }

    #[test]
    fn matches_f64_rotation() {
        let mut rng = Rng::new(31);
        for isa in Isa::supported() {
            for (rows, stride, heads, d) in [
                (1, 2, 1, 2),
                (3, 20, 2, 6),
                (5, 256, 2, 128),
                (4, 70, 3, 22),
                (2, 130, 1, 34),
            ] {
                let half = d / 2;
                let x0 = rng.normals((rows - 1) * stride + heads * d, 1.0);
                let (c, s, _) = tables(&mut rng, rows, half);
                let mut x = x0.clone();
                isa.pinned(|| rope_interleaved_inplace(&mut x, rows, stride, heads, d, &c, &s))
                    .unwrap();
                for r in 0..rows {
                    for h in 0..heads {
                        for j in 0..half {
                            let i = r * stride + h * d + 2 * j;
                            let (a, b) = (f64::from(x0[i]), f64::from(x0[i + 1]));
                            let (cj, sj) = (f64::from(c[r * half + j]), f64::from(s[r * half + j]));
                            let (w0, w1) = (a * cj - b * sj, a * sj + b * cj);
                            let norm = a.hypot(b);
                            assert!((f64::from(x[i]) - w0).abs() <= 2.5e-7 * norm, "{isa:?}");
                            assert!((f64::from(x[i + 1]) - w1).abs() <= 2.5e-7 * norm);
                        }
                    }
                    // Columns outside the heads are untouched.
                    if r + 1 < rows {
                        for i in r * stride + heads * d..(r + 1) * stride {
                            assert_eq!(x[i].to_bits(), x0[i].to_bits());
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn rejects_bad_shapes() {
        let mut x = vec![1.0f32; 16];
        let e = rope_interleaved_inplace(&mut x, 2, 8, 1, 7, &[0.0; 6], &[0.0; 6]).unwrap_err();
        assert!(matches!(
            e,
            KernelError::Dim {
                name: "head_dim",
                ..
            }
        ));
        let e = rope_interleaved_inplace(&mut x, 2, 6, 2, 4, &[0.0; 4], &[0.0; 4]).unwrap_err();
        assert!(matches!(e, KernelError::Stride { .. }), "{e}");
        let e = rope_interleaved_inplace(&mut x, 3, 8, 1, 8, &[0.0; 12], &[0.0; 12]).unwrap_err();
        assert!(matches!(e, KernelError::TooShort { .. }), "{e}");
        let e = rope_interleaved_inplace(&mut x, 2, 8, 1, 8, &[0.0; 8], &[0.0; 7]).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "sin", .. }));
        assert_eq!(x, vec![1.0; 16]);
    }

    #[test]
    fn bitwise_identical_for_1_2_3_threads() {
        let mut rng = Rng::new(32);
        let (rows, stride, heads, d) = (700, 256, 2, 128);
        let x0 = rng.normals(rows * stride, 1.0);
        let (c, s, _) = tables(&mut rng, rows, d / 2);
        let run = || {
            let mut x = x0.clone();
            rope_interleaved_inplace(&mut x, rows, stride, heads, d, &c, &s).unwrap();
            bits(&x)
        };
        let one = in_pool(1, run);
        assert_eq!(one, in_pool(2, run));
        assert_eq!(one, in_pool(3, run));
    }
}
