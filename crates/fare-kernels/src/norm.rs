//! Row normalisations: LayerNorm with per-group modulation, LayerNorm with affine, RMSNorm.
//!
//! Semantics follow PyTorch: biased variance, `eps` inside the square root,
//! `rms_norm(x) = x * rsqrt(mean(x^2) + eps) * w`.
//!
//! Accuracy: the row mean is computed in two steps (a first f32 mean `m0`, then the mean `c`
//! of `x - m0`), so a large common offset costs no precision; lane sums are combined in f64.
//! Against an f64 reference the error is `<= 1e-6 * (M + 1)`, where `M` is the magnitude of
//! the final terms (`|y * (1 + scale)| + |shift|`, `|y * w| + |b|`, `|y|` for RMSNorm; the
//! output itself may cancel to near 0), for rows with `|mean| / std` up to 50 (tested; PyTorch's
//! own f32 kernel is no more accurate).
//!
//! Determinism: a row's result depends only on that row (and its tables); rows are grouped into
//! parallel tasks of fixed size, so any thread count gives identical bits.
//! NaN/inf anywhere in a row makes that row NaN (other rows are unaffected).

use crate::error::{check_eps, exact, mul, positive, KernelError};
use crate::par::for_row_chunks;
use crate::simd::{simd_entry, F32x};
use crate::Isa;

/// Sum of a row, 4 vector accumulators, lanes combined in f64.
#[inline(always)]
pub(crate) unsafe fn row_sum<V: F32x>(x: &[f32]) -> f64 {
    let n = x.len();
    let p = x.as_ptr();
    let l = V::LANES;
    // SAFETY: loads stay inside x (full vectors while in range, then a partial one).
    unsafe {
        let (mut a0, mut a1, mut a2, mut a3) =
            (V::splat(0.0), V::splat(0.0), V::splat(0.0), V::splat(0.0));
        let mut j = 0;
        while j + 4 * l <= n {
            a0 = a0.add(V::load(p.add(j)));
            a1 = a1.add(V::load(p.add(j + l)));
            a2 = a2.add(V::load(p.add(j + 2 * l)));
            a3 = a3.add(V::load(p.add(j + 3 * l)));
            j += 4 * l;
        }
        while j + l <= n {
            a0 = a0.add(V::load(p.add(j)));
            j += l;
        }
        if j < n {
            a1 = a1.add(V::load_partial(p.add(j), n - j, 0.0));
        }
        a0.add(a1).add(a2.add(a3)).hsum_f64()
    }
}

/// The running per-lane state of a row reduction ([`fold_row`]).
trait Fold<V: F32x>: Copy {
    /// Takes in the next vector of the row.
    unsafe fn step(self, v: V) -> Self;
    /// Combines the two accumulators at the end.
    unsafe fn merge(self, o: Self) -> Self;
}

/// Folds a row into `zero`-started accumulators: two vectors at a time into two of them, then
/// the rest one vector at a time (the last one partial, its other lanes `fill`) into the first;
/// returns their merge.
#[inline(always)]
unsafe fn fold_row<V: F32x, A: Fold<V>>(x: &[f32], fill: f32, zero: A) -> A {
    let n = x.len();
    let p = x.as_ptr();
    let l = V::LANES;
    // SAFETY: loads stay inside x (full vectors while in range, then a partial one).
    unsafe {
        let (mut a0, mut a1) = (zero, zero);
        let mut j = 0;
        while j + 2 * l <= n {
            a0 = a0.step(V::load(p.add(j)));
            a1 = a1.step(V::load(p.add(j + l)));
            j += 2 * l;
        }
        while j < n {
            let v = if j + l <= n {
                V::load(p.add(j))
            } else {
                V::load_partial(p.add(j), n - j, fill)
            };
            a0 = a0.step(v);
            j += l;
        }
        a0.merge(a1)
    }
}

/// Sums of `x - m` and of `(x - m)^2`.
#[derive(Clone, Copy)]
struct DevMoments<V> {
    m: V,
    s: V,
    q: V,
}

impl<V: F32x> Fold<V> for DevMoments<V> {
    #[inline(always)]
    unsafe fn step(self, v: V) -> Self {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe {
            let d = v.sub(self.m);
            DevMoments {
                m: self.m,
                s: self.s.add(d),
                q: d.mul_add(d, self.q),
            }
        }
    }
    #[inline(always)]
    unsafe fn merge(self, o: Self) -> Self {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe {
            DevMoments {
                m: self.m,
                s: self.s.add(o.s),
                q: self.q.add(o.q),
            }
        }
    }
}

