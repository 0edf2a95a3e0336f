//! Matrix products through `gemm`, tiled over rayon with fixed tile sizes.
//!
//! `gemm`'s own threading splits work by the thread count, which could change how a product is
//! blocked; here each output tile is one single-threaded `gemm` call on a tile grid that depends
//! only on the shape, so results are bitwise identical for any rayon thread count.
//! The bias of [`linear`] is written into each output tile right before its `gemm` call, which
//! then accumulates onto it (the tile is hot in cache, so this is not an extra pass over memory).
//!
//! Accuracy: f32 products with f32 accumulation in `gemm`'s micro-kernels (FMA):
//! `|err| <= k * 2^-23 * sum_j |a_ij b_jk|`-type bounds; tested at `<= 1e-5` relative to
//! `sum |a||b|`.

use crate::error::{exact, mul, positive, KernelError};
use crate::par::SharedMut;
use gemm::Parallelism;
use rayon::prelude::*;

/// Largest output-tile height: tiles keep all rows up to this many (measured: `gemm` runs at
/// near its single-core peak on 480-row tiles, and loses 30-60% on 16-64-row tiles, where
/// its 48-wide register blocks and per-call packing dominate).
pub const TILE_MAX_ROWS: usize = 512;
/// Target output-tile width in columns (tiles are balanced to `ceil(n / ceil(n / 128))`):
/// 2 tiles for width 256, 8 for 1024, enough to keep 2-8 cores busy.
pub const TILE_COLS: usize = 128;
/// Tile sides are rounded up to multiples of this.
pub const TILE_QUANTUM: usize = 16;
/// Products with fewer multiply-adds than this run as one tile on the calling thread.
pub const SERIAL_BELOW_MACS: usize = 1 << 19;

/// A strided read-only matrix operand for the tiled driver.
#[derive(Clone, Copy)]
struct Operand {
    ptr: *const f32,
    row_stride: isize,
    col_stride: isize,
}

// SAFETY: only read, from buffers borrowed for the whole parallel region.
unsafe impl Send for Operand {}
// SAFETY: as above.
unsafe impl Sync for Operand {}

/// Output tile size `(rows, cols)` for an `m x n` result with inner dimension `k`. Depends only
/// on the shape, never on the thread count.
pub fn tile_shape(m: usize, n: usize, k: usize) -> (usize, usize) {
    if m.saturating_mul(n).saturating_mul(k) < SERIAL_BELOW_MACS {
        return (m.max(1), n.max(1));
    }
    let balanced = |len: usize, target: usize| {
        let tiles = len.div_ceil(target).max(1);
        (len.div_ceil(tiles).div_ceil(TILE_QUANTUM) * TILE_QUANTUM).clamp(1, len.max(1))
    };
    (balanced(m, TILE_MAX_ROWS), balanced(n, TILE_COLS))
}

