//! [`PackedLinear`]: a linear layer whose weight is packed once, at model load, into column
//! panels that our own register-blocked micro-kernels stream, so a call does no packing of the
//! weight at all (`gemm` re-packs it on every call, which dominates for 1-64 rows).
//!
//! # Layout
//! The PyTorch weight `[out_dim, in_dim]` is stored transposed, in panels of
//! [`PackedLinear::panel_cols`] output columns (4 vectors = 64 columns on AVX-512, 2 vectors
//! = 16 on AVX2, 4 on scalar; the last panel is its width rounded up to whole vectors,
//! zero-padded) and depth blocks of [`DEPTH_BLOCK`] input features: block `(kb, p)` holds
//! `W^T[k, p*nr..p*nr+w]` for the block's `k` as consecutive rows of `w` floats, and blocks
//! follow each other in the order the kernel consumes them (depth block, then panel), so a
//! call reads the weight as one sequential stream. The buffer starts on a cache line; the bias
//! is padded with zeros to whole panels.
//!
//! # Storage: f32 or bf16
//! The panels hold f32 ([`PackedLinear::new`]) or bf16 ([`PackedLinear::new_bf16`], half the
//! bytes, e.g. a bf16 checkpoint's weights as they are). With bf16 the kernel widens each weight
//! vector as it loads it (exact: a bf16 is an f32 with 16 zero mantissa bits) and computes in
//! f32 as before: `x` is not rounded, the accumulation stays f32. This is the portable path for
//! bf16 weights; it halves the weight stream, not the arithmetic (a bf16 dot-product
//! instruction, AVX512-BF16 or AMX, would round `x` to bf16 as well).
//!
//! # Kernel
//! A micro-tile is `MR` rows x `NV` vectors of outputs held in registers (6 x 4 zmm on
//! AVX-512, 6 x 2 ymm on AVX2, 4 x 4 on scalar). For each `k` it loads `NV` vectors of the
//! panel and broadcasts `x[i, k]` for its `MR` rows (read in place, `x` is never copied):
//! `acc[i][v] += x[i, k] * W^T[k, v]`. Loops, outside in: depth blocks, panels, row tiles;
//! a block (`DEPTH_BLOCK * nr` floats, 32 KiB) stays in L1 while all row tiles pass over it,
//! and the first row tiles prefetch the next block into L2, one cache line per step each
//! (a burst of prefetches would stall on the line fill buffers). Accumulators start from the
//! bias in the first depth block and from the output written by the previous block after.
//!
//! # Determinism and accuracy
//! Every output element is one chain of fused multiply-adds in increasing `k`, started from
//! its bias (f32 stores between depth blocks are exact), whatever the tile, the row count or
//! the thread count: results are bitwise identical for any rayon pool, and a row gives the
//! same bits alone or inside a batch. Error: the usual `k * 2^-24 * sum |x_k w_k|`-type bound
//! of sequential f32 summation; tested at `<= 1e-5` of `sum |x||w|` (+ `|b|`).
//!
//! # Threads
//! Products with fewer than [`PARALLEL_MIN_FLOPS`] (4 MFLOP) run on the calling thread
//! without touching rayon; larger ones are split into fixed tasks of at most [`TASK_ROWS`] rows x
//! [`TASK_COLS`] columns (the split depends only on the shape), run on the current pool.
//! Called from inside an already parallel task whose peers are busy, the caller simply runs
//! the tasks itself (a few microseconds of rayon bookkeeping per call).

use crate::aligned::{Aligned, AlignedBuf};
use crate::error::{exact, mul, positive, strided, KernelError};
use crate::par::SharedMut;
use crate::simd::{simd_entry, Elem, F32x};
use crate::Isa;
use half::bf16;
use rayon::prelude::*;