/// `(sum(x - m), sum((x - m)^2))` of a row.
#[inline(always)]
unsafe fn row_dev_moments<V: F32x>(x: &[f32], m: f32) -> (f64, f64) {
    // SAFETY: forwarded; tail lanes are filled with `m`, so their deviation is 0.
    unsafe {
        let zero = V::splat(0.0);
        let mv = V::splat(m);
        let acc = fold_row::<V, _>(
            x,
            m,
            DevMoments {
                m: mv,
                s: zero,
                q: zero,
            },
        );
        (acc.s.hsum_f64(), acc.q.hsum_f64())
    }
}

/// Sum of squares.
#[derive(Clone, Copy)]
struct SumSq<V>(V);

impl<V: F32x> Fold<V> for SumSq<V> {
    #[inline(always)]
    unsafe fn step(self, v: V) -> Self {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { SumSq(v.mul_add(v, self.0)) }
    }
    #[inline(always)]
    unsafe fn merge(self, o: Self) -> Self {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { SumSq(self.0.add(o.0)) }
    }
}

/// Sum of squares of a row.
#[inline(always)]
unsafe fn row_sum_sq<V: F32x>(x: &[f32]) -> f64 {
    // SAFETY: forwarded; tail lanes are 0.
    unsafe { fold_row::<V, _>(x, 0.0, SumSq(V::splat(0.0))).0.hsum_f64() }
}

/// Loads `cnt` elements of `s` at `j` (a full vector when `cnt == LANES`, zero-filled otherwise).
#[inline(always)]
pub(crate) unsafe fn load_at<V: F32x>(s: &[f32], j: usize, cnt: usize) -> V {
    debug_assert!(j + cnt <= s.len());
    // SAFETY: the caller guarantees j + cnt <= s.len().
    unsafe {
        if cnt == V::LANES {
            V::load(s.as_ptr().add(j))
        } else {
            V::load_partial(s.as_ptr().add(j), cnt, 0.0)
        }
    }
}

/// Stores the first `cnt` lanes of `v` into `s` at `j` (all of them when `cnt == LANES`).
#[inline(always)]
pub(crate) unsafe fn store_at<V: F32x>(v: V, s: &mut [f32], j: usize, cnt: usize) {
    debug_assert!(j + cnt <= s.len());
    // SAFETY: the caller guarantees j + cnt <= s.len().
    unsafe {
        if cnt == V::LANES {
            v.store(s.as_mut_ptr().add(j));
        } else {
            v.store_partial(s.as_mut_ptr().add(j), cnt);
        }
    }
}

/// A row operation `out[j..j+cnt] = op(x[j..j+cnt], j, cnt)`; implementations load their
/// other operands with [`load_at`]`(.., j, cnt)`. A trait, not a closure, so the intrinsics
/// inline (closures do not get the caller's target features).
pub(crate) trait RowMap<V: F32x> {
    unsafe fn apply(&self, v: V, j: usize, cnt: usize) -> V;
}

/// Runs `op` over a row vector by vector (a partial vector for the tail).
#[inline(always)]
pub(crate) unsafe fn map_row<V: F32x, M: RowMap<V>>(x: &[f32], out: &mut [f32], op: &M) {
    let n = x.len();
    debug_assert_eq!(out.len(), n);
    let l = V::LANES;
    let mut j = 0;
    // SAFETY: every access is inside x and out, which have the same length.
    unsafe {
        while j + l <= n {
            op.apply(V::load(x.as_ptr().add(j)), j, l)
                .store(out.as_mut_ptr().add(j));
            j += l;
        }
        if j < n {
            let cnt = n - j;
            op.apply(V::load_partial(x.as_ptr().add(j), cnt, 0.0), j, cnt)
                .store_partial(out.as_mut_ptr().add(j), cnt);
        }
    }
}

/// `((x - m0) - c) * rstd`, the normalised value.
#[derive(Clone, Copy)]
struct Normalise<V> {
    m0: V,
    c: V,
    rstd: V,
}

impl<V: F32x> Normalise<V> {
    #[inline(always)]
    unsafe fn new(stats: (f32, f32, f32)) -> Self {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe {
            Normalise {
                m0: V::splat(stats.0),
                c: V::splat(stats.1),
                rstd: V::splat(stats.2),
            }
        }
    }
    #[inline(always)]
    unsafe fn apply(&self, v: V) -> V {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { v.sub(self.m0).sub(self.c).mul(self.rstd) }
    }
}