/// `out = a * b (+ bias per column)` on a fixed tile grid. `out` is `m x n` row-major.
#[allow(clippy::too_many_arguments)]
fn tiled(
    m: usize,
    n: usize,
    k: usize,
    a: Operand,
    b: Operand,
    bias: Option<&[f32]>,
    out: &mut [f32],
    tile: (usize, usize),
) {
    debug_assert!(out.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    let (tm, tn) = tile;
    let tiles_m = m.div_ceil(tm);
    let tiles_n = n.div_ceil(tn);
    let dst = SharedMut(out.as_mut_ptr());
    let run = |t: usize| {
        let (ti, tj) = (t / tiles_n, t % tiles_n);
        let (i0, j0) = (ti * tm, tj * tn);
        let (mi, nj) = (tm.min(m - i0), tn.min(n - j0));
        // Capture the whole wrappers (not their raw-pointer fields) in the closure.
        let (dst, a, b) = (dst, a, b);
        // SAFETY: tile (ti, tj) covers rows i0..i0+mi and columns j0..j0+nj of the m x n output,
        // and distinct t give disjoint tiles, so no two tasks touch the same element; all
        // offsets are inside `out` (len >= m*n) and the operands (validated by the callers).
        unsafe {
            let d = dst.0.add(i0 * n + j0);
            if let Some(bias) = bias {
                for i in 0..mi {
                    std::ptr::copy_nonoverlapping(bias.as_ptr().add(j0), d.add(i * n), nj);
                }
            }
            if k == 0 {
                if bias.is_none() {
                    for i in 0..mi {
                        std::ptr::write_bytes(d.add(i * n), 0, nj);
                    }
                }
                return;
            }
            gemm::gemm(
                mi,
                nj,
                k,
                d,
                1,
                n as isize,
                bias.is_some(),
                a.ptr.offset(i0 as isize * a.row_stride),
                a.col_stride,
                a.row_stride,
                b.ptr.offset(j0 as isize * b.col_stride),
                b.col_stride,
                b.row_stride,
                1.0f32,
                1.0f32,
                false,
                false,
                false,
                Parallelism::None,
            );
        }
    };
    let tiles = tiles_m * tiles_n;
    if tiles == 1 {
        run(0);
    } else {
        (0..tiles).into_par_iter().for_each(run);
    }
}

/// `out[m x n] = a[m x k] * b[k x n]`, all row-major and contiguous.
pub fn matmul(
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    out: &mut [f32],
) -> Result<(), KernelError> {
    exact("a", a.len(), mul(m, k, "a")?)?;
    exact("b", b.len(), mul(k, n, "b")?)?;
    exact("out", out.len(), mul(m, n, "out")?)?;
    let tile = tile_shape(m, n, k);
    tiled(
        m,
        n,
        k,
        Operand {
            ptr: a.as_ptr(),
            row_stride: k as isize,
            col_stride: 1,
        },
        Operand {
            ptr: b.as_ptr(),
            row_stride: n as isize,
            col_stride: 1,
        },
        None,
        out,
        tile,
    );
    Ok(())
}

/// The output tile of [`linear`]: chosen from the shape alone ([`tile_shape`]), or fixed, for
/// tuning the tiler on a given machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tile {
    /// [`tile_shape`] of the product.
    Auto,
    /// An explicit `(rows, cols)` tile. Results are deterministic for any fixed tile, but differ
    /// in the last bits between tiles of different shapes.
    Fixed(usize, usize),
}

/// `out[rows x out_dim] = x[rows x in_dim] * weight^T + bias`, PyTorch's `F.linear` with the
/// weight in its `[out_dim, in_dim]` layout; `out_dim = weight.len() / in_dim`.
pub fn linear(
    x: &[f32],
    rows: usize,
    in_dim: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    tile: Tile,
) -> Result<(), KernelError> {
    let (out_dim, auto) = check_linear(x, rows, in_dim, weight, bias, out)?;
    let tile = match tile {
        Tile::Auto => auto,
        Tile::Fixed(r, c) => {
            positive("tile rows", r)?;
            positive("tile cols", c)?;
            (r, c)
        }
    };
    linear_tiled(x, rows, in_dim, weight, out_dim, bias, out, tile);
    Ok(())
}

/// Validates the arguments of [`linear`]; returns `out_dim` and the default tile.
fn check_linear(
    x: &[f32],
    rows: usize,
    in_dim: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &[f32],
) -> Result<(usize, (usize, usize)), KernelError> {
    positive("in_dim", in_dim)?;
    exact("x", x.len(), mul(rows, in_dim, "x")?)?;
    if weight.is_empty() || !weight.len().is_multiple_of(in_dim) {
        return Err(KernelError::Length {
            name: "weight",
            expected: in_dim * (weight.len() / in_dim).max(1),
            actual: weight.len(),
        });
    }
    let out_dim = weight.len() / in_dim;
    if let Some(b) = bias {
        exact("bias", b.len(), out_dim)?;
    }
    exact("out", out.len(), mul(rows, out_dim, "out")?)?;
    Ok((out_dim, tile_shape(rows, out_dim, in_dim)))
}

