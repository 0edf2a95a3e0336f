//! Exact softmax attention of queries over a list of key/value blocks (a segmented KV cache),
//! the plain (unpacked) reference kernel, behind the `reference-attention` feature: production
//! uses [`attention_packed`](crate::attention_packed); this one remains for comparisons (the
//! packed kernel's tests, the benchmark). Long (over 800 lines) because it holds the kernel's
//! micro-kernels for every instruction set and their tests, which belong together.
//!
//! flash-style: an online softmax over key tiles, register-blocked SIMD micro-kernels (or
//! `gemm`) for the two tile products.
//!
//! For each batch row, head `h` and query `i`:
//! `out[i, h] = sum_j softmax_j(scale * q[i, h] . k[j, h]) v[j, h]` over the concatenation of
//! the blocks in order, without ever concatenating them. Head `h` occupies columns
//! `h*head_dim..(h+1)*head_dim` of every q, k, v and out row (the `[L, H*d]` layout a linear
//! layer produces).
//!
//! Work split: tasks are (batch row, head, query tile of [`Tiling::q_tile`] rows); each task
//! walks all keys in tiles of about [`Tiling::k_tile`] keys (balanced: the tile count is fixed
//! by the total key count, then keys are spread evenly). A key tile may span several blocks;
//! a block may span several tiles. Per tile, when `head_dim` is a multiple of the vector width
//! (always for d = 128): gather the tile's key/value row pointers, pack `K^T` into panels of
//! one vector of keys per depth (in-register transposes), `S = scale * Q K^T` by
//! register-blocked micro-tiles (8 queries x 48 keys on AVX-512) that read the queries in place,
//! the online softmax (running max and sum per query row, `P = exp(S - max)`), then
//! `O = alpha O + P V` by micro-tiles (8 queries x 48 columns) that read the values in place.
//! Other head dims use `gemm` for both products instead. Tasks never split a reduction and the
//! tiling depends only on the shapes, so results are bitwise identical for any rayon thread
//! count, and for a given query identical whether it is computed alone in a job or in a batch
//! ([`attention_batched`]) with the same `q_len`.
//!
//! Accuracy: f32 throughout (scores from `gemm`, exp ~2 ulp, f64 row sums); tested against an
//! f64 reference at `|err| <= 1e-5 * max|v|` for random data with scores of order 1-10.
//!
//! Non-finite input: a NaN in a query row makes that output row NaN; a NaN in any key or value
//! row makes every output row NaN; infinities give NaN or inf (unspecified). Never a panic.

use crate::error::{positive, strided, KernelError};
use crate::norm::load_at;
pub use crate::packed_attention::KvBlock;
use crate::par::SharedMut;
use crate::simd::{exp, simd_entry, F32x};
use crate::Isa;
use gemm::Parallelism;
use rayon::prelude::*;
use std::cell::RefCell;

/// The queries and output of one batch row, for [`attention_batched`].
#[derive(Debug)]
pub struct AttentionJob<'a> {
    /// Queries, `q_len` rows `q_row_stride` apart.
    pub q: &'a [f32],
    /// Number of query rows.
    pub q_len: usize,
    /// Elements between consecutive query rows.
    pub q_row_stride: usize,
    /// The key/value blocks, attended in order.
    pub blocks: &'a [KvBlock<'a>],
    /// Output, `q_len` rows `out_row_stride` apart; only the head columns are written.
    pub out: &'a mut [f32],
    /// Elements between consecutive output rows.
    pub out_row_stride: usize,
}

/// Tile sizes of the attention kernel. The defaults suit 2-8 cores with 1-2 MiB of L2 per
/// core; results depend on these values (in the last bits), never on the thread count.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tiling {
    /// Query rows per task (the `m` of both tile products).
    pub q_tile: usize,
    /// Target keys per key tile; tiles are balanced to `ceil(n / ceil(n / k_tile))`.
    pub k_tile: usize,
}

/// Query rows per task: each task packs `K^T` of its head once per key tile, so whole query
/// sets (240 video or 32 action tokens) per task are cheapest; parallelism then comes from
/// heads and batch rows (2 heads x 2 guidance rows = 4 tasks in the small preset).
pub const DEFAULT_Q_TILE: usize = 256;
/// Target keys per key tile: the packed `K^T` tile (`k_tile * head_dim` f32, 256 KiB at
/// d = 128) and the score tile stay in a 2 MiB L2 (measured best of 256/512/1024).
pub const DEFAULT_K_TILE: usize = 512;

impl Default for Tiling {
    fn default() -> Self {
        Tiling {
            q_tile: DEFAULT_Q_TILE,
            k_tile: DEFAULT_K_TILE,
        }
    }
}

/// `out = softmax(scale * q k^T) v` per head over the concatenated `blocks` (no mask), for one
/// batch row. See the module docs for layout, accuracy and determinism.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    q_len: usize,
    q_row_stride: usize,
    blocks: &[KvBlock<'_>],
    heads: usize,
    head_dim: usize,
    scale: f32,
    out: &mut [f32],
    out_row_stride: usize,
) -> Result<(), KernelError> {
    let mut jobs = [AttentionJob {
        q,
        q_len,
        q_row_stride,
        blocks,
        out,
        out_row_stride,
    }];
    attention_batched(&mut jobs, heads, head_dim, scale)
}