/// `norm(x) * (1 + scale) + shift`.
struct Modulate<'a, V> {
    norm: Normalise<V>,
    shift: &'a [f32],
    scale: &'a [f32],
}

impl<V: F32x> RowMap<V> for Modulate<'_, V> {
    #[inline(always)]
    unsafe fn apply(&self, v: V, j: usize, cnt: usize) -> V {
        // SAFETY: j + cnt <= width for both tables; instruction set forwarded.
        unsafe {
            let onep = V::splat(1.0).add(load_at::<V>(self.scale, j, cnt));
            self.norm
                .apply(v)
                .mul_add(onep, load_at::<V>(self.shift, j, cnt))
        }
    }
}

/// `norm(x) * weight + bias`.
struct Affine<'a, V> {
    norm: Normalise<V>,
    weight: &'a [f32],
    bias: &'a [f32],
}

impl<V: F32x> RowMap<V> for Affine<'_, V> {
    #[inline(always)]
    unsafe fn apply(&self, v: V, j: usize, cnt: usize) -> V {
        // SAFETY: j + cnt <= width for weight and bias; instruction set forwarded.
        unsafe {
            self.norm.apply(v).mul_add(
                load_at::<V>(self.weight, j, cnt),
                load_at::<V>(self.bias, j, cnt),
            )
        }
    }
}

/// `(x * inv_rms) * weight`.
struct Rms<'a, V> {
    inv: V,
    weight: &'a [f32],
}

impl<V: F32x> RowMap<V> for Rms<'_, V> {
    #[inline(always)]
    unsafe fn apply(&self, v: V, j: usize, cnt: usize) -> V {
        // SAFETY: j + cnt <= width for weight; instruction set forwarded.
        unsafe { v.mul(self.inv).mul(load_at::<V>(self.weight, j, cnt)) }
    }
}

/// Mean correction and reciprocal std of a row: `(m0, c, rstd)` with the normalised value
/// `((x - m0) - c) * rstd`.
#[inline(always)]
unsafe fn ln_stats<V: F32x>(x: &[f32], eps: f32) -> (f32, f32, f32) {
    let n = x.len() as f64;
    // SAFETY: forwarded instruction-set guarantee.
    unsafe {
        let m0 = (row_sum::<V>(x) / n) as f32;
        let (sd, sdd) = row_dev_moments::<V>(x, m0);
        let c = sd / n;
        let var = (sdd / n - c * c).max(0.0);
        let rstd = 1.0 / (var + f64::from(eps)).sqrt();
        (m0, c as f32, rstd as f32)
    }
}

/// A row normalisation and its tables (all `[width]`, or `[G, width]` picked per row by
/// `groups` for the modulation).
#[derive(Clone, Copy)]
enum Norm<'a> {
    /// `LN(x) * (1 + scale[g]) + shift[g]`, `g = groups[r]`.
    Modulate {
        shift: &'a [f32],
        scale: &'a [f32],
        groups: &'a [u32],
    },
    /// `LN(x) * weight + bias`.
    Affine { weight: &'a [f32], bias: &'a [f32] },
    /// `x * rsqrt(mean(x^2) + eps) * weight`.
    Rms { weight: &'a [f32] },
}

impl Norm<'_> {
    /// Validates the tables for `rows` rows of `width` (after `x`, `out` and `eps`).
    fn check(&self, rows: usize, width: usize) -> Result<(), KernelError> {
        match *self {
            Norm::Modulate {
                shift,
                scale,
                groups,
            } => {
                let tables = [("shift_table", shift), ("scale_table", scale)];
                check_groups(&tables, groups, rows, width).map(|_| ())
            }
            Norm::Affine { weight, bias } => {
                exact("weight", weight.len(), width)?;
                exact("bias", bias.len(), width)
            }
            Norm::Rms { weight } => exact("weight", weight.len(), width),
        }
    }
}