#[allow(clippy::too_many_arguments)]
fn linear_tiled(
    x: &[f32],
    rows: usize,
    in_dim: usize,
    weight: &[f32],
    out_dim: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    tile: (usize, usize),
) {
    tiled(
        rows,
        out_dim,
        in_dim,
        Operand {
            ptr: x.as_ptr(),
            row_stride: in_dim as isize,
            col_stride: 1,
        },
        // weight^T: element (kk, j) is weight[j * in_dim + kk].
        Operand {
            ptr: weight.as_ptr(),
            row_stride: 1,
            col_stride: in_dim as isize,
        },
        bias,
        out,
        tile,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{bits, check_linear, in_pool, Rng};

    #[test]
    fn linear_matches_f64_on_odd_shapes() {
        let mut rng = Rng::new(41);
        for (rows, k, n) in [
            (1, 1, 1),
            (3, 5, 7),
            (17, 33, 9),
            (64, 256, 300),
            (130, 100, 520),
        ] {
            let x = rng.normals(rows * k, 1.0);
            let w = rng.normals(n * k, 1.0);
            let b = rng.normals(n, 1.0);
            let mut out = vec![f32::NAN; rows * n];
            linear(&x, rows, k, &w, Some(&b), &mut out, Tile::Auto).unwrap();
            check_linear(&x, rows, k, &w, Some(&b), &out);
            let mut out = vec![f32::NAN; rows * n];
            linear(&x, rows, k, &w, None, &mut out, Tile::Auto).unwrap();
            check_linear(&x, rows, k, &w, None, &out);
        }
    }

    #[test]
    fn matmul_matches_f64() {
        let mut rng = Rng::new(42);
        for (m, k, n) in [(1, 1, 1), (2, 3, 4), (100, 70, 33), (480, 64, 257)] {
            let a = rng.normals(m * k, 1.0);
            let b = rng.normals(k * n, 1.0);
            let mut out = vec![f32::NAN; m * n];
            matmul(&a, &b, m, k, n, &mut out).unwrap();
            // b^T as a [n, k] weight for the shared reference.
            let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            check_linear(&a, m, k, &bt, None, &out);
        }
    }

    #[test]
    fn zero_rows_and_bad_shapes() {
        let mut out: Vec<f32> = vec![];
        linear(&[], 0, 4, &[1.0; 8], None, &mut out, Tile::Auto).unwrap();
        let mut out = vec![3.0f32; 4];
        let e = linear(&[1.0; 8], 2, 4, &[1.0; 7], None, &mut out, Tile::Auto).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "weight", .. }));
        let e = linear(
            &[1.0; 8],
            2,
            4,
            &[1.0; 8],
            Some(&[0.0; 3]),
            &mut out,
            Tile::Auto,
        )
        .unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "bias", .. }));
        let e = linear(&[1.0; 8], 2, 4, &[1.0; 12], None, &mut out, Tile::Auto).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "out", .. }));
        let e = matmul(&[1.0; 8], &[1.0; 8], 2, 4, 3, &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "b", .. }));
        let e = linear(
            &[1.0; 8],
            2,
            4,
            &[1.0; 8],
            None,
            &mut out,
            Tile::Fixed(0, 2),
        )
        .unwrap_err();
        assert!(matches!(
            e,
            KernelError::Dim {
                name: "tile rows",
                ..
            }
        ));
        let e = linear(
            &[1.0; 8],
            2,
            4,
            &[1.0; 8],
            None,
            &mut out,
            Tile::Fixed(2, 0),
        )
        .unwrap_err();
        assert!(matches!(
            e,
            KernelError::Dim {
                name: "tile cols",
                ..
            }
        ));
        assert_eq!(out, vec![3.0; 4]);
    }

    #[test]
    fn any_fixed_tile_computes_the_product() {
        let mut rng = Rng::new(47);
        let (rows, k, n) = (37, 24, 50);
        let x = rng.normals(rows * k, 1.0);
        let w = rng.normals(n * k, 1.0);
        let b = rng.normals(n, 1.0);
        for tile in [
            Tile::Fixed(1, 1),
            Tile::Fixed(16, 16),
            Tile::Fixed(37, 7),
            Tile::Fixed(64, 64),
        ] {
            let mut out = vec![0.0; rows * n];
            linear(&x, rows, k, &w, Some(&b), &mut out, tile).unwrap();
            check_linear(&x, rows, k, &w, Some(&b), &out);
        }
    }

    #[test]
    fn bitwise_identical_for_1_2_3_threads() {
        let mut rng = Rng::new(43);
        for (rows, k, n) in [(480, 256, 1024), (480, 1024, 256), (64, 256, 1024)] {
            let x = rng.normals(rows * k, 1.0);
            let w = rng.normals(n * k, 1.0);
            let b = rng.normals(n, 1.0);
            let run = || {
                let mut out = vec![0.0; rows * n];
                linear(&x, rows, k, &w, Some(&b), &mut out, Tile::Auto).unwrap();
                bits(&out)
            };
            assert!(
                tile_shape(rows, n, k) != (rows, n),
                "the test must use several tiles"
            );
            let one = in_pool(1, run);
            assert_eq!(one, in_pool(2, run));
            assert_eq!(one, in_pool(3, run));
        }
    }
}