/// Depth (`in_dim`) block: with 64-column panels a block is 32 KiB, inside a 48 KiB L1 with
/// room for the rows of `x` being broadcast (measured best of 64/128/192/256 on the dev VM).
pub const DEPTH_BLOCK: usize = 128;
/// Products with fewer floating-point operations (`2 * rows * in_dim * out_dim`) run on the
/// calling thread: about 25 us at 160 GFLOP/s per core. Lower than the ~200 us rule of thumb
/// because it measured better: an action pass's 32-row projections (4.2 MFLOP) split in two
/// column tasks took the model's linear sweep from 1.50 to 1.01-1.03 ms of wall time with an
/// idle peer (1.51 -> 1.59 ms on one thread), while two batch rows running as parallel tasks
/// (whose 240-row products split anyway) were unaffected. Rayon's work stealing keeps the
/// worst case near the serial time: a task nobody stole is run by the caller.
pub const PARALLEL_MIN_FLOPS: usize = 4_000_000;
/// Rows per parallel task (a multiple of every instruction set's tile height).
pub const TASK_ROWS: usize = 240;
/// Target output columns per parallel task (rounded to whole panels).
pub const TASK_COLS: usize = 128;
/// How many blocks ahead (in the packed order) the first row tiles of a block prefetch
/// (measured: 2 or 4 are no better on the dev VM).
const PREFETCH_BLOCKS: usize = 1;

/// Register tile of one instruction set: (lanes, rows `MR`, vectors `NV`).
fn geometry(isa: Isa) -> (usize, usize, usize) {
    match isa {
        Isa::Avx512 => (16, 6, 4),
        Isa::Avx2 => (8, 6, 2),
        Isa::Scalar => (1, 4, 4),
    }
}

/// The packed weight, in the element type it is stored in.
#[derive(Clone, Debug)]
enum Panels {
    F32(AlignedBuf),
    Bf16(Aligned<bf16>),
}

/// A linear layer `y = x W^T + b` with its weight packed once (see the module docs): build it
/// at model load, call [`forward`](PackedLinear::forward) per pass. Immutable and `Sync`;
/// share it between threads freely.
#[derive(Clone, Debug)]
pub struct PackedLinear {
    isa: Isa,
    in_dim: usize,
    out_dim: usize,
    /// Columns per full panel.
    nr: usize,
    /// Lanes of the instruction set the panels were packed for.
    lanes: usize,
    panels: Panels,
    /// Bias padded with zeros to whole panels (zeros when the layer has none).
    bias: AlignedBuf,
    has_bias: bool,
}

impl PackedLinear {
    /// Packs `weight` (`[out_dim, in_dim]` row-major, PyTorch's layout) and `bias`
    /// (`out_dim`) for the instruction set of [`Isa::active`].
    pub fn new(
        weight: &[f32],
        out_dim: usize,
        in_dim: usize,
        bias: Option<&[f32]>,
    ) -> Result<Self, KernelError> {
        Self::with_isa(Isa::active(), weight, out_dim, in_dim, bias)
    }

    /// [`PackedLinear::new`] for a given instruction set (an unsupported one falls back to the
    /// best supported below it), for tests and comparisons.
    pub fn with_isa(
        isa: Isa,
        weight: &[f32],
        out_dim: usize,
        in_dim: usize,
        bias: Option<&[f32]>,
    ) -> Result<Self, KernelError> {
        Self::build(isa, weight, out_dim, in_dim, bias, Panels::F32)
    }

    /// [`PackedLinear::new`] with the weight stored in bf16, as given (see the module docs'
    /// "Storage"); the bias stays f32.
    pub fn new_bf16(
        weight: &[bf16],
        out_dim: usize,
        in_dim: usize,
        bias: Option<&[f32]>,
    ) -> Result<Self, KernelError> {
        Self::with_isa_bf16(Isa::active(), weight, out_dim, in_dim, bias)
    }

    /// [`PackedLinear::new_bf16`] for a given instruction set (as [`PackedLinear::with_isa`]).
    pub fn with_isa_bf16(
        isa: Isa,
        weight: &[bf16],
        out_dim: usize,
        in_dim: usize,
        bias: Option<&[f32]>,
    ) -> Result<Self, KernelError> {
        Self::build(isa, weight, out_dim, in_dim, bias, Panels::Bf16)
    }