/// Normalises rows `first_row..` of `x` (`[rows, width]`) into `out` (whole rows).
#[inline(always)]
unsafe fn norm_rows<V: F32x>(
    x: &[f32],
    width: usize,
    eps: f32,
    norm: Norm<'_>,
    first_row: usize,
    out: &mut [f32],
) {
    for (i, o) in out.chunks_exact_mut(width).enumerate() {
        let r = first_row + i;
        let xr = &x[r * width..(r + 1) * width];
        // SAFETY: forwarded instruction-set guarantee; load_at stays within the width.
        unsafe {
            match norm {
                Norm::Modulate {
                    shift,
                    scale,
                    groups,
                } => {
                    let g = groups[r] as usize;
                    let op = Modulate {
                        norm: Normalise::<V>::new(ln_stats::<V>(xr, eps)),
                        shift: &shift[g * width..(g + 1) * width],
                        scale: &scale[g * width..(g + 1) * width],
                    };
                    map_row::<V, _>(xr, o, &op);
                }
                Norm::Affine { weight, bias } => {
                    let op = Affine {
                        norm: Normalise::<V>::new(ln_stats::<V>(xr, eps)),
                        weight,
                        bias,
                    };
                    map_row::<V, _>(xr, o, &op);
                }
                Norm::Rms { weight } => {
                    let ms = row_sum_sq::<V>(xr) / width as f64;
                    let op = Rms {
                        inv: V::splat((1.0 / (ms + f64::from(eps)).sqrt()) as f32),
                        weight,
                    };
                    map_row::<V, _>(xr, o, &op);
                }
            }
        }
    }
}

simd_entry!(fn norm_isa(x: &[f32], width: usize, eps: f32, norm: Norm<'_>, first_row: usize,
    out: &mut [f32]) => norm_rows);

/// Validates, then normalises every row of `x` (`[rows, width]`) into `out`.
fn normalise(
    x: &[f32],
    rows: usize,
    width: usize,
    eps: f32,
    norm: Norm<'_>,
    out: &mut [f32],
) -> Result<(), KernelError> {
    check_rows(x, out, rows, width)?;
    check_eps(eps)?;
    norm.check(rows, width)?;
    let isa = Isa::active();
    for_row_chunks(out, rows, width, |first, _n, chunk| {
        norm_isa(isa, x, width, eps, norm, first, chunk)
    });
    Ok(())
}

/// Validates `x` and `out` of shape `[rows, width]`; returns `rows * width`.
fn check_rows(x: &[f32], out: &[f32], rows: usize, width: usize) -> Result<usize, KernelError> {
    positive("width", width)?;
    let n = mul(rows, width, "x")?;
    exact("x", x.len(), n)?;
    exact("out", out.len(), n)?;
    Ok(n)
}