/// [`attention`] for several batch rows (e.g. the conditional and unconditional rows of
/// classifier-free guidance) in one parallel region.
pub fn attention_batched(
    jobs: &mut [AttentionJob<'_>],
    heads: usize,
    head_dim: usize,
    scale: f32,
) -> Result<(), KernelError> {
    attention_batched_with(
        Isa::active(),
        Tiling::default(),
        jobs,
        heads,
        head_dim,
        scale,
        Path::Auto,
    )
}

/// [`attention_batched`] with explicit tile sizes (for tuning; see [`Tiling`]).
pub fn attention_batched_with_tiling(
    tiling: Tiling,
    jobs: &mut [AttentionJob<'_>],
    heads: usize,
    head_dim: usize,
    scale: f32,
) -> Result<(), KernelError> {
    attention_batched_with(
        Isa::active(),
        tiling,
        jobs,
        heads,
        head_dim,
        scale,
        Path::Auto,
    )
}

/// A contiguous run of rows of one block inside a key tile.
#[derive(Clone, Copy, Debug)]
struct Piece {
    block: usize,
    start: usize,
    len: usize,
    /// Column of the piece inside the tile's score matrix.
    col: usize,
}

/// The key tiles of one job: `pieces[ranges[t].0..ranges[t].1]`, each tile `width` keys.
struct KeyTiles {
    pieces: Vec<Piece>,
    ranges: Vec<(usize, usize, usize)>,
    max_width: usize,
}

fn key_tiles(blocks: &[KvBlock<'_>], k_tile: usize) -> KeyTiles {
    let total: usize = blocks.iter().map(|b| b.len).sum();
    let n_tiles = total.div_ceil(k_tile.max(1)).max(1);
    let width = total.div_ceil(n_tiles);
    let mut pieces = Vec::new();
    let mut ranges = Vec::with_capacity(n_tiles);
    let (mut tile_start, mut fill) = (0usize, 0usize);
    for (bi, b) in blocks.iter().enumerate() {
        let mut start = 0;
        while start < b.len {
            let take = (width - fill).min(b.len - start);
            pieces.push(Piece {
                block: bi,
                start,
                len: take,
                col: fill,
            });
            start += take;
            fill += take;
            if fill == width {
                ranges.push((tile_start, pieces.len(), fill));
                tile_start = pieces.len();
                fill = 0;
            }
        }
    }
    if fill > 0 {
        ranges.push((tile_start, pieces.len(), fill));
    }
    KeyTiles {
        pieces,
        ranges,
        max_width: width,
    }
}

fn check_job(job: &AttentionJob<'_>, idx: usize, used: usize) -> Result<(), KernelError> {
    strided(
        || format!("jobs[{idx}].q"),
        || format!("jobs[{idx}].q_row_stride"),
        job.q.len(),
        job.q_len,
        job.q_row_stride,
        used,
    )?;
    strided(
        || format!("jobs[{idx}].out"),
        || format!("jobs[{idx}].out_row_stride"),
        job.out.len(),
        job.q_len,
        job.out_row_stride,
        used,
    )?;
    let mut total = 0usize;
    for (bi, b) in job.blocks.iter().enumerate() {
        for (what, buf) in [("k", b.k), ("v", b.v)] {
            strided(
                || format!("blocks[{bi}].{what}"),
                || format!("blocks[{bi}].row_stride"),
                buf.len(),
                b.len,
                b.row_stride,
                used,
            )?;
        }
        total = total
            .checked_add(b.len)
            .ok_or(KernelError::Overflow { name: "blocks" })?;
    }
    if total == 0 && job.q_len > 0 {
        return Err(KernelError::NoKeys);
    }
    Ok(())
}

/// Everything a task needs from its job, as raw parts shareable across threads.
struct JobParts<'a> {
    q: *const f32,
    q_rs: usize,
    blocks: &'a [KvBlock<'a>],
    out: SharedMut,
    out_rs: usize,
    tiles: KeyTiles,
}

// SAFETY: `q` points into a slice borrowed for the whole call and is only read; `out` is only
// written through disjoint (query rows x head columns) rectangles, one per task.
unsafe impl Sync for JobParts<'_> {}

thread_local! {
    /// Per-thread scratch for the score tile, the output accumulator and row statistics.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Which implementation runs the tile products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Path {
    /// Our register-blocked micro-kernels when `head_dim` is a multiple of the lane count,
    /// else `gemm`.
    Auto,
    /// Always `gemm` (kept for other head dims; tests compare both).
    #[cfg_attr(not(test), allow(dead_code))]
    Gemm,
}

/// Lanes of the vectors `isa` runs on.
fn lanes(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 16,
        Isa::Avx2 => 8,
        Isa::Scalar => 1,
    }
}