    fn build<E: Elem>(
        isa: Isa,
        weight: &[E],
        out_dim: usize,
        in_dim: usize,
        bias: Option<&[f32]>,
        wrap: fn(Aligned<E>) -> Panels,
    ) -> Result<Self, KernelError> {
        positive("in_dim", in_dim)?;
        positive("out_dim", out_dim)?;
        exact("weight", weight.len(), mul(out_dim, in_dim, "weight")?)?;
        if let Some(b) = bias {
            exact("bias", b.len(), out_dim)?;
        }
        let isa = crate::simd::usable(isa);
        let (lanes, _, nv) = geometry(isa);
        let nr = lanes * nv;
        let n_panels = out_dim.div_ceil(nr);
        let last_w = (out_dim - (n_panels - 1) * nr).div_ceil(lanes) * lanes;
        let len = mul((n_panels - 1) * nr + last_w, in_dim, "weight")?;
        let mut panels = Aligned::<E>::zeroed(len);
        let dst = panels.as_mut_slice();
        let total_w = (n_panels - 1) * nr + last_w;
        let mut k0 = 0;
        while k0 < in_dim {
            let kc = DEPTH_BLOCK.min(in_dim - k0);
            for p in 0..n_panels {
                let w = if p + 1 == n_panels { last_w } else { nr };
                let base = k0 * total_w + kc * p * nr;
                for c in 0..w.min(out_dim - p * nr) {
                    let col = p * nr + c;
                    let src = &weight[col * in_dim + k0..col * in_dim + k0 + kc];
                    for (k, &v) in src.iter().enumerate() {
                        dst[base + k * w + c] = v;
                    }
                }
            }
            k0 += kc;
        }
        let mut b = AlignedBuf::zeroed(n_panels * nr);
        if let Some(bias) = bias {
            b.as_mut_slice()[..out_dim].copy_from_slice(bias);
        }
        Ok(PackedLinear {
            isa,
            in_dim,
            out_dim,
            nr,
            lanes,
            panels: wrap(panels),
            bias: b,
            has_bias: bias.is_some(),
        })
    }

    /// Input features per row.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output features per row.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Whether the layer adds a bias.
    pub fn has_bias(&self) -> bool {
        self.has_bias
    }

    /// The instruction set the panels were packed for (and the kernels run on).
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Output columns per packed panel.
    pub fn panel_cols(&self) -> usize {
        self.nr
    }

    /// Whether the weight is stored in bf16 ([`PackedLinear::new_bf16`]).
    pub fn is_bf16(&self) -> bool {
        matches!(self.panels, Panels::Bf16(_))
    }

    /// Heap bytes of the packed weight and bias.
    pub fn bytes(&self) -> usize {
        let panels = match &self.panels {
            Panels::F32(p) => p.capacity_bytes(),
            Panels::Bf16(p) => p.capacity_bytes(),
        };
        panels + self.bias.capacity_bytes()
    }