/// Validates `[G, width]` tables and the per-row group indices; returns G.
pub(crate) fn check_groups(
    tables: &[(&'static str, &[f32])],
    row_group: &[u32],
    rows: usize,
    width: usize,
) -> Result<usize, KernelError> {
    exact("row_group", row_group.len(), rows)?;
    let (first_name, first) = tables[0];
    let groups = first.len() / width;
    if first.len() % width != 0 || groups == 0 {
        return Err(KernelError::Length {
            name: first_name,
            expected: width * groups.max(1),
            actual: first.len(),
        });
    }
    for (name, t) in &tables[1..] {
        exact(name, t.len(), groups * width)?;
    }
    if let Some((row, &group)) = row_group
        .iter()
        .enumerate()
        .find(|(_, &g)| g as usize >= groups)
    {
        return Err(KernelError::Group { row, group, groups });
    }
    Ok(groups)
}

/// `out[r] = LN(x[r]) * (1 + scale_table[g]) + shift_table[g]` with `g = row_group[r]`:
/// the adaptive LayerNorm of a DiT block (LN without affine, PyTorch semantics). `x` and `out`
/// are `[rows, width]`, the tables `[G, width]` (G inferred), `row_group` has `rows` entries.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_modulate(
    x: &[f32],
    rows: usize,
    width: usize,
    eps: f32,
    shift_table: &[f32],
    scale_table: &[f32],
    row_group: &[u32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let norm = Norm::Modulate {
        shift: shift_table,
        scale: scale_table,
        groups: row_group,
    };
    normalise(x, rows, width, eps, norm, out)
}

/// `out[r] = LN(x[r]) * weight + bias` (PyTorch `layer_norm` with elementwise affine);
/// `x`, `out`: `[rows, width]`; `weight`, `bias`: `[width]`.
pub fn layer_norm_affine(
    x: &[f32],
    rows: usize,
    width: usize,
    eps: f32,
    weight: &[f32],
    bias: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    normalise(x, rows, width, eps, Norm::Affine { weight, bias }, out)
}

/// `out[r] = x[r] * rsqrt(mean(x[r]^2) + eps) * weight` (PyTorch `rms_norm`);
/// `x`, `out`: `[rows, width]`; `weight`: `[width]`.
pub fn rms_norm(
    x: &[f32],
    rows: usize,
    width: usize,
    eps: f32,
    weight: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    normalise(x, rows, width, eps, Norm::Rms { weight }, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{bits, in_pool, Rng};

    fn ln_ref(x: &[f32], eps: f32) -> Vec<f64> {
        let n = x.len() as f64;
        let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = x
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        let rstd = 1.0 / (var + f64::from(eps)).sqrt();
        x.iter().map(|&v| (f64::from(v) - mean) * rstd).collect()
    }

    /// `want` holds (value, magnitude): the bound is relative to the magnitude of the terms
    /// (`|y * w| + |b|`), since `y * w + b` may cancel.
    fn check(got: &[f32], want: &[(f64, f64)], what: &str) {
        for (j, (&g, &(w, mag))) in got.iter().zip(want).enumerate() {
            let err = (f64::from(g) - w).abs();
            assert!(
                err <= 1e-6 * (mag + 1.0),
                "{what}[{j}] = {g}, ref {w}, err {err:e}"
            );
        }
    }

    /// Shapes with odd widths, one row, widths below one vector.
    const SHAPES: [(usize, usize); 8] = [
        (1, 1),
        (1, 7),
        (3, 15),
        (5, 17),
        (2, 256),
        (7, 1000),
        (33, 3072),
        (1, 33),
    ];

    #[test]
    fn layer_norm_modulate_matches_f64() {
        let mut rng = Rng::new(11);
        for isa in Isa::supported() {
            for (rows, width) in SHAPES {
                for offset in [0.0f32, 3.0, -50.0] {
                    let x: Vec<f32> = (0..rows * width).map(|_| rng.normal() + offset).collect();
                    let g = 3;
                    let shift = rng.normals(g * width, 0.5);
                    let scale = rng.normals(g * width, 0.5);
                    let groups: Vec<u32> = (0..rows).map(|_| rng.range(0, g - 1) as u32).collect();
                    let mut out = vec![0.0; rows * width];
                    isa.pinned(|| {
                        layer_norm_modulate(
                            &x, rows, width, 1e-6, &shift, &scale, &groups, &mut out,
                        )
                    })
                    .unwrap();
                    for r in 0..rows {
                        let gi = groups[r] as usize;
                        let want: Vec<(f64, f64)> = ln_ref(&x[r * width..(r + 1) * width], 1e-6)
                            .iter()
                            .enumerate()
                            .map(|(j, y)| {
                                let a = y * (1.0 + f64::from(scale[gi * width + j]));
                                let b = f64::from(shift[gi * width + j]);
                                (a + b, a.abs() + b.abs())
                            })
                            .collect();
                        check(
                            &out[r * width..(r + 1) * width],
                            &want,
                            &format!("{isa:?} r{r}"),
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn layer_norm_affine_and_rms_match_f64() {
        let mut rng = Rng::new(12);
        for isa in Isa::supported() {
            for (rows, width) in SHAPES {
                let x: Vec<f32> = (0..rows * width)
                    .map(|_| rng.normal() * 2.0 + 1.0)
                    .collect();
                let w = rng.normals(width, 1.0);
                let b = rng.normals(width, 1.0);
                let mut out = vec![0.0; rows * width];
                isa.pinned(|| layer_norm_affine(&x, rows, width, 1e-5, &w, &b, &mut out))
                    .unwrap();
                for r in 0..rows {
                    let want: Vec<(f64, f64)> = ln_ref(&x[r * width..(r + 1) * width], 1e-5)
                        .iter()
                        .enumerate()
                        .map(|(j, y)| {
                            let a = y * f64::from(w[j]);
                            (a + f64::from(b[j]), a.abs() + f64::from(b[j]).abs())
                        })
                        .collect();
                    check(&out[r * width..(r + 1) * width], &want, "affine");
                }
                isa.pinned(|| rms_norm(&x, rows, width, 1e-6, &w, &mut out))
                    .unwrap();
                for r in 0..rows {
                    let xr = &x[r * width..(r + 1) * width];
                    let ms = xr.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / width as f64;
                    let inv = 1.0 / (ms + 1e-6).sqrt();
                    let want: Vec<(f64, f64)> = xr
                        .iter()
                        .zip(&w)
                        .map(|(&v, &wj)| {
                            let y = f64::from(v) * inv * f64::from(wj);
                            (y, y.abs())
                        })
                        .collect();
                    check(&out[r * width..(r + 1) * width], &want, "rms");
                }
            }
        }
    }

    #[test]
    fn constant_rows_give_zero_not_nan() {
        // var = 0: the result is 0 * rsqrt(eps) = 0 (then the modulation's shift).
        for isa in Isa::supported() {
            let x = vec![5.0f32; 40];
            let mut out = vec![1.0; 40];
            isa.pinned(|| layer_norm_affine(&x, 2, 20, 1e-6, &[1.0; 20], &[0.25; 20], &mut out))
                .unwrap();
            assert!(out.iter().all(|&v| v == 0.25), "{out:?}");
            let mut out = vec![1.0; 40];
            isa.pinned(|| rms_norm(&[0.0; 40], 2, 20, 1e-6, &[1.0; 20], &mut out))
                .unwrap();
            assert!(out.iter().all(|&v| v == 0.0));
        }
    }

    #[test]
    fn nan_stays_in_its_row() {
        let mut x = vec![1.0f32; 64];
        x[3] = f32::NAN;
        x[40] = 2.0;
        let mut out = vec![0.0; 64];
        layer_norm_affine(&x, 2, 32, 1e-6, &[1.0; 32], &[0.0; 32], &mut out).unwrap();
        assert!(out[..32].iter().all(|v| v.is_nan()));
        assert!(out[32..].iter().all(|v| v.is_finite()));
    }

    #[test]
    fn bad_shapes_are_typed_errors_and_write_nothing() {
        let x = vec![1.0f32; 12];
        let mut out = vec![7.0f32; 12];
        let t = vec![0.0f32; 8];
        let e = layer_norm_modulate(&x, 3, 4, 1e-6, &t, &t, &[0, 1, 2], &mut out).unwrap_err();
        assert_eq!(
            e,
            KernelError::Group {
                row: 2,
                group: 2,
                groups: 2
            }
        );
        let e = layer_norm_modulate(&x, 3, 4, 1e-6, &t, &t[..4], &[0, 0, 0], &mut out).unwrap_err();
        assert!(
            matches!(
                e,
                KernelError::Length {
                    name: "scale_table",
                    ..
                }
            ),
            "{e}"
        );
        let e = layer_norm_modulate(&x, 3, 4, 1e-6, &t[..6], &t, &[0, 0, 0], &mut out).unwrap_err();
        assert!(
            matches!(
                e,
                KernelError::Length {
                    name: "shift_table",
                    ..
                }
            ),
            "{e}"
        );
        let e = layer_norm_affine(&x, 4, 4, 1e-6, &[1.0; 4], &[0.0; 4], &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "x", .. }));
        let e = rms_norm(&x, 3, 4, f32::NAN, &[1.0; 4], &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Param { name: "eps", .. }));
        let e = rms_norm(&x, 3, 4, 1e-6, &[1.0; 3], &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "weight", .. }));
        let e = rms_norm(&x, 3, 0, 1e-6, &[], &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Dim { name: "width", .. }));
        assert!(out.iter().all(|&v| v == 7.0));
        // Zero rows is a valid no-op.
        rms_norm(&[], 0, 4, 1e-6, &[1.0; 4], &mut []).unwrap();
    }

    #[test]
    fn bitwise_identical_for_1_2_3_threads() {
        let mut rng = Rng::new(5);
        let (rows, width) = (480, 257);
        let x = rng.normals(rows * width, 1.0);
        let sh = rng.normals(4 * width, 1.0);
        let sc = rng.normals(4 * width, 1.0);
        let groups: Vec<u32> = (0..rows).map(|r| (r % 4) as u32).collect();
        let run = || {
            let mut a = vec![0.0; rows * width];
            let mut b = vec![0.0; rows * width];
            layer_norm_modulate(&x, rows, width, 1e-6, &sh, &sc, &groups, &mut a).unwrap();
            rms_norm(&x, rows, width, 1e-6, &sh[..width], &mut b).unwrap();
            (bits(&a), bits(&b))
        };
        let one = in_pool(1, run);
        assert_eq!(one, in_pool(2, run));
        assert_eq!(one, in_pool(3, run));
    }
}