pub(crate) fn attention_batched_with(
    isa: Isa,
    tiling: Tiling,
    jobs: &mut [AttentionJob<'_>],
    heads: usize,
    head_dim: usize,
    scale: f32,
    path: Path,
) -> Result<(), KernelError> {
    positive("heads", heads)?;
    positive("head_dim", head_dim)?;
    positive("q_tile", tiling.q_tile)?;
    positive("k_tile", tiling.k_tile)?;
    if !scale.is_finite() {
        return Err(KernelError::Param {
            name: "scale",
            requirement: "finite",
        });
    }
    let used = heads
        .checked_mul(head_dim)
        .ok_or(KernelError::Overflow { name: "heads" })?;
    for (i, job) in jobs.iter().enumerate() {
        check_job(job, i, used)?;
    }
    let parts: Vec<JobParts<'_>> = jobs
        .iter_mut()
        .map(|j| JobParts {
            q: j.q.as_ptr(),
            q_rs: j.q_row_stride,
            blocks: j.blocks,
            out: SharedMut(j.out.as_mut_ptr()),
            out_rs: j.out_row_stride,
            tiles: key_tiles(j.blocks, tiling.k_tile),
        })
        .collect();
    // Tasks in a fixed order: (job, head, query tile).
    let mut tasks = Vec::new();
    for (ji, j) in jobs.iter().enumerate() {
        for h in 0..heads {
            let mut q0 = 0;
            while q0 < j.q_len {
                let mq = tiling.q_tile.min(j.q_len - q0);
                tasks.push((ji, h, q0, mq));
                q0 += mq;
            }
        }
    }
    let isa = crate::simd::usable(isa);
    let tiled = path == Path::Auto && head_dim.is_multiple_of(lanes(isa));
    let run = |&(ji, h, q0, mq): &(usize, usize, usize, usize)| {
        // SAFETY: shapes were validated above; the task writes only rows q0..q0+mq, columns
        // h*head_dim..(h+1)*head_dim of its job's output, disjoint from every other task; the
        // tiled path additionally needs head_dim to be a multiple of the lane count (checked).
        unsafe {
            if tiled {
                task_tiled_entry(isa, &parts[ji], h, q0, mq, head_dim, scale)
            } else {
                task(isa, &parts[ji], h, q0, mq, head_dim, scale)
            }
        }
    };
    if tasks.len() == 1 {
        run(&tasks[0]);
    } else {
        tasks.par_iter().for_each(run);
    }
    Ok(())
}

/// One (job, head, query tile) task.
///
/// # Safety
/// The job's shapes must have been validated for `head_dim` and its head count, `q0 + mq` must
/// not exceed its `q_len`, and no other thread may access this task's output rectangle.
unsafe fn task(isa: Isa, job: &JobParts<'_>, h: usize, q0: usize, mq: usize, d: usize, scale: f32) {
    let tiles = &job.tiles;
    let ld = tiles.max_width;
    let s_len = mq * ld;
    let o_len = mq * d;
    let need = s_len + o_len + 3 * mq;
    let mut fallback = Vec::new();
    SCRATCH.with(|cell| {
        let mut guard = cell.try_borrow_mut();
        let buf: &mut Vec<f32> = match guard.as_mut() {
            Ok(b) => b,
            Err(_) => &mut fallback,
        };
        if buf.len() < need {
            buf.resize(need, 0.0);
        }
        let (s, rest) = buf[..need].split_at_mut(s_len);
        let (o, rest) = rest.split_at_mut(o_len);
        let (m, rest) = rest.split_at_mut(mq);
        let (alpha, l) = rest.split_at_mut(mq);
        m.fill(f32::NEG_INFINITY);
        l.fill(0.0);
        // SAFETY: `q` covers rows q0..q0+mq with stride q_rs and head columns (validated).
        let q = unsafe { job.q.add(q0 * job.q_rs + h * d) };
        for (t, &(p0, p1, width)) in tiles.ranges.iter().enumerate() {
            let pieces = &tiles.pieces[p0..p1];
            for p in pieces {
                let b = &job.blocks[p.block];
                // SAFETY: S piece is mq x p.len at column p.col < ld of an mq x ld buffer; q and
                // k rows/columns are inside their validated slices.
                unsafe {
                    gemm::gemm(
                        mq,
                        p.len,
                        d,
                        s.as_mut_ptr().add(p.col),
                        1,
                        ld as isize,
                        false,
                        q,
                        1,
                        job.q_rs as isize,
                        b.k.as_ptr().add(p.start * b.row_stride + h * d),
                        b.row_stride as isize,
                        1,
                        0.0,
                        scale,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                }
            }
            softmax_tile(isa, s, ld, width, m, l, alpha);
            if t > 0 {
                rescale_rows(isa, o, d, alpha);
            }
            for (pi, p) in pieces.iter().enumerate() {
                let b = &job.blocks[p.block];
                // SAFETY: P piece read from the mq x ld buffer; v rows inside the validated
                // slice; O is the mq x d accumulator.
                unsafe {
                    gemm::gemm(
                        mq,
                        d,
                        p.len,
                        o.as_mut_ptr(),
                        1,
                        d as isize,
                        t > 0 || pi > 0,
                        s.as_ptr().add(p.col),
                        1,
                        ld as isize,
                        b.v.as_ptr().add(p.start * b.row_stride + h * d),
                        1,
                        b.row_stride as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                }
            }
        }
        // Normalise and store the head's columns of rows q0..q0+mq.
        for i in 0..mq {
            let inv = 1.0 / l[i];
            let src = &o[i * d..(i + 1) * d];
            // SAFETY: row q0+i, columns h*d..(h+1)*d of the output: inside the validated
            // slice and written by this task only.
            unsafe {
                let dst = job.out.0.add((q0 + i) * job.out_rs + h * d);
                for (c, &v) in src.iter().enumerate() {
                    *dst.add(c) = v * inv;
                }
            }
        }
    });
}

thread_local! {
    /// Per-thread row-pointer scratch of the tiled path (queries, keys, values of a tile).
    static PTRS: RefCell<Vec<*const f32>> = const { RefCell::new(Vec::new()) };
}

/// Register-blocked path, per instruction set: `MR` query rows per micro-tile, `NS` key vectors
/// per score micro-tile, `NP` value vectors per output micro-tile (accumulators `MR * NS` and
/// `MR * NP` fit the register file: 32 zmm, 16 ymm).
///
/// # Safety
/// As [`task`], and `d` must be a multiple of `V::LANES`.
#[inline(always)]
unsafe fn task_tiled<V: F32x>(
    job: &JobParts<'_>,
    h: usize,
    q0: usize,
    mq: usize,
    d: usize,
    scale: f32,
) {
    // SAFETY: forwarded.
    unsafe {
        if V::LANES == 16 {
            task_tiled_p::<V, 8, 3, 3>(job, h, q0, mq, d, scale)
        } else if V::LANES == 8 {
            task_tiled_p::<V, 4, 2, 2>(job, h, q0, mq, d, scale)
        } else {
            task_tiled_p::<V, 4, 4, 4>(job, h, q0, mq, d, scale)
        }
    }
}

simd_entry!(unsafe fn task_tiled_entry(job: &JobParts<'_>, h: usize, q0: usize, mq: usize,
    d: usize, scale: f32) => task_tiled);

/// One task of the tiled path. Per key tile: gather row pointers, pack `K^T` into panels of
/// `LANES` keys (`kp[g][c][lane]`, zero-padded), `S = scale * Q K^T` by `MR x NS` micro-tiles
/// (queries read in place through row pointers, padded rows point at zeros), the online
/// softmax, then `O = alpha * O + P V` by `MR x NP` micro-tiles (values read in place).
///
/// # Safety
/// As [`task_tiled`].
#[inline(always)]
unsafe fn task_tiled_p<V: F32x, const MR: usize, const NS: usize, const NP: usize>(
    job: &JobParts<'_>,
    h: usize,
    q0: usize,
    mq: usize,
    d: usize,
    scale: f32,
) {
    let l = V::LANES;
    let tiles = &job.tiles;
    let mq_pad = mq.div_ceil(MR) * MR;
    let max_groups = tiles.max_width.div_ceil(l);
    let ld = max_groups * l;
    let (kp_len, s_len, o_len) = (max_groups * l * d, mq_pad * ld, mq_pad * d);
    let need = d + kp_len + s_len + o_len + 3 * mq_pad;
    let need_ptrs = mq_pad + ld + tiles.max_width;
    // The buffers are taken out of the thread-locals (and put back at the end) instead of
    // being used inside `with` closures: closures do not inherit the caller's target features,
    // so the vector code must stay in this function's body.
    let mut buf = SCRATCH.with(|c| c.take());
    let mut pbuf = PTRS.with(|c| c.take());
    if buf.len() < need {
        buf.resize(need, 0.0);
    }
    if pbuf.len() < need_ptrs {
        pbuf.resize(need_ptrs, std::ptr::null());
    }
    let (zero, rest) = buf[..need].split_at_mut(d);
    let (kp, rest) = rest.split_at_mut(kp_len);
    let (s, rest) = rest.split_at_mut(s_len);
    let (o, rest) = rest.split_at_mut(o_len);
    let (m, rest) = rest.split_at_mut(mq_pad);
    let (alpha, lsum) = rest.split_at_mut(mq_pad);
    zero.fill(0.0);
    m.fill(f32::NEG_INFINITY);
    lsum.fill(0.0);
    // Padded rows keep alpha = 0 (their S and P rows are exactly 0).
    alpha.fill(0.0);
    let (qrow, rest) = pbuf[..need_ptrs].split_at_mut(mq_pad);
    let (krow, vrow) = rest.split_at_mut(ld);
    let zp = zero.as_ptr();
    for (i, p) in qrow.iter_mut().enumerate() {
        *p = if i < mq {
            // SAFETY: row q0+i < q_len, head columns inside the validated q slice.
            unsafe { job.q.add((q0 + i) * job.q_rs + h * d) }
        } else {
            zp
        };
    }
    for (t, &(p0, p1, width)) in tiles.ranges.iter().enumerate() {
        let mut n = 0;
        for p in &tiles.pieces[p0..p1] {
            let b = &job.blocks[p.block];
            for r in 0..p.len {
                let off = (p.start + r) * b.row_stride + h * d;
                // SAFETY: rows of the block, head columns: inside the validated k, v.
                unsafe {
                    krow[n] = b.k.as_ptr().add(off);
                    vrow[n] = b.v.as_ptr().add(off);
                }
                n += 1;
            }
        }
        let groups = width.div_ceil(l);
        for p in &mut krow[width..groups * l] {
            *p = zp;
        }
        // SAFETY (block): every pointer in qrow/krow/vrow addresses d readable floats
        // (a q/k/v row's head columns or the zero row); scratch offsets stay inside
        // kp (groups*l*d), s (mq_pad*ld), o (mq_pad*d); d is a multiple of l.
        unsafe {
            for g in 0..groups {
                let rows = &krow[g * l..(g + 1) * l];
                for c0 in (0..d).step_by(l) {
                    V::transpose_block(rows, c0, kp.as_mut_ptr().add(g * d * l + c0 * l));
                }
            }
            // Key panels outer, query rows inner: the NS panels (NS*L*d floats) stay in L1
            // while the query rows stream past.
            for g0 in (0..groups).step_by(NS) {
                let ns = NS.min(groups - g0);
                for i0 in (0..mq_pad).step_by(MR) {
                    let args = (
                        &qrow[i0..i0 + MR],
                        kp.as_ptr().add(g0 * d * l),
                        d,
                        scale,
                        s.as_mut_ptr().add(i0 * ld + g0 * l),
                        ld,
                    );
                    macro_rules! score {
                        ($n:literal) => {
                            score_block::<V, MR, $n>(args.0, args.1, args.2, args.3, args.4, args.5)
                        };
                    }
                    // Fringe widths below NS (NS <= 4 for every instruction set).
                    match ns {
                        n if n == NS => {
                            score_block::<V, MR, NS>(args.0, args.1, args.2, args.3, args.4, args.5)
                        }
                        3 => score!(3),
                        2 => score!(2),
                        _ => score!(1),
                    }
                }
            }
            softmax_tile_v::<V>(
                &mut s[..mq * ld],
                ld,
                width,
                &mut m[..mq],
                &mut lsum[..mq],
                &mut alpha[..mq],
            );
            // Value columns outer, query rows inner: the column slab of V (width * NP*L
            // floats) stays in L1 while the P rows stream past.
            let mut c0 = 0;
            while c0 < d {
                let nv = NP.min((d - c0) / l);
                for i0 in (0..mq_pad).step_by(MR) {
                    let args = (
                        s.as_ptr().add(i0 * ld),
                        ld,
                        &vrow[..width],
                        c0,
                        o.as_mut_ptr().add(i0 * d + c0),
                        d,
                        &alpha[i0..i0 + MR],
                        t == 0,
                    );
                    macro_rules! pv {
                        ($n:literal) => {
                            pv_block::<V, MR, $n>(
                                args.0, args.1, args.2, args.3, args.4, args.5, args.6, args.7,
                            )
                        };
                    }
                    // Fringe widths below NP (NP <= 4 for every instruction set).
                    match nv {
                        n if n == NP => pv_block::<V, MR, NP>(
                            args.0, args.1, args.2, args.3, args.4, args.5, args.6, args.7,
                        ),
                        3 => pv!(3),
                        2 => pv!(2),
                        _ => pv!(1),
                    }
                }
                c0 += nv * l;
            }
        }
    }
    for i in 0..mq {
        let inv = 1.0 / lsum[i];
        let src = &o[i * d..(i + 1) * d];
        // SAFETY: row q0+i, columns h*d..(h+1)*d of the output: inside the validated
        // slice and written by this task only.
        unsafe {
            let dst = job.out.0.add((q0 + i) * job.out_rs + h * d);
            for (c, &v) in src.iter().enumerate() {
                *dst.add(c) = v * inv;
            }
        }
    }
    SCRATCH.with(|c| c.replace(buf));
    PTRS.with(|c| c.replace(pbuf));
}

/// `S[i][v*L..] = scale * sum_c q_i[c] * kp[v][c][..]` for an `MR x (NS*L)` micro-tile.
///
/// # Safety
/// `qrow[i]` address `d` readable floats, `kp` holds `NS` panels of `d*L` floats, `s` has
/// `MR` rows of `NS*L` writable floats `ld` apart.
// Index loops over the const-size accumulator arrays read like the math and unroll fully.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn score_block<V: F32x, const MR: usize, const NS: usize>(
    qrow: &[*const f32],
    kp: *const f32,
    d: usize,
    scale: f32,
    s: *mut f32,
    ld: usize,
) {
    let l = V::LANES;
    // SAFETY: per the contract above; the instruction set is forwarded.
    unsafe {
        let mut acc = [[V::splat(0.0); NS]; MR];
        let mut q = [std::ptr::null::<f32>(); MR];
        q.copy_from_slice(&qrow[..MR]);
        for c in 0..d {
            let mut kv = [V::splat(0.0); NS];
            for (v, k) in kv.iter_mut().enumerate() {
                *k = V::load(kp.add(v * d * l + c * l));
            }
            for i in 0..MR {
                let qb = V::splat(*q[i].add(c));
                for v in 0..NS {
                    acc[i][v] = qb.mul_add(kv[v], acc[i][v]);
                }
            }
        }
        let sc = V::splat(scale);
        for (i, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                a.mul(sc).store(s.add(i * ld + v * l));
            }
        }
    }
}

/// `O[i][c0..c0+NP*L] = alpha_i * O[i][..] + sum_t P[i][t] * v_t[c0..]` for an `MR x (NP*L)`
/// micro-tile (`first`: start from zero instead of `alpha * O`).
///
/// # Safety
/// `p` has `MR` rows `ld` apart with `vrow.len()` readable floats; each `vrow[t]` addresses
/// `c0 + NP*L` readable floats; `o` has `MR` rows `ldo` apart with `NP*L` floats each.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
#[inline(always)]
unsafe fn pv_block<V: F32x, const MR: usize, const NP: usize>(
    p: *const f32,
    ld: usize,
    vrow: &[*const f32],
    c0: usize,
    o: *mut f32,
    ldo: usize,
    alpha: &[f32],
    first: bool,
) {
    let l = V::LANES;
    // SAFETY: per the contract above; the instruction set is forwarded.
    unsafe {
        let mut acc = [[V::splat(0.0); NP]; MR];
        if !first {
            for i in 0..MR {
                let a = V::splat(alpha[i]);
                for v in 0..NP {
                    acc[i][v] = V::load(o.add(i * ldo + v * l)).mul(a);
                }
            }
        }
        for (t, &vr) in vrow.iter().enumerate() {
            let vr = vr.add(c0);
            let mut vv = [V::splat(0.0); NP];
            for (v, x) in vv.iter_mut().enumerate() {
                *x = V::load(vr.add(v * l));
            }
            for i in 0..MR {
                let pb = V::splat(*p.add(i * ld + t));
                for v in 0..NP {
                    acc[i][v] = pb.mul_add(vv[v], acc[i][v]);
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                a.store(o.add(i * ldo + v * l));
            }
        }
    }
}

/// Online-softmax update of a score tile: per row, the new running max `m`, `P = exp(S - m)`
/// in place, the running sum `l` and the accumulator factor `alpha = exp(m_old - m_new)`.
#[inline(always)]
unsafe fn softmax_tile_v<V: F32x>(
    s: &mut [f32],
    ld: usize,
    width: usize,
    m: &mut [f32],
    l: &mut [f32],
    alpha: &mut [f32],
) {
    let lanes = V::LANES;
    for i in 0..m.len() {
        let row = &mut s[i * ld..i * ld + width];
        // SAFETY (block): loads/stores stay within `row`; the instruction set is forwarded.
        unsafe {
            let mut mx = V::splat(f32::NEG_INFINITY);
            let mut j = 0;
            while j < width {
                let cnt = lanes.min(width - j);
                let v = if cnt == lanes {
                    V::load(row.as_ptr().add(j))
                } else {
                    V::load_partial(row.as_ptr().add(j), cnt, f32::NEG_INFINITY)
                };
                mx = v.max(mx);
                j += cnt;
            }
            let m_tile = mx.hmax();
            let m_new = if m_tile > m[i] { m_tile } else { m[i] };
            let mv = V::splat(m_new);
            let mut acc = V::splat(0.0);
            let mut j = 0;
            while j < width {
                let cnt = lanes.min(width - j);
                let p = exp(load_at::<V>(row, j, cnt).sub(mv));
                if cnt == lanes {
                    p.store(row.as_mut_ptr().add(j));
                    acc = acc.add(p);
                } else {
                    p.store_partial(row.as_mut_ptr().add(j), cnt);
                    // Lanes past `cnt` hold exp(0 - m_new): mask them out of the sum.
                    let mut buf = [0.0f32; crate::simd::MAX_LANES];
                    p.store(buf.as_mut_ptr());
                    acc = acc.add(V::load_partial(buf.as_ptr(), cnt, 0.0));
                }
                j += cnt;
            }
            let a = exp(V::splat(m[i]).sub(mv));
            let mut abuf = [0.0f32; crate::simd::MAX_LANES];
            a.store(abuf.as_mut_ptr());
            alpha[i] = abuf[0];
            l[i] = (f64::from(l[i]) * f64::from(abuf[0]) + acc.hsum_f64()) as f32;
            m[i] = m_new;
        }
    }
}

/// Multiplication by a constant vector.
struct ScaleBy<V>(V);

impl<V: F32x> crate::simd::Map<V> for ScaleBy<V> {
    #[inline(always)]
    unsafe fn apply(&self, v: V) -> V {
        // SAFETY: forwarded instruction-set guarantee.
        unsafe { v.mul(self.0) }
    }
}

/// `o[i, :] *= alpha[i]` for the `d`-wide rows of the accumulator.
#[inline(always)]
unsafe fn rescale_rows_v<V: F32x>(o: &mut [f32], d: usize, alpha: &[f32]) {
    for (row, &a) in o.chunks_exact_mut(d).zip(alpha) {
        if a == 1.0 {
            continue;
        }
        // SAFETY: forwarded instruction-set guarantee; map stays inside the row.
        unsafe { crate::simd::map_inplace::<V, _>(row, &ScaleBy(V::splat(a))) }
    }
}

simd_entry!(fn softmax_tile(s: &mut [f32], ld: usize, width: usize, m: &mut [f32], l: &mut [f32],
    alpha: &mut [f32]) => softmax_tile_v);
simd_entry!(fn rescale_rows(o: &mut [f32], d: usize, alpha: &[f32]) => rescale_rows_v);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{bits, check_attention, in_pool, Rng};

    /// Straightforward f64 attention over the concatenated blocks.
    fn reference(
        q: &[f32],
        q_len: usize,
        q_rs: usize,
        blocks: &[KvBlock<'_>],
        heads: usize,
        d: usize,
        scale: f32,
    ) -> Vec<f64> {
        let mut out = vec![0.0; q_len * heads * d];
        for h in 0..heads {
            for i in 0..q_len {
                let qi = &q[i * q_rs + h * d..i * q_rs + (h + 1) * d];
                let mut scores = Vec::new();
                for b in blocks {
                    for r in 0..b.len {
                        let kr = &b.k[r * b.row_stride + h * d..r * b.row_stride + (h + 1) * d];
                        let dot: f64 = qi
                            .iter()
                            .zip(kr)
                            .map(|(&a, &c)| f64::from(a) * f64::from(c))
                            .sum();
                        scores.push(dot * f64::from(scale));
                    }
                }
                let mx = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = scores.iter().map(|s| (s - mx).exp()).collect();
                let sum: f64 = w.iter().sum();
                let mut j = 0;
                for b in blocks {
                    for r in 0..b.len {
                        let vr = &b.v[r * b.row_stride + h * d..r * b.row_stride + (h + 1) * d];
                        for c in 0..d {
                            out[(i * heads + h) * d + c] += w[j] / sum * f64::from(vr[c]);
                        }
                        j += 1;
                    }
                }
            }
        }
        out
    }

    struct Case {
        q: Vec<f32>,
        kv: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
        q_len: usize,
        q_rs: usize,
        heads: usize,
        d: usize,
    }

    impl Case {
        fn new(
            rng: &mut Rng,
            q_len: usize,
            lens: &[usize],
            heads: usize,
            d: usize,
            pad: usize,
        ) -> Case {
            let q_rs = heads * d + pad;
            let q = rng.normals(q_len.max(1) * q_rs, 1.0);
            let kv = lens
                .iter()
                .map(|&len| {
                    let rs = heads * d + pad + (len % 3);
                    let n = if len == 0 {
                        0
                    } else {
                        (len - 1) * rs + heads * d
                    };
                    (rng.normals(n, 1.0), rng.normals(n, 1.0), len, rs)
                })
                .collect();
            Case {
                q,
                kv,
                q_len,
                q_rs,
                heads,
                d,
            }
        }
        fn blocks(&self) -> Vec<KvBlock<'_>> {
            self.kv
                .iter()
                .map(|(k, v, len, rs)| KvBlock {
                    k,
                    v,
                    len: *len,
                    row_stride: *rs,
                })
                .collect()
        }
        fn run(&self, isa: Isa, tiling: Tiling, out_rs: usize) -> Vec<f32> {
            self.run_path(isa, tiling, out_rs, Path::Auto)
        }
        fn run_path(&self, isa: Isa, tiling: Tiling, out_rs: usize, path: Path) -> Vec<f32> {
            let blocks = self.blocks();
            let mut out = vec![f32::NAN; self.q_len.max(1) * out_rs];
            let mut jobs = [AttentionJob {
                q: &self.q,
                q_len: self.q_len,
                q_row_stride: self.q_rs,
                blocks: &blocks,
                out: &mut out,
                out_row_stride: out_rs,
            }];
            let scale = 1.0 / (self.d as f32).sqrt();
            attention_batched_with(isa, tiling, &mut jobs, self.heads, self.d, scale, path)
                .unwrap();
            out
        }
        fn check(&self, got: &[f32], out_rs: usize, what: &str) {
            let blocks = self.blocks();
            let scale = 1.0 / (self.d as f32).sqrt();
            let want = reference(
                &self.q, self.q_len, self.q_rs, &blocks, self.heads, self.d, scale,
            );
            let vmax = self
                .kv
                .iter()
                .flat_map(|(_, v, _, _)| v.iter())
                .fold(0.0f32, |m, &x| m.max(x.abs()));
            let hd = self.heads * self.d;
            check_attention(got, &want, self.q_len, hd, out_rs, vmax, what);
        }
    }

    #[test]
    fn matches_f64_reference_on_mixed_blocks() {
        let mut rng = Rng::new(51);
        let tilings = [
            Tiling::default(),
            Tiling {
                q_tile: 5,
                k_tile: 7,
            },
            Tiling {
                q_tile: 64,
                k_tile: 100,
            },
        ];
        let cases = [
            (1, vec![1], 1, 8),
            (3, vec![1, 1, 1], 2, 16),
            (17, vec![5, 40, 1, 9], 2, 24),
            (40, vec![240, 32, 240], 2, 128),
            (33, vec![64], 3, 40),
            (7, vec![0, 13, 0, 2], 1, 12),
            (9, vec![3, 17, 1], 2, 16),
            (20, vec![100, 1, 50], 1, 48),
        ];
        for isa in Isa::supported() {
            for (q_len, lens, heads, d) in &cases {
                let case = Case::new(&mut rng, *q_len, lens, *heads, *d, 3);
                for tiling in tilings {
                    for path in [Path::Auto, Path::Gemm] {
                        let out_rs = heads * d + 2;
                        let got = case.run_path(isa, tiling, out_rs, path);
                        let what = format!("{isa:?} {path:?} {tiling:?} q{q_len} {lens:?} d{d}");
                        case.check(&got, out_rs, &what);
                    }
                }
            }
        }
    }

    #[test]
    fn large_scores_stay_accurate() {
        // Scores of order 30-100: the online max subtraction must keep exp in range.
        let mut rng = Rng::new(52);
        let mut case = Case::new(&mut rng, 9, &[50, 70, 3], 2, 16, 0);
        for x in case.q.iter_mut() {
            *x *= 12.0;
        }
        for (isa, path) in Isa::supported()
            .into_iter()
            .flat_map(|i| [(i, Path::Auto), (i, Path::Gemm)])
        {
            let tiling = Tiling {
                q_tile: 4,
                k_tile: 16,
            };
            let got = case.run_path(isa, tiling, 32, path);
            case.check(&got, 32, &format!("{isa:?} {path:?} large"));
        }
    }

    #[test]
    fn bitwise_identical_for_1_2_3_threads() {
        let mut rng = Rng::new(53);
        let case = Case::new(&mut rng, 240, &[240, 32, 240, 32, 240, 32, 240], 2, 128, 0);
        let small = Tiling {
            q_tile: 48,
            k_tile: 200,
        };
        for (tiling, path) in [
            (Tiling::default(), Path::Auto),
            (small, Path::Auto),
            (small, Path::Gemm),
        ] {
            let run = || bits(&case.run_path(Isa::active(), tiling, 256, path));
            let one = in_pool(1, run);
            assert_eq!(one, in_pool(2, run), "{tiling:?} {path:?}");
            assert_eq!(one, in_pool(3, run), "{tiling:?} {path:?}");
            // The same call again gives the same bits.
            assert_eq!(one, in_pool(2, run), "{tiling:?} {path:?}");
        }
        // Different tilings agree to rounding.
        let a = case.run(Isa::active(), Tiling::default(), 256);
        let b = case.run(Isa::active(), small, 256);
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-5));
    }

    #[test]
    fn batched_equals_separate_calls() {
        let mut rng = Rng::new(54);
        let a = Case::new(&mut rng, 40, &[30, 8], 2, 32, 0);
        let b = Case::new(&mut rng, 40, &[30, 8], 2, 32, 0);
        let (ba, bb) = (a.blocks(), b.blocks());
        let mut oa = vec![0.0; 40 * 64];
        let mut ob = vec![0.0; 40 * 64];
        let mut jobs = [
            AttentionJob {
                q: &a.q,
                q_len: 40,
                q_row_stride: 64,
                blocks: &ba,
                out: &mut oa,
                out_row_stride: 64,
            },
            AttentionJob {
                q: &b.q,
                q_len: 40,
                q_row_stride: 64,
                blocks: &bb,
                out: &mut ob,
                out_row_stride: 64,
            },
        ];
        attention_batched(&mut jobs, 2, 32, 0.25).unwrap();
        let mut sa = vec![0.0; 40 * 64];
        attention(&a.q, 40, 64, &ba, 2, 32, 0.25, &mut sa, 64).unwrap();
        let mut sb = vec![0.0; 40 * 64];
        attention(&b.q, 40, 64, &bb, 2, 32, 0.25, &mut sb, 64).unwrap();
        assert_eq!(bits(&oa), bits(&sa));
        assert_eq!(bits(&ob), bits(&sb));
    }

    #[test]
    fn nan_in_a_query_row_stays_in_that_row() {
        let mut rng = Rng::new(55);
        let mut case = Case::new(&mut rng, 6, &[20], 1, 16, 0);
        case.q[2 * 16 + 3] = f32::NAN;
        let got = case.run(Isa::active(), Tiling::default(), 16);
        for i in 0..6 {
            let row = &got[i * 16..(i + 1) * 16];
            assert_eq!(row.iter().all(|v| v.is_nan()), i == 2, "row {i}: {row:?}");
            assert!(i == 2 || row.iter().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn bad_arguments_are_typed_errors() {
        let q = vec![0.0f32; 8];
        let k = vec![0.0f32; 8];
        let mut out = vec![5.0f32; 8];
        let blk = [KvBlock {
            k: &k,
            v: &k,
            len: 2,
            row_stride: 4,
        }];
        let e = attention(&q, 2, 4, &[], 1, 4, 1.0, &mut out, 4).unwrap_err();
        assert_eq!(e, KernelError::NoKeys);
        let empty = [KvBlock {
            k: &[],
            v: &[],
            len: 0,
            row_stride: 4,
        }];
        let e = attention(&q, 2, 4, &empty, 1, 4, 1.0, &mut out, 4).unwrap_err();
        assert_eq!(e, KernelError::NoKeys);
        let e = attention(&q, 2, 4, &blk, 2, 4, 1.0, &mut out, 4).unwrap_err();
        assert!(matches!(e, KernelError::Stride { .. }), "{e}");
        let e = attention(&q, 3, 4, &blk, 1, 4, 1.0, &mut out, 4).unwrap_err();
        assert!(
            matches!(e, KernelError::TooShort { ref name, .. } if name == "jobs[0].q"),
            "{e}"
        );
        let short = [KvBlock {
            k: &k,
            v: &k[..5],
            len: 2,
            row_stride: 4,
        }];
        let e = attention(&q, 2, 4, &short, 1, 4, 1.0, &mut out, 4).unwrap_err();
        assert!(
            matches!(e, KernelError::TooShort { ref name, .. } if name == "blocks[0].v"),
            "{e}"
        );
        let e = attention(&q, 2, 4, &blk, 1, 4, f32::NAN, &mut out, 4).unwrap_err();
        assert!(matches!(e, KernelError::Param { name: "scale", .. }));
        assert_eq!(out, vec![5.0; 8]);
        // No queries: nothing to do, even without keys.
        attention(&[], 0, 4, &[], 1, 4, 1.0, &mut [], 4).unwrap();
    }
}