    /// `out[rows, out_dim] = x[rows, in_dim] W^T + b`, both contiguous row-major.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut [f32]) -> Result<(), KernelError> {
        exact("x", x.len(), mul(rows, self.in_dim, "x")?)?;
        exact("out", out.len(), mul(rows, self.out_dim, "out")?)?;
        self.run(x, self.in_dim, rows, out, self.out_dim);
        Ok(())
    }

    /// [`forward`](PackedLinear::forward) on strided rows: row `i` of `x` starts at
    /// `i * x_row_stride`, row `i` of the output at `i * out_row_stride`; only the first
    /// `out_dim` columns of each output row are written (e.g. one part of a wider buffer).
    pub fn forward_strided(
        &self,
        x: &[f32],
        x_row_stride: usize,
        rows: usize,
        out: &mut [f32],
        out_row_stride: usize,
    ) -> Result<(), KernelError> {
        strided(
            || "x".into(),
            || "x_row_stride".into(),
            x.len(),
            rows,
            x_row_stride,
            self.in_dim,
        )?;
        strided(
            || "out".into(),
            || "out_row_stride".into(),
            out.len(),
            rows,
            out_row_stride,
            self.out_dim,
        )?;
        self.run(x, x_row_stride, rows, out, out_row_stride);
        Ok(())
    }

    /// The task grid `(rows per task, panels per task)` for `rows` rows; depends only on
    /// the shape.
    fn grid(&self, rows: usize) -> (usize, usize) {
        let n_panels = self.out_dim.div_ceil(self.nr);
        let flops = 2u128 * rows as u128 * self.in_dim as u128 * self.out_dim as u128;
        if flops < PARALLEL_MIN_FLOPS as u128 {
            return (rows, n_panels);
        }
        let (_, mr, _) = geometry(self.isa);
        let row_tasks = rows.div_ceil(TASK_ROWS);
        let tr = rows.div_ceil(row_tasks).div_ceil(mr) * mr;
        let per = (TASK_COLS / self.nr).max(1);
        let col_tasks = n_panels.div_ceil(per);
        let tp = n_panels.div_ceil(col_tasks);
        (tr, tp)
    }

    /// Validated run (shapes checked by the callers).
    fn run(&self, x: &[f32], lda: usize, rows: usize, out: &mut [f32], ldc: usize) {
        if rows == 0 {
            return;
        }
        let n_panels = self.out_dim.div_ceil(self.nr);
        let (tr, tp) = self.grid(rows);
        let row_tasks = rows.div_ceil(tr);
        let col_tasks = n_panels.div_ceil(tp);
        let dst = SharedMut(out.as_mut_ptr());
        let xp = ConstPtr(x.as_ptr());
        let task = |t: usize| {
            let (ti, tj) = (t / col_tasks, t % col_tasks);
            let r0 = ti * tr;
            let p0 = tj * tp;
            let job = Tile {
                x: xp,
                lda,
                out: dst,
                ldc,
                rows: r0..(r0 + tr).min(rows),
                panels: p0..(p0 + tp).min(n_panels),
            };
            // SAFETY: the shapes were validated (x holds `rows` rows of `in_dim` floats
            // `lda` apart, out `rows` rows of `out_dim` floats `ldc` apart); this task writes
            // only rows `job.rows` x the columns of panels `job.panels`, disjoint from every
            // other task; the panels and bias were packed for `self.isa`.
            unsafe { run_tile(self.isa, self, &job) };
        };
        let tasks = row_tasks * col_tasks;
        if tasks == 1 {
            task(0);
        } else {
            (0..tasks).into_par_iter().for_each(task);
        }
    }
}

/// A read-only pointer shared by the tasks of one call.
#[derive(Clone, Copy)]
struct ConstPtr(*const f32);
// SAFETY: only read, from a buffer borrowed for the whole parallel region.
unsafe impl Send for ConstPtr {}
// SAFETY: as above.
unsafe impl Sync for ConstPtr {}

/// One task's rectangle of the output.
struct Tile {
    x: ConstPtr,
    lda: usize,
    out: SharedMut,
    ldc: usize,
    rows: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
}

/// Where a micro-tile's accumulators start.
#[derive(Clone, Copy)]
enum Init {
    /// From the (padded) bias at this pointer, the same for every row.
    Bias(*const f32),
    /// From the output tile itself (a later depth block).
    Load,
}

simd_entry!(unsafe fn run_tile(layer: &PackedLinear, tile: &Tile) => run_tile_v);

/// Picks the storage type of the weight.
///
/// # Safety
/// As [`run_tile_g`].
#[inline(always)]
unsafe fn run_tile_v<V: F32x>(layer: &PackedLinear, tile: &Tile) {
    // SAFETY: forwarded.
    unsafe {
        match &layer.panels {
            Panels::F32(p) => run_tile_e::<V, f32>(layer, p.as_slice(), tile),
            Panels::Bf16(p) => run_tile_e::<V, bf16>(layer, p.as_slice(), tile),
        }
    }
}

/// Picks the register tile of the instruction set.
///
/// # Safety
/// As [`run_tile_g`].
#[inline(always)]
unsafe fn run_tile_e<V: F32x, E: Elem>(layer: &PackedLinear, panels: &[E], tile: &Tile) {
    // SAFETY: forwarded.
    unsafe {
        match V::LANES {
            16 => run_tile_g::<V, E, 6, 4>(layer, panels, tile),
            8 => run_tile_g::<V, E, 6, 2>(layer, panels, tile),
            _ => run_tile_g::<V, E, 4, 4>(layer, panels, tile),
        }
    }
}

