//! The gated residual of a DiT block: `x[r] += gate_table[row_group[r]] * y[r]`.
//!
//! Accuracy: one fused multiply-add per element on AVX2/AVX-512 (correctly rounded), a multiply
//! and an add on the scalar path: relative error <= 1.2e-7 of `|x| + |gate y|`.
//! Determinism: elementwise, fixed row groups per task.

use crate::error::{exact, mul, positive, KernelError};
use crate::norm::{check_groups, load_at, store_at};
use crate::par::for_row_chunks;
use crate::simd::{simd_entry, F32x};
use crate::Isa;

#[inline(always)]
unsafe fn gated_rows<V: F32x>(
    x: &mut [f32],
    y: &[f32],
    width: usize,
    gate: &[f32],
    groups: &[u32],
    first_row: usize,
) {
    for (i, xr) in x.chunks_exact_mut(width).enumerate() {
        let r = first_row + i;
        let yr = &y[r * width..(r + 1) * width];
        let g = groups[r] as usize;
        let gr = &gate[g * width..(g + 1) * width];
        let mut j = 0;
        while j < width {
            let cnt = V::LANES.min(width - j);
            // SAFETY: j + cnt <= width for xr, yr and gr; instruction set forwarded.
            unsafe {
                let v = load_at::<V>(gr, j, cnt)
                    .mul_add(load_at::<V>(yr, j, cnt), load_at::<V>(xr, j, cnt));
                store_at(v, xr, j, cnt);
            }
            j += cnt;
        }
    }
}

simd_entry!(fn gated_isa(x: &mut [f32], y: &[f32], width: usize, gate: &[f32], groups: &[u32],
    first_row: usize) => gated_rows);

/// `x[r] += gate_table[g] * y[r]` with `g = row_group[r]`; `x`, `y`: `[rows, width]`,
/// `gate_table`: `[G, width]`, `row_group`: `rows` entries.
pub fn gated_residual_add(
    x: &mut [f32],
    y: &[f32],
    rows: usize,
    width: usize,
    gate_table: &[f32],
    row_group: &[u32],
) -> Result<(), KernelError> {
    positive("width", width)?;
    let n = mul(rows, width, "x")?;
    exact("x", x.len(), n)?;
    exact("y", y.len(), n)?;
    check_groups(&[("gate_table", gate_table)], row_group, rows, width)?;
    let isa = Isa::active();
    for_row_chunks(x, rows, width, |first, _n, chunk| {
        gated_isa(isa, chunk, y, width, gate_table, row_group, first)
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{bits, in_pool, Rng};

    #[test]
    fn matches_f64_on_odd_shapes() {
        let mut rng = Rng::new(21);
        for isa in Isa::supported() {
            for (rows, width) in [(1, 1), (3, 17), (9, 256), (2, 1001)] {
                let x0 = rng.normals(rows * width, 1.0);
                let y = rng.normals(rows * width, 1.0);
                let gate = rng.normals(2 * width, 1.0);
                let groups: Vec<u32> = (0..rows).map(|r| (r % 2) as u32).collect();
                let mut x = x0.clone();
                isa.pinned(|| gated_residual_add(&mut x, &y, rows, width, &gate, &groups))
                    .unwrap();
                for r in 0..rows {
                    for j in 0..width {
                        let i = r * width + j;
                        let g = f64::from(gate[(r % 2) * width + j]);
                        let want = f64::from(x0[i]) + g * f64::from(y[i]);
                        let scale = f64::from(x0[i]).abs() + (g * f64::from(y[i])).abs();
                        assert!((f64::from(x[i]) - want).abs() <= 1.2e-7 * scale);
                    }
                }
            }
        }
    }

    #[test]
    fn errors_leave_x_untouched() {
        let mut x = vec![1.0f32; 8];
        let e = gated_residual_add(&mut x, &[1.0; 8], 2, 4, &[1.0; 4], &[0, 1]).unwrap_err();
        assert_eq!(
            e,
            KernelError::Group {
                row: 1,
                group: 1,
                groups: 1
            }
        );
        let e = gated_residual_add(&mut x, &[1.0; 7], 2, 4, &[1.0; 4], &[0, 0]).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "y", .. }));
        let e = gated_residual_add(&mut x, &[1.0; 8], 2, 4, &[1.0; 4], &[0]).unwrap_err();
        assert!(matches!(
            e,
            KernelError::Length {
                name: "row_group",
                ..
            }
        ));
        assert_eq!(x, vec![1.0; 8]);
    }

    #[test]
    fn bitwise_identical_for_1_2_3_threads() {
        let mut rng = Rng::new(22);
        let (rows, width) = (480, 300);
        let x0 = rng.normals(rows * width, 1.0);
        let y = rng.normals(rows * width, 1.0);
        let gate = rng.normals(3 * width, 1.0);
        let groups: Vec<u32> = (0..rows).map(|r| (r % 3) as u32).collect();
        let run = || {
            let mut x = x0.clone();
            gated_residual_add(&mut x, &y, rows, width, &gate, &groups).unwrap();
            bits(&x)
        };
        let one = in_pool(1, run);
        assert_eq!(one, in_pool(2, run));
        assert_eq!(one, in_pool(3, run));
    }
}