/// Depth blocks, panels, row tiles of one task (see the module docs).
///
/// # Safety
/// `layer` was packed for `V`'s instruction set with `(MR, NV)` = its [`geometry`], `panels`
/// are its packed weight; the tile's
/// rows of `x` (`in_dim` readable floats each, `lda` apart) and of the output (`out_dim`
/// writable floats each, `ldc` apart) exist, and no other thread touches its output part.
#[inline(always)]
unsafe fn run_tile_g<V: F32x, E: Elem, const MR: usize, const NV: usize>(
    layer: &PackedLinear,
    panels: &[E],
    tile: &Tile,
) {
    let l = V::LANES;
    debug_assert_eq!(layer.lanes, l);
    debug_assert_eq!(layer.nr, NV * l);
    let k_all = layer.in_dim;
    let nr = layer.nr;
    let n_panels = layer.out_dim.div_ceil(nr);
    let last_w = (layer.out_dim - (n_panels - 1) * nr).div_ceil(l) * l;
    let panels = panels.as_ptr();
    let total_w = (n_panels - 1) * nr + last_w;
    let bias = layer.bias.as_slice().as_ptr();
    let mut k0 = 0;
    while k0 < k_all {
        let kc = DEPTH_BLOCK.min(k_all - k0);
        for p in tile.panels.clone() {
            let w = if p + 1 == n_panels { last_w } else { nr };
            let cols = (layer.out_dim - p * nr).min(nr);
            let nv = w / l;
            // SAFETY: (the block) block (k0, p) starts at k0*total_w + kc*p*nr and holds kc rows of
            // w elements; the bias holds n_panels*nr floats; row/column offsets stay inside the
            // tile's validated rows and the panel's columns. The prefetch address may point
            // past the buffer: it is formed with wrapping arithmetic and never dereferenced.
            unsafe {
                let b = panels.add(k0 * total_w + kc * p * nr);
                // The block consumed after this one follows it in memory (the packing order
                // is the loop order); fetch it into L2 while the first row tile runs.
                let next = b.wrapping_add(PREFETCH_BLOCKS * kc * w);
                let init = if k0 == 0 {
                    Init::Bias(bias.add(p * nr))
                } else {
                    Init::Load
                };
                // The next block's `row_lines * kc` cache lines are split over the first row
                // tiles, `lines` per depth step each: software prefetches hold a fill buffer
                // until their line arrives, so issuing them all at once would stall the kernel.
                let row_lines = w.div_ceil(E::PER_LINE);
                let row_tiles = (tile.rows.end - tile.rows.start).div_ceil(MR);
                let lines = row_lines.div_ceil(row_tiles);
                let mut i0 = tile.rows.start;
                let mut ti = 0;
                while i0 < tile.rows.end {
                    let mr = MR.min(tile.rows.end - i0);
                    let a = tile.x.0.add(i0 * tile.lda + k0);
                    let c = tile.out.0.add(i0 * tile.ldc + p * nr);
                    let (lda, ldc) = (tile.lda, tile.ldc);
                    let first = ti * lines < row_lines;
                    let pf = (next.wrapping_add(ti * lines * kc * E::PER_LINE), lines);
                    ti += 1;
                    macro_rules! call {
                        ($m:literal, $n:literal) => {
                            if first {
                                micro::<V, E, $m, $n, true>(
                                    a, lda, b, w, kc, c, ldc, cols, init, pf,
                                )
                            } else {
                                micro::<V, E, $m, $n, false>(
                                    a, lda, b, w, kc, c, ldc, cols, init, pf,
                                )
                            }
                        };
                    }
                    macro_rules! by_nv {
                        ($m:literal) => {
                            match nv {
                                1 => call!($m, 1),
                                2 => call!($m, 2),
                                3 => call!($m, 3),
                                _ => call!($m, 4),
                            }
                        };
                    }
                    if mr == MR && nv == NV {
                        if first {
                            micro::<V, E, MR, NV, true>(a, lda, b, w, kc, c, ldc, cols, init, pf);
                        } else {
                            micro::<V, E, MR, NV, false>(a, lda, b, w, kc, c, ldc, cols, init, pf);
                        }
                    } else {
                        match mr {
                            1 => by_nv!(1),
                            2 => by_nv!(2),
                            3 => by_nv!(3),
                            4 => by_nv!(4),
                            5 => by_nv!(5),
                            _ => by_nv!(6),
                        }
                    }
                    i0 += mr;
                }
            }
        }
        k0 += kc;
    }
}

/// Loads the first `n` floats at `p` (a full vector when `n >= LANES`, zero-filled otherwise).
#[inline(always)]
unsafe fn load_n<V: F32x>(p: *const f32, n: usize) -> V {
    // SAFETY: the caller guarantees min(n, LANES) readable floats.
    unsafe {
        if n >= V::LANES {
            V::load(p)
        } else {
            V::load_partial(p, n, 0.0)
        }
    }
}

/// One `MR x (NV * LANES)` micro-tile over `kc` depth steps:
/// `c[i][..cols] = init + sum_k a[i*lda + k] * b[k*ldb ..]`. With `PF`, also prefetches
/// `pf.1` consecutive cache lines per depth step from `pf.0` on into L2.
///
/// # Safety
/// `a` has `MR` rows `lda` apart with `kc` readable floats each; `b` has `kc` rows `ldb`
/// apart with `NV * LANES` readable elements each; `c` has `MR` rows `ldc` apart with `cols`
/// writable floats each, `(NV - 1) * LANES < cols <= NV * LANES`; a bias pointer has
/// `NV * LANES` readable floats.
// Index loops over the const-size accumulator arrays read like the math and unroll fully.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
#[inline(always)]
unsafe fn micro<V: F32x, E: Elem, const MR: usize, const NV: usize, const PF: bool>(
    a: *const f32,
    lda: usize,
    b: *const E,
    ldb: usize,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    cols: usize,
    init: Init,
    pf: (*const E, usize),
) {
    let l = V::LANES;
    // SAFETY: per the contract above; the instruction set is forwarded.
    unsafe {
        let mut acc = [[V::splat(0.0); NV]; MR];
        match init {
            Init::Bias(bp) => {
                for v in 0..NV {
                    let bv = V::load(bp.add(v * l));
                    for i in 0..MR {
                        acc[i][v] = bv;
                    }
                }
            }
            Init::Load => {
                for i in 0..MR {
                    for v in 0..NV {
                        acc[i][v] = load_n::<V>(c.add(i * ldc + v * l), cols - v * l);
                    }
                }
            }
        }
        let mut bk = b;
        let mut ak = a;
        let (mut pk, lines) = pf;
        for _ in 0..kc {
            if PF {
                for j in 0..lines {
                    V::prefetch_l2(pk.wrapping_add(j * E::PER_LINE).cast());
                }
                pk = pk.wrapping_add(lines * E::PER_LINE);
            }
            let mut bv = [V::splat(0.0); NV];
            for v in 0..NV {
                bv[v] = E::load::<V>(bk.add(v * l));
            }
            for i in 0..MR {
                let x = V::splat(*ak.add(i * lda));
                for v in 0..NV {
                    acc[i][v] = x.mul_add(bv[v], acc[i][v]);
                }
            }
            bk = bk.add(ldb);
            ak = ak.add(1);
        }
        for i in 0..MR {
            for v in 0..NV {
                let n = cols - v * l;
                let p = c.add(i * ldc + v * l);
                if n >= l {
                    acc[i][v].store(p);
                } else {
                    acc[i][v].store_partial(p, n);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{bits, check_linear, in_pool, Rng};

    const SHAPES: [(usize, usize, usize); 12] = [
        (1, 1, 1),
        (1, 256, 256),
        (3, 5, 7),
        (17, 33, 9),
        (32, 256, 1024),
        (32, 130, 70),
        (240, 256, 256),
        (240, 1024, 17),
        (481, 100, 129),
        (2, 256, 1536),
        (7, 300, 64),
        (64, 257, 48),
    ];

    #[test]
    fn matches_f64_on_every_isa_and_odd_shapes() {
        let mut rng = Rng::new(71);
        for isa in Isa::supported() {
            for (rows, k, n) in SHAPES {
                let x = rng.normals(rows * k, 1.0);
                let w = rng.normals(n * k, 1.0);
                let b = rng.normals(n, 1.0);
                for bias in [Some(&b[..]), None] {
                    let layer = PackedLinear::with_isa(isa, &w, n, k, bias).unwrap();
                    assert_eq!(layer.isa(), isa);
                    let mut out = vec![f32::NAN; rows * n];
                    layer.forward(&x, rows, &mut out).unwrap();
                    check_linear(&x, rows, k, &w, bias, &out);
                }
            }
        }
    }

    #[test]
    fn bf16_weights_give_the_bits_of_their_widened_f32_on_every_isa() {
        // Widening a bf16 is exact, and the kernel's chain of f32 FMAs is the same: so a layer
        // stored in bf16 must give bit for bit what the f32 layer of the widened weights gives.
        let mut rng = Rng::new(74);
        for isa in Isa::supported() {
            for (rows, k, n) in SHAPES {
                let x = rng.normals(rows * k, 1.0);
                let w: Vec<bf16> = rng
                    .normals(n * k, 1.0)
                    .into_iter()
                    .map(bf16::from_f32)
                    .collect();
                let wide: Vec<f32> = w.iter().map(|v| v.to_f32()).collect();
                let b = rng.normals(n, 1.0);
                let half = PackedLinear::with_isa_bf16(isa, &w, n, k, Some(&b)).unwrap();
                let full = PackedLinear::with_isa(isa, &wide, n, k, Some(&b)).unwrap();
                assert!(half.is_bf16() && !full.is_bf16());
                assert_eq!(half.isa(), isa);
                let (mut o1, mut o2) = (vec![f32::NAN; rows * n], vec![0.0; rows * n]);
                half.forward(&x, rows, &mut o1).unwrap();
                full.forward(&x, rows, &mut o2).unwrap();
                assert_eq!(bits(&o1), bits(&o2), "{isa:?} {rows}x{k}x{n}");
                check_linear(&x, rows, k, &wide, Some(&b), &o1);
            }
        }
        // Half the weight bytes (the bias stays f32).
        let (k, n) = (256, 1024);
        let w = vec![bf16::ONE; n * k];
        let half = PackedLinear::new_bf16(&w, n, k, None).unwrap();
        let full = PackedLinear::new(&vec![1.0; n * k], n, k, None).unwrap();
        let bias = 4 * n + 64;
        assert!(half.bytes() - bias <= (full.bytes() - bias) / 2 + 64);
        assert!(PackedLinear::new_bf16(&w[1..], n, k, None).is_err());
    }

    #[test]
    fn strided_rows_write_only_their_columns() {
        let mut rng = Rng::new(72);
        for isa in Isa::supported() {
            let (rows, k, n) = (13, 40, 21);
            let (xs, os) = (k + 5, n + 7);
            let x = rng.normals((rows - 1) * xs + k, 1.0);
            let w = rng.normals(n * k, 1.0);
            let b = rng.normals(n, 1.0);
            let layer = PackedLinear::with_isa(isa, &w, n, k, Some(&b)).unwrap();
            let mut out = vec![f32::NAN; (rows - 1) * os + n + 3];
            layer.forward_strided(&x, xs, rows, &mut out, os).unwrap();
            let dense: Vec<f32> = (0..rows)
                .flat_map(|i| x[i * xs..i * xs + k].iter().copied())
                .collect();
            let got: Vec<f32> = (0..rows)
                .flat_map(|i| out[i * os..i * os + n].iter().copied())
                .collect();
            check_linear(&dense, rows, k, &w, Some(&b), &got);
            for i in 0..rows {
                let end = if i + 1 == rows {
                    out.len()
                } else {
                    (i + 1) * os
                };
                assert!(out[i * os + n..end].iter().all(|v| v.is_nan()), "row {i}");
            }
            // Same bits as the contiguous call.
            let mut dense_out = vec![0.0; rows * n];
            layer.forward(&dense, rows, &mut dense_out).unwrap();
            assert_eq!(bits(&got), bits(&dense_out));
        }
    }

    #[test]
    fn bitwise_identical_for_1_2_3_threads_and_any_batch() {
        let mut rng = Rng::new(73);
        for (rows, k, n) in [(480, 256, 1024), (480, 1024, 256), (241, 256, 300)] {
            let x = rng.normals(rows * k, 1.0);
            let w = rng.normals(n * k, 1.0);
            let b = rng.normals(n, 1.0);
            let layer = PackedLinear::new(&w, n, k, Some(&b)).unwrap();
            let (tr, tp) = layer.grid(rows);
            assert!(
                tr < rows || tp < n.div_ceil(layer.panel_cols()),
                "the test must use several tasks"
            );
            let run = || {
                let mut out = vec![0.0; rows * n];
                layer.forward(&x, rows, &mut out).unwrap();
                bits(&out)
            };
            let one = in_pool(1, run);
            assert_eq!(one, in_pool(2, run));
            assert_eq!(one, in_pool(3, run));
            // Called from inside parallel tasks (the model runs one task per batch row).
            let (a, b) = in_pool(2, || rayon::join(run, run));
            assert_eq!((&one, &one), (&a, &b));
            // A single row (serial path, 1-row tiles) gives the same bits as inside the batch.
            for i in [0, 7, rows - 1] {
                let mut out = vec![0.0; n];
                layer.forward(&x[i * k..(i + 1) * k], 1, &mut out).unwrap();
                assert_eq!(bits(&out), one[i * n..(i + 1) * n], "row {i}");
            }
        }
    }

    #[test]
    fn bad_arguments_are_typed_errors_and_write_nothing() {
        let w = vec![1.0f32; 12];
        let e = PackedLinear::new(&w, 3, 5, None).unwrap_err();
        assert!(
            matches!(e, KernelError::Length { name: "weight", .. }),
            "{e}"
        );
        let e = PackedLinear::new(&w, 3, 4, Some(&[0.0; 2])).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "bias", .. }), "{e}");
        let e = PackedLinear::new(&[], 0, 4, None).unwrap_err();
        assert!(
            matches!(
                e,
                KernelError::Dim {
                    name: "out_dim",
                    ..
                }
            ),
            "{e}"
        );
        let e = PackedLinear::new(&[], 3, 0, None).unwrap_err();
        assert!(matches!(e, KernelError::Dim { name: "in_dim", .. }), "{e}");
        let layer = PackedLinear::new(&w, 3, 4, None).unwrap();
        assert_eq!(
            (layer.in_dim(), layer.out_dim(), layer.has_bias()),
            (4, 3, false)
        );
        let mut out = vec![7.0f32; 6];
        let e = layer.forward(&[1.0; 7], 2, &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "x", .. }), "{e}");
        let e = layer.forward(&[1.0; 8], 2, &mut out[..5]).unwrap_err();
        assert!(matches!(e, KernelError::Length { name: "out", .. }), "{e}");
        let e = layer
            .forward_strided(&[1.0; 8], 3, 2, &mut out, 3)
            .unwrap_err();
        assert!(matches!(e, KernelError::Stride { .. }), "{e}");
        let e = layer
            .forward_strided(&[1.0; 8], 4, 2, &mut out, 4)
            .unwrap_err();
        assert!(
            matches!(e, KernelError::TooShort { ref name, .. } if name == "out"),
            "{e}"
        );
        assert_eq!(out, vec![7.0; 6]);
        // Zero rows: nothing to do.
        layer.forward(&[], 0, &mut []).unwrap();
        let mut out = vec![0.0f32; 6];
        layer.forward(&[1.0; 8], 2, &mut out).unwrap();
        assert_eq!(out, vec![4.0; 6]);
    }
}
