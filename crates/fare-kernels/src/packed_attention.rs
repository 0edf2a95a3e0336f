//! Exact softmax attention over pre-packed, immutable key/value segments ([`PackedKv`]), mixed
//! with plain row-major blocks ([`KvBlock`], e.g. the current pass's own tokens), through
//! [`attention_packed`]: per batch row, head `h` and query `i`,
//! `out[i, h] = sum_j softmax_j(scale * q[i, h] . k[j, h]) v[j, h]` over the concatenation of
//! the segments in order (no mask); head `h` occupies columns `h*head_dim..(h+1)*head_dim` of
//! every q, k, v and out row.
//!
//! This file is long (about 1200 lines, its tests in `packed_attention/tests.rs`): the packing
//! and the micro-kernels for each instruction set (AVX-512, AVX2, scalar) share one layout, so
//! a change to it is made in one place.
//!
//! # Layout of a packed segment
//! Per head, keys are grouped by [`KEY_GROUP`] (8): group `g` stores `k[8g..8g+8, c]` for
//! `c = 0..head_dim` as `head_dim` runs of 8 floats (`[group][c][8]`, zero-padded past the
//! last key). Values are stored per head in blocks of [`KEY_TILE`] keys, each block as
//! `[c / 8][key in block][c % 8]` (zero-padded past the last column), so one key tile's keys
//! and values are each one contiguous run. Both are read by broadcasts only: the layout does
//! not depend on the vector width. Memory: about the size of the plain rows.
//!
//! # Storage: f32 or bf16
//! A segment stores its values in f32 or bf16 (the [`KvDtype`] of [`PackedKv::new`]; bf16:
//! half the bytes, each value rounded to the nearest bf16, ties to even).
//! The arithmetic is the same for both: before a bf16 tile's products, the task widens its
//! keys and values into f32 scratch ([`F32x::load_bf16`], exact), once per tile for all its
//! query blocks, and the micro-kernels below read f32 as they do for an f32 segment. So a bf16
//! segment gives bit for bit what the f32 packing of its rounded values gives, on every
//! instruction set; queries, scores, softmax and sums stay f32 (f64 for the running sums).
//! Plain blocks are always packed in f32.
//!
//! # Kernel
//! Vectors run along **queries**. A task (batch row, head, up to [`SUPER_QUERIES`] queries)
//! packs its queries transposed and pre-scaled (`Q^T[c][query]`) in register blocks of 48
//! queries (AVX-512; 8 on AVX2), then walks the keys in tiles of at most [`KEY_TILE`] keys that
//! end on multiples of `KEY_TILE` packed rows and never span two segments. For each tile, and
//! for each query block while the tile's keys and values sit in L2:
//! 1. `S^T = K Q^T` by micro-tiles of 8 keys x 3 query vectors (24 accumulators; per `c`,
//!    3 vector loads of `Q^T` and 8 broadcasts of `k`),
//! 2. online softmax down the columns of `S^T` (per query lane: running max, `P = exp(S - m)`,
//!    running sum in f64), all vertical vector operations,
//! 3. `O^T = alpha O^T + V^T P^T` by micro-tiles of 8 value columns x 3 query vectors (per
//!    key, 3 vector loads of `P^T` and 8 broadcasts of `v`), the rescaling folded into the
//!    accumulator load: the micro-kernel of step 1, with other operands;
//!
//! the first query block also prefetches the next tile into L2. Finally `O^T / l` is written
//! back through register transposes. Plain blocks are packed per call (into reused per-thread
//! buffers, ~16 us for 240 rows x 256 on the dev VM), small next to the
//! `4 * q_len * len * heads * head_dim` FLOPs they take part in; a caller that keeps the
//! pass's own keys for the cache can pack them once with [`PackedKv::new`] and use them both
//! for this pass and as the new cache segment.
//!
//! # Determinism and accuracy
//! Each query lane's arithmetic never depends on its neighbours, on the query block it sits
//! in, on the number of queries or on the thread count: results are bitwise identical for any
//! rayon pool, for a query alone or in a batch, and for the same keys given packed or plain.
//! Key tiles depend only on each segment's start and length. Accuracy: f32 products and sums
//! (the scale is applied to `q` once, exp ~2 ulp, running sums in f64); tested against an f64
//! reference at `|err| <= 1e-5 * max|v|`.
//!
//! Non-finite input: a NaN in a query row makes that output row NaN; a NaN in any key or value
//! row makes every output row NaN; infinities give NaN or inf (unspecified). Never a panic.

use crate::aligned::{Aligned, AlignedBuf};
use crate::error::{mul, positive, strided, KernelError};
use crate::par::SharedMut;
use crate::simd::{exp, simd_entry, Elem, F32x};
use crate::Isa;
use half::bf16;
use rayon::prelude::*;
use std::cell::RefCell;

/// Keys per packed key group and value columns per packed value group: the height of both
/// micro-tiles (8 broadcasts per step next to 3 vector loads keeps the load ports below the
/// FMA ports).
pub const KEY_GROUP: usize = 8;
/// Most keys per online-softmax tile: the `S^T` tile of a 48-query block (`128 x 48` floats,
/// 24 KiB) stays in L1 while the 16 value micro-tiles of `P V` read it (measured best of
/// 64/128/256 on the dev VM).
pub const KEY_TILE: usize = 128;
/// Calls with fewer floating-point operations (`4 * q_len * keys * heads * head_dim` summed
/// over the jobs) run on the calling thread: about 50 us of work at 150 GFLOP/s per core.
/// An action pass's 32 queries over ~1000 cached keys (33 MFLOP) and a video row's 240
/// queries over 64 text keys (16 MFLOP) split over the heads; 32 queries over the text
/// (2 MFLOP) do not. As for [`PackedLinear`](crate::PackedLinear), work stealing keeps the
/// cost of a split that finds no idle peer to a few microseconds.
pub const PARALLEL_MIN_FLOPS: usize = 8_000_000;
/// Queries per task (rounded down to whole register blocks): a task walks the keys once and
/// runs all its query blocks over each key tile while the tile's keys and values (128 KiB at
/// `head_dim` 128) sit in L2, so long caches are streamed from memory once per head, not
/// once per 48 queries. 240 = the video tokens of one batch row (5 blocks on AVX-512).
pub const SUPER_QUERIES: usize = 240;
/// Largest query block of any instruction set (lanes x query vectors), for stack arrays.
const MAX_QUERY_BLOCK: usize = 64;
/// Room for the per-query state of a task on every instruction set.
const MAX_SUPER: usize = 256;

const _: () = assert!(KEY_TILE.is_multiple_of(KEY_GROUP) && SUPER_QUERIES <= MAX_SUPER);

/// Query vectors per block for an instruction set with `lanes` lanes: 3 zmm (24 accumulators
/// of 32 registers), 1 ymm (8 of 16), 4 scalars.
fn query_vectors(lanes: usize) -> usize {
    match lanes {
        16 => 3,
        8 => 1,
        _ => 4,
    }
}

/// Queries per task on `isa`: whole register blocks, about [`SUPER_QUERIES`].
fn super_block(isa: Isa) -> usize {
    let lanes = match isa {
        Isa::Avx512 => 16,
        Isa::Avx2 => 8,
        Isa::Scalar => 1,
    };
    let block = lanes * query_vectors(lanes);
    block * (SUPER_QUERIES / block).max(1)
}

/// One immutable segment of a KV cache: `len` rows of keys and values, `row_stride` apart
/// (the same stride for both), each row holding all heads (`heads * head_dim` values used).
#[derive(Clone, Copy, Debug)]
pub struct KvBlock<'a> {
    /// Keys, `[len, row_stride]` (at least `(len-1)*row_stride + heads*head_dim` elements).
    pub k: &'a [f32],
    /// Values, same layout as `k`.
    pub v: &'a [f32],
    /// Number of key/value rows.
    pub len: usize,
    /// Elements between consecutive rows.
    pub row_stride: usize,
}

/// The element type a [`PackedKv`] stores its keys and values in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum KvDtype {
    /// 32-bit floats, as given.
    #[default]
    F32,
    /// bfloat16, each value rounded to the nearest (ties to even) when packed: half the bytes.
    /// The kernel widens them back to f32 (exact) and computes in f32.
    Bf16,
}

impl KvDtype {
    /// Bytes per stored value.
    pub fn size(self) -> usize {
        match self {
            KvDtype::F32 => 4,
            KvDtype::Bf16 => 2,
        }
    }
}

/// The packed keys and values, in one element type.
#[derive(Clone, Debug)]
enum KvData {
    F32 { k: AlignedBuf, v: AlignedBuf },
    Bf16 { k: Aligned<bf16>, v: Aligned<bf16> },
}

impl Default for KvData {
    fn default() -> Self {
        KvData::F32 {
            k: AlignedBuf::default(),
            v: AlignedBuf::default(),
        }
    }
}

/// One immutable KV-cache segment packed for [`attention_packed`] (see the module docs for
/// the layout), its values stored in f32 or bf16 ([`KvDtype`]): build it once when the
/// segment is written, per layer and batch row, and pass it to every later call. Immutable
/// and `Sync`.
#[derive(Clone, Debug, Default)]
pub struct PackedKv {
    len: usize,
    heads: usize,
    head_dim: usize,
    /// Key groups per head: `ceil(len / KEY_GROUP)`.
    groups: usize,
    /// Value column groups per head: `ceil(head_dim / KEY_GROUP)`.
    dgroups: usize,
    data: KvData,
}

impl PackedKv {
    /// Packs `len` key and value rows (`row_stride` apart, the same stride for both, each
    /// using `heads * head_dim` values; the layout of [`KvBlock`]), stored as `dtype` (bf16:
    /// each value rounded to the nearest, ties to even).
    pub fn new(
        k: &[f32],
        v: &[f32],
        len: usize,
        row_stride: usize,
        heads: usize,
        head_dim: usize,
        dtype: KvDtype,
    ) -> Result<Self, KernelError> {
        let block = KvBlock {
            k,
            v,
            len,
            row_stride,
        };
        Self::from_block(&block, heads, head_dim, dtype)
    }

    /// Packs a [`KvBlock`] storing the values as `dtype` (see [`PackedKv::new`]).
    pub fn from_block(
        block: &KvBlock<'_>,
        heads: usize,
        head_dim: usize,
        dtype: KvDtype,
    ) -> Result<Self, KernelError> {
        let mut p = PackedKv::default();
        p.repack(block, heads, head_dim, dtype)?;
        Ok(p)
    }

    /// Packs the rows of `block` into `self` storing the values as `dtype`, reusing its
    /// buffers when it already holds that type. On error `self` is unchanged.
    pub fn repack(
        &mut self,
        block: &KvBlock<'_>,
        heads: usize,
        head_dim: usize,
        dtype: KvDtype,
    ) -> Result<(), KernelError> {
        let KvBlock {
            k,
            v,
            len,
            row_stride,
        } = *block;
        positive("heads", heads)?;
        positive("head_dim", head_dim)?;
        let used = mul(heads, head_dim, "heads")?;
        for (name, buf) in [("k", k), ("v", v)] {
            strided(
                || name.into(),
                || "row_stride".into(),
                buf.len(),
                len,
                row_stride,
                used,
            )?;
        }
        let groups = len.div_ceil(KEY_GROUP);
        let dgroups = head_dim.div_ceil(KEY_GROUP);
        let k_len = mul(mul(heads * groups, head_dim, "k")?, KEY_GROUP, "k")?;
        let v_len = mul(mul(heads * dgroups, len, "v")?, KEY_GROUP, "v")?;
        // Validated: from here on nothing fails.
        let shape = PackShape {
            len,
            row_stride,
            heads,
            head_dim,
            groups,
        };
        match (dtype, &mut self.data) {
            (KvDtype::F32, KvData::F32 { k: kd, v: vd }) => {
                pack_rows(k, v, shape, kd.sized(k_len), vd.sized(v_len));
            }
            (KvDtype::Bf16, KvData::Bf16 { k: kd, v: vd }) => {
                pack_rows(k, v, shape, kd.sized(k_len), vd.sized(v_len));
            }
            (KvDtype::F32, _) => {
                let (mut kd, mut vd) = (AlignedBuf::default(), AlignedBuf::default());
                pack_rows(k, v, shape, kd.sized(k_len), vd.sized(v_len));
                self.data = KvData::F32 { k: kd, v: vd };
            }
            (KvDtype::Bf16, _) => {
                let (mut kd, mut vd) = (Aligned::<bf16>::default(), Aligned::<bf16>::default());
                pack_rows(k, v, shape, kd.sized(k_len), vd.sized(v_len));
                self.data = KvData::Bf16 { k: kd, v: vd };
            }
        }
        self.len = len;
        self.heads = heads;
        self.head_dim = head_dim;
        self.groups = groups;
        self.dgroups = dgroups;
        Ok(())
    }

    /// Key/value rows held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the segment holds no rows.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Heads per row.
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// Values per head.
    pub fn head_dim(&self) -> usize {
        self.head_dim
    }

    /// The element type the keys and values are stored in.
    pub fn dtype(&self) -> KvDtype {
        match self.data {
            KvData::F32 { .. } => KvDtype::F32,
            KvData::Bf16 { .. } => KvDtype::Bf16,
        }
    }

    /// Heap bytes held (half as many values' worth in bf16).
    pub fn bytes(&self) -> usize {
        match &self.data {
            KvData::F32 { k, v } => k.capacity_bytes() + v.capacity_bytes(),
            KvData::Bf16 { k, v } => k.capacity_bytes() + v.capacity_bytes(),
        }
    }

    /// Offset (in values) of key group `g` of head `h` (`head_dim * KEY_GROUP` values).
    fn k_off(&self, h: usize, g: usize) -> usize {
        debug_assert!(h < self.heads && g < self.groups);
        (h * self.groups + g) * self.head_dim * KEY_GROUP
    }

    /// Offset (in values) of column group `cg` of head `h` from key `t` on (`KEY_GROUP`
    /// values per key, contiguous up to the end of `t`'s block of [`KEY_TILE`] keys); column
    /// group `cg + 1` of the same keys lies `v_rows(t) * KEY_GROUP` values further.
    fn v_off(&self, h: usize, cg: usize, t: usize) -> usize {
        debug_assert!(h < self.heads && cg < self.dgroups && t < self.len);
        let (kb, tb) = (t / KEY_TILE, t % KEY_TILE);
        let dpad = self.dgroups * KEY_GROUP;
        h * self.len * dpad + kb * KEY_TILE * dpad + (cg * self.v_rows(t) + tb) * KEY_GROUP
    }

    /// Keys in the value block of key `t`.
    fn v_rows(&self, t: usize) -> usize {
        let kb = t / KEY_TILE;
        KEY_TILE.min(self.len - kb * KEY_TILE)
    }

    /// Address of the value at offset `off` (for prefetching; never dereferenced there) and
    /// the bytes per value.
    fn addr(&self, keys: bool, off: usize) -> (*const u8, usize) {
        let (p, size) = match &self.data {
            KvData::F32 { k, v } => {
                let b = if keys { k } else { v };
                (b.as_slice().as_ptr().cast::<u8>(), 4)
            }
            KvData::Bf16 { k, v } => {
                let b = if keys { k } else { v };
                (b.as_slice().as_ptr().cast::<u8>(), 2)
            }
        };
        (p.wrapping_add(off * size), size)
    }
}

/// The sizes [`pack_rows`] packs with (validated by [`PackedKv::repack`]).
#[derive(Clone, Copy)]
struct PackShape {
    len: usize,
    row_stride: usize,
    heads: usize,
    head_dim: usize,
    groups: usize,
}

/// Writes the packed keys `kd` and values `vd` of the validated rows `k`, `v` (every element:
/// data or padding zeros), each value converted by [`Elem::from_f32`].
fn pack_rows<E: Elem>(k: &[f32], v: &[f32], shape: PackShape, kd: &mut [E], vd: &mut [E]) {
    let PackShape {
        len,
        row_stride,
        heads,
        head_dim: d,
        groups,
    } = shape;
    let g = KEY_GROUP;
    let dpad = d.div_ceil(g) * g;
    for h in 0..heads {
        // Keys: group gi is the transpose of its (up to) 8 rows, zero rows past `len`.
        for (gi, dst) in kd[h * groups * d * g..(h + 1) * groups * d * g]
            .chunks_exact_mut(d * g)
            .enumerate()
        {
            let n = g.min(len - gi * g);
            let mut rows = [k.as_ptr(); KEY_GROUP];
            for (i, r) in rows.iter_mut().enumerate().take(n) {
                // SAFETY: row gi*g+i < len, head columns: inside the validated `k`.
                *r = unsafe { k.as_ptr().add((gi * g + i) * row_stride + h * d) };
            }
            for (c, chunk) in dst.chunks_exact_mut(g).enumerate() {
                if n == g {
                    for (x, r) in chunk.iter_mut().zip(&rows) {
                        // SAFETY: c < d elements of a validated row (see above).
                        *x = E::from_f32(unsafe { *r.add(c) });
                    }
                } else {
                    for (i, x) in chunk.iter_mut().enumerate() {
                        *x = if i < n {
                            // SAFETY: c < d elements of a validated row (see above).
                            E::from_f32(unsafe { *rows[i].add(c) })
                        } else {
                            E::default()
                        };
                    }
                }
            }
        }
        // Values: key block kb holds `rows` keys as [column group][key in block][8], written
        // in that (sequential) order.
        let head_v = &mut vd[h * len * dpad..(h + 1) * len * dpad];
        for (kb, block) in head_v.chunks_mut(KEY_TILE * dpad).enumerate() {
            let rows = block.len() / dpad;
            for (cg, dst) in block.chunks_exact_mut(rows * g).enumerate() {
                let c0 = cg * g;
                let w = g.min(d - c0);
                for (tb, out) in dst.chunks_exact_mut(g).enumerate() {
                    let at = (kb * KEY_TILE + tb) * row_stride + h * d + c0;
                    for (o, &x) in out[..w].iter_mut().zip(&v[at..at + w]) {
                        *o = E::from_f32(x);
                    }
                    out[w..].fill(E::default());
                }
            }
        }
    }
}

/// One segment of keys/values for [`attention_packed`].
#[derive(Clone, Copy, Debug)]
pub enum KvSegment<'a> {
    /// Rows `start..start + len` of a packed segment (a partly evicted segment keeps its
    /// packing and shows only its tail).
    Packed {
        /// The packed rows.
        kv: &'a PackedKv,
        /// First visible row.
        start: usize,
        /// Visible rows.
        len: usize,
    },
    /// Plain rows, packed by the call (the current pass's own keys, text keys).
    Plain(KvBlock<'a>),
}

impl<'a> From<&'a PackedKv> for KvSegment<'a> {
    /// All rows of a packed segment.
    fn from(kv: &'a PackedKv) -> Self {
        KvSegment::Packed {
            kv,
            start: 0,
            len: kv.len(),
        }
    }
}

impl<'a> From<KvBlock<'a>> for KvSegment<'a> {
    fn from(b: KvBlock<'a>) -> Self {
        KvSegment::Plain(b)
    }
}

/// The queries and output of one batch row, for [`attention_packed`].
#[derive(Debug)]
pub struct PackedAttentionJob<'a> {
    /// Queries, `q_len` rows `q_row_stride` apart.
    pub q: &'a [f32],
    /// Number of query rows.
    pub q_len: usize,
    /// Elements between consecutive query rows.
    pub q_row_stride: usize,
    /// The key/value segments, attended in order.
    pub segments: &'a [KvSegment<'a>],
    /// Output, `q_len` rows `out_row_stride` apart; only the head columns are written.
    pub out: &'a mut [f32],
    /// Elements between consecutive output rows.
    pub out_row_stride: usize,
}

/// `out = softmax(scale * q k^T) v` per head and batch row over each job's segments (see the
/// module docs). Validates everything first: on error nothing has been written.
pub fn attention_packed(
    jobs: &mut [PackedAttentionJob<'_>],
    heads: usize,
    head_dim: usize,
    scale: f32,
) -> Result<(), KernelError> {
    positive("heads", heads)?;
    positive("head_dim", head_dim)?;
    if !scale.is_finite() {
        return Err(KernelError::Param {
            name: "scale",
            requirement: "finite",
        });
    }
    let used = mul(heads, head_dim, "heads")?;
    let mut flops = 0u128;
    for (ji, job) in jobs.iter().enumerate() {
        let keys = check_job(job, ji, heads, head_dim, used)?;
        flops += 4 * job.q_len as u128 * keys as u128 * used as u128;
    }
    // Pack the plain blocks into this thread's reusable buffers.
    let mut pool = PLAIN.with(|c| c.take());
    let mut n_plain = 0;
    for job in jobs.iter() {
        for s in job.segments {
            if let KvSegment::Plain(b) = s {
                if pool.len() <= n_plain {
                    pool.push(PackedKv::default());
                }
                if let Err(e) = pool[n_plain].repack(b, heads, head_dim, KvDtype::F32) {
                    PLAIN.with(|c| c.replace(pool));
                    return Err(e);
                }
                n_plain += 1;
            }
        }
    }
    let isa = crate::simd::usable(Isa::active());
    {
        let mut plain = pool.iter();
        let ctxs: Vec<JobCtx<'_>> = jobs
            .iter_mut()
            .map(|j| {
                let segs: Vec<Seg<'_>> = j
                    .segments
                    .iter()
                    .map(|s| match *s {
                        KvSegment::Packed { kv, start, len } => Seg { kv, start, len },
                        KvSegment::Plain(b) => Seg {
                            // One packing per plain segment was made above, in this order.
                            kv: plain.next().unwrap_or(&EMPTY),
                            start: 0,
                            len: b.len,
                        },
                    })
                    .collect();
                let tiles = key_tiles(&segs);
                JobCtx {
                    q: j.q.as_ptr(),
                    q_rs: j.q_row_stride,
                    out: SharedMut(j.out.as_mut_ptr()),
                    out_rs: j.out_row_stride,
                    segs,
                    tiles,
                }
            })
            .collect();
        let qb = super_block(isa);
        let mut tasks = Vec::new();
        for (ji, j) in jobs.iter().enumerate() {
            for h in 0..heads {
                let mut q0 = 0;
                while q0 < j.q_len {
                    let mq = qb.min(j.q_len - q0);
                    tasks.push((ji, h, q0, mq));
                    q0 += mq;
                }
            }
        }
        let run = |&(ji, h, q0, mq): &(usize, usize, usize, usize)| {
            // SAFETY: every job was validated for (heads, head_dim); the task reads rows
            // q0..q0+mq <= q_len of its job's queries and writes only those rows' columns of
            // head h, disjoint from every other task; its tiles lie inside its segments.
            unsafe { task_entry(isa, &ctxs[ji], h, q0, mq, head_dim, scale) }
        };
        if tasks.len() <= 1 || flops < PARALLEL_MIN_FLOPS as u128 {
            tasks.iter().for_each(run);
        } else {
            tasks.par_iter().for_each(run);
        }
    }
    PLAIN.with(|c| c.replace(pool));
    Ok(())
}

/// Visible rows of one packed segment.
#[derive(Clone, Copy)]
struct Seg<'a> {
    kv: &'a PackedKv,
    start: usize,
    len: usize,
}

/// Keys `t0..t1` (packed-row coordinates) of segment `seg`: one online-softmax step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct KeyTile {
    seg: usize,
    t0: usize,
    t1: usize,
}

/// Splits each segment into tiles that end at multiples of [`KEY_TILE`] packed rows (the
/// packed value blocks), so every tile's keys and values are contiguous; depends only on the
/// segments' starts and lengths.
fn key_tiles(segs: &[Seg<'_>]) -> Vec<KeyTile> {
    let mut tiles = Vec::new();
    for (si, s) in segs.iter().enumerate() {
        let end = s.start + s.len;
        let mut t0 = s.start;
        while t0 < end {
            let t1 = end.min((t0 / KEY_TILE + 1) * KEY_TILE);
            tiles.push(KeyTile { seg: si, t0, t1 });
            t0 = t1;
        }
    }
    tiles
}

/// Validates two buffers `(name, len, stride name, stride)` of job `ji` (of its segment `seg`,
/// if given), each `rows` rows of `used` values; errors name them `jobs[ji].name` or
/// `jobs[ji].segments[seg].name`.
fn check_rows(
    ji: usize,
    seg: Option<usize>,
    bufs: [(&str, usize, &str, usize); 2],
    rows: usize,
    used: usize,
) -> Result<(), KernelError> {
    let at = |name: &str| match seg {
        Some(si) => format!("jobs[{ji}].segments[{si}].{name}"),
        None => format!("jobs[{ji}].{name}"),
    };
    for (name, len, stride_name, stride) in bufs {
        strided(|| at(name), || at(stride_name), len, rows, stride, used)?;
    }
    Ok(())
}

/// Validates one job; returns its key count.
fn check_job(
    job: &PackedAttentionJob<'_>,
    ji: usize,
    heads: usize,
    head_dim: usize,
    used: usize,
) -> Result<usize, KernelError> {
    let (q, out) = (job.q.len(), job.out.len());
    let (q_rs, out_rs) = (job.q_row_stride, job.out_row_stride);
    let bufs = [
        ("q", q, "q_row_stride", q_rs),
        ("out", out, "out_row_stride", out_rs),
    ];
    check_rows(ji, None, bufs, job.q_len, used)?;
    let mut total = 0usize;
    for (si, s) in job.segments.iter().enumerate() {
        let len = match *s {
            KvSegment::Packed { kv, start, len } => {
                for (what, want, got) in [
                    ("heads", heads, kv.heads),
                    ("head_dim", head_dim, kv.head_dim),
                ] {
                    // An empty packed segment carries no dimensions worth checking.
                    if want != got && !kv.is_empty() {
                        return Err(KernelError::Mismatch {
                            name: format!("jobs[{ji}].segments[{si}].{what}"),
                            expected: want,
                            actual: got,
                        });
                    }
                }
                let needed = start
                    .checked_add(len)
                    .ok_or(KernelError::Overflow { name: "segments" })?;
                if needed > kv.len {
                    return Err(KernelError::TooShort {
                        name: format!("jobs[{ji}].segments[{si}]"),
                        needed,
                        actual: kv.len,
                    });
                }
                len
            }
            KvSegment::Plain(b) => {
                let rs = b.row_stride;
                let bufs = [
                    ("k", b.k.len(), "row_stride", rs),
                    ("v", b.v.len(), "row_stride", rs),
                ];
                check_rows(ji, Some(si), bufs, b.len, used)?;
                b.len
            }
        };
        total = total
            .checked_add(len)
            .ok_or(KernelError::Overflow { name: "segments" })?;
    }
    if total == 0 && job.q_len > 0 {
        return Err(KernelError::NoKeys);
    }
    Ok(total)
}

thread_local! {
    /// Per-thread packings of plain blocks, reused across calls.
    static PLAIN: RefCell<Vec<PackedKv>> = const { RefCell::new(Vec::new()) };
    /// Per-thread task scratch: `Q^T`, the `S^T`/`P^T` tile and the `O^T` accumulator.
    static SCRATCH: RefCell<AlignedBuf> = RefCell::new(AlignedBuf::default());
}

/// Everything a task needs from its job.
struct JobCtx<'a> {
    q: *const f32,
    q_rs: usize,
    out: SharedMut,
    out_rs: usize,
    segs: Vec<Seg<'a>>,
    tiles: Vec<KeyTile>,
}

// SAFETY: `q` points into a slice borrowed for the whole call and is only read; `out` is only
// written through disjoint (query rows x head columns) rectangles, one per task.
unsafe impl Sync for JobCtx<'_> {}

/// Stands in for a missing plain packing (never used: there is one per plain segment).
static EMPTY: PackedKv = PackedKv {
    len: 0,
    heads: 0,
    head_dim: 0,
    groups: 0,
    dgroups: 0,
    data: KvData::F32 {
        k: AlignedBuf::EMPTY,
        v: AlignedBuf::EMPTY,
    },
};

simd_entry!(unsafe fn task_entry(job: &JobCtx<'_>, h: usize, q0: usize, mq: usize, d: usize,
    scale: f32) => task_v);

/// Picks the query-block width of the instruction set.
///
/// # Safety
/// As [`task_g`].
#[inline(always)]
unsafe fn task_v<V: F32x>(job: &JobCtx<'_>, h: usize, q0: usize, mq: usize, d: usize, scale: f32) {
    // SAFETY: forwarded.
    unsafe {
        match V::LANES {
            16 => task_g::<V, 3>(job, h, q0, mq, d, scale),
            8 => task_g::<V, 1>(job, h, q0, mq, d, scale),
            _ => task_g::<V, 4>(job, h, q0, mq, d, scale),
        }
    }
}

/// One (job, head, query super-block) task; `NQ` query vectors per register block (see the
/// module docs).
///
/// # Safety
/// The job was validated for `d` and its head count, `h` is a head, `q0 + mq <= q_len`,
/// `1 <= mq <= super_block`, and no other thread touches this task's output rectangle.
#[inline(always)]
unsafe fn task_g<V: F32x, const NQ: usize>(
    job: &JobCtx<'_>,
    h: usize,
    q0: usize,
    mq: usize,
    d: usize,
    scale: f32,
) {
    let l = V::LANES;
    let ld = NQ * l;
    let nsub = mq.div_ceil(ld);
    debug_assert!(ld <= MAX_QUERY_BLOCK && nsub * ld <= MAX_SUPER && mq > 0);
    let g = KEY_GROUP;
    let dpad = d.div_ceil(g) * g;
    let (qt_len, st_len, ot_len) = (nsub * d * ld, KEY_TILE * ld, nsub * dpad * ld);
    // Taken out of the thread-local (closures would not inherit the target features).
    let mut buf = SCRATCH.with(|c| c.take());
    // S^T and O^T are written before they are read (the first tile starts O^T from zero);
    // the transpose staging block needs no clearing either; the zero row must be zero.
    let stage_len = l * l;
    // Room for one tile's keys and values widened to f32 when a segment holds bf16 (written
    // per tile before they are read).
    let widen = job.segs.iter().any(|s| s.kv.dtype() == KvDtype::Bf16);
    let (wk_len, wv_len) = if widen {
        (KEY_TILE * d, KEY_TILE * dpad)
    } else {
        (0, 0)
    };
    buf.ensure(qt_len + st_len + ot_len + wk_len + wv_len + stage_len + d);
    let (qt, rest) = buf.as_mut_slice().split_at_mut(qt_len);
    let (st, rest) = rest.split_at_mut(st_len);
    let (ot, rest) = rest.split_at_mut(ot_len);
    let (wk, rest) = rest.split_at_mut(wk_len);
    let (wv, rest) = rest.split_at_mut(wv_len);
    let (wk, wv) = (wk.as_mut_ptr(), wv.as_mut_ptr());
    let (stage, zero) = rest.split_at_mut(stage_len);
    zero.fill(0.0);
    let transposed = d.is_multiple_of(l);
    // Q^T per register block b: rows c of ld lanes, scaled; padding lanes are 0 (their
    // scores are 0 and their outputs are dropped).
    if transposed {
        // LANES x LANES blocks through registers: queries j*l.. (zero rows past mq), columns c0...
        let mut rows = [zero.as_ptr(); crate::simd::MAX_LANES];
        for b in 0..nsub {
            for j in 0..NQ {
                for (r, row) in rows.iter_mut().enumerate().take(l) {
                    let i = b * ld + j * l + r;
                    *row = if i < mq {
                        // SAFETY: row q0+i < q_len, head columns inside the validated q slice.
                        unsafe { job.q.add((q0 + i) * job.q_rs + h * d) }
                    } else {
                        zero.as_ptr()
                    };
                }
                for c0 in (0..d).step_by(l) {
                    // SAFETY: each row pointer addresses d readable floats (c0 + l <= d); the
                    // stage holds l*l floats; qt rows (b, c0+x) have ld >= (j+1)*l lanes.
                    unsafe {
                        V::transpose_block(&rows[..l], c0, stage.as_mut_ptr());
                        let sc = V::splat(scale);
                        for x in 0..l {
                            V::load(stage.as_ptr().add(x * l))
                                .mul(sc)
                                .store(qt.as_mut_ptr().add((b * d + c0 + x) * ld + j * l));
                        }
                    }
                }
            }
        }
    } else {
        qt.fill(0.0);
        for i in 0..mq {
            // SAFETY: row q0+i < q_len, head columns inside the validated q slice.
            let row =
                unsafe { std::slice::from_raw_parts(job.q.add((q0 + i) * job.q_rs + h * d), d) };
            let (b, lane) = (i / ld, i % ld);
            let dst = &mut qt[b * d * ld..(b + 1) * d * ld];
            for (c, &x) in row.iter().enumerate() {
                dst[c * ld + lane] = x * scale;
            }
        }
    }
    let mut m = [f32::NEG_INFINITY; MAX_SUPER];
    let mut alpha = [0.0f32; MAX_SUPER];
    let mut tsum = [0.0f32; MAX_SUPER];
    let mut lsum = [0.0f64; MAX_SUPER];
    let (qt, st, ot) = (qt.as_ptr(), st.as_mut_ptr(), ot.as_mut_ptr());
    for (ti, tile) in job.tiles.iter().enumerate() {
        let kv = job.segs[tile.seg].kv;
        let g0 = tile.t0 / g;
        let g1 = tile.t1.div_ceil(g);
        let r0 = tile.t0 - g0 * g;
        let n = tile.t1 - tile.t0;
        let first = ti == 0;
        // SAFETY: the tile's groups g0..g1 and keys t0..t1 lie inside the packed segment
        // (key_tiles of a validated job) and head h is one of its heads; wk and wv hold
        // KEY_TILE * d and KEY_TILE * dpad floats whenever a segment holds bf16.
        let (k0, v0, v_step) = unsafe { tile_f32::<V>(kv, h, (g0, g1), (tile.t0, n), (wk, wv)) };
        // The next tile's keys and values (their addresses and bytes per value), fetched
        // into L2 by the first block's kernels.
        let (next_k, next_v) = match job.tiles.get(ti + 1) {
            Some(nt) => {
                let nkv = job.segs[nt.seg].kv;
                (nkv.addr(true, nkv.k_off(h, nt.t0 / g)), Some((nkv, nt.t0)))
            }
            None => ((std::ptr::null(), 0), None),
        };
        for b in 0..nsub {
            let mb = (mq - b * ld).min(ld);
            let nq = mb.div_ceil(l);
            let pf = b == 0 && next_v.is_some();
            let lanes = b * ld..b * ld + nq * l;
            // SAFETY: (the block) the tile's f32 keys k0 (groups g0..g1, at most KEY_TILE / g of them)
            // and values v0 (dpad / g column groups v_step apart) are readable; S^T rows stay
            // under KEY_TILE rows of ld floats; block b's Q^T
            // (d rows) and O^T (dpad rows) lie inside their buffers; every vector access covers
            // nq <= NQ vectors of a row of ld floats; prefetch addresses are never dereferenced.
            unsafe {
                let q = qt.add(b * d * ld);
                // S^T = K Q^T, one key group (8 rows of S^T) at a time.
                for gi in g0..g1 {
                    let (nk, size) = next_k;
                    let op = Outer {
                        b: k0.add((gi - g0) * d * g),
                        a: q,
                        steps: d,
                        ld,
                        out: st.add((gi - g0) * g * ld),
                        rescale: None,
                        next: nk.wrapping_add((gi - g0) * d * g * size),
                        next_step: g * size,
                    };
                    outer_tile::<V>(nq, pf, op);
                }
                let p = st.add(r0 * ld);
                softmax_cols::<V>(
                    p,
                    n,
                    ld,
                    nq,
                    &mut m[lanes.clone()],
                    &mut alpha[lanes.clone()],
                    &mut tsum[lanes.clone()],
                );
                for i in lanes.clone() {
                    lsum[i] = lsum[i] * f64::from(alpha[i]) + f64::from(tsum[i]);
                }
                let o_blk = ot.add(b * dpad * ld);
                let a = alpha.as_ptr().add(b * ld);
                // O^T = alpha O^T + V^T P^T, one value column group (8 rows of O^T) at a time;
                // the first tile starts from zero.
                let rescale = (!first).then_some(a);
                for cg in 0..dpad / g {
                    let (next, size) = match next_v {
                        Some((nkv, t)) => nkv.addr(false, nkv.v_off(h, cg, t)),
                        None => (std::ptr::null(), 0),
                    };
                    let op = Outer {
                        b: v0.add(cg * v_step),
                        a: p,
                        steps: n,
                        ld,
                        out: o_blk.add(cg * g * ld),
                        rescale,
                        next,
                        next_step: g * size,
                    };
                    outer_tile::<V>(nq, pf, op);
                }
            }
        }
    }
    let mut inv = [0.0f32; MAX_SUPER];
    for (x, l_i) in inv.iter_mut().zip(&lsum).take(mq) {
        *x = (1.0 / l_i) as f32;
    }
    if transposed {
        let mut rows = [zero.as_ptr(); crate::simd::MAX_LANES];
        for b in 0..nsub {
            for j in 0..NQ {
                let first = b * ld + j * l;
                if first >= mq {
                    break;
                }
                let cnt = l.min(mq - first);
                for c0 in (0..d).step_by(l) {
                    // SAFETY: O^T rows (b, c0+r) hold ld >= (j+1)*l lanes; the stage holds l*l
                    // floats; output rows q0+first+x < q0+mq, columns h*d+c0.. +l <= (h+1)*d:
                    // inside the validated slice and written by this task only.
                    unsafe {
                        for (r, row) in rows.iter_mut().enumerate().take(l) {
                            *row = ot.add((b * dpad + c0 + r) * ld + j * l);
                        }
                        V::transpose_block(&rows[..l], 0, stage.as_mut_ptr());
                        for x in 0..cnt {
                            let i = first + x;
                            let dst = job.out.0.add((q0 + i) * job.out_rs + h * d + c0);
                            V::load(stage.as_ptr().add(x * l))
                                .mul(V::splat(inv[i]))
                                .store(dst);
                        }
                    }
                }
            }
        }
    } else {
        for (i, &inv_i) in inv.iter().enumerate().take(mq) {
            let (b, lane) = (i / ld, i % ld);
            // SAFETY: row q0+i, columns h*d..(h+1)*d of the output: inside the validated slice
            // and written by this task only; block b's O^T holds dpad >= d rows of ld floats.
            unsafe {
                let dst = job.out.0.add((q0 + i) * job.out_rs + h * d);
                let src = ot.add(b * dpad * ld + lane);
                for c in 0..d {
                    *dst.add(c) = *src.add(c * ld) * inv_i;
                }
            }
        }
    }
    SCRATCH.with(|c| c.replace(buf));
}

/// The f32 keys and values of the tile `t0..t0 + n` (key groups `g0..g1`) of head `h` of
/// `kv`: `(k, v, v_step)` with `k` the keys from group `g0` on (`head_dim * KEY_GROUP` floats
/// per group) and `v` the values of column group 0 from key `t0` on (`KEY_GROUP` floats per
/// key), column group `cg` starting `cg * v_step` floats further. f32 data is read in place;
/// bf16 data is widened (exactly) into `wk` and `wv` first, so the micro-kernels always read
/// f32 and give the bits of f32 packing of the widened values.
///
/// # Safety
/// `h < kv.heads`, the tile lies inside one [`KEY_TILE`] block of `kv`'s rows
/// (`g0 = t0 / KEY_GROUP`, `g1 = ceil((t0 + n) / KEY_GROUP)`, `n >= 1`); for bf16 data `wk`
/// and `wv` hold `KEY_TILE * head_dim` and `KEY_TILE * dpad` writable floats.
#[inline(always)]
unsafe fn tile_f32<V: F32x>(
    kv: &PackedKv,
    h: usize,
    (g0, g1): (usize, usize),
    (t0, n): (usize, usize),
    (wk, wv): (*mut f32, *mut f32),
) -> (*const f32, *const f32, usize) {
    let g = KEY_GROUP;
    let (k_off, v_off) = (kv.k_off(h, g0), kv.v_off(h, 0, t0));
    // SAFETY: the offsets address the tile's packed values (contract); the widened copies
    // fit wk and wv: (g1 - g0) <= KEY_TILE / g groups of head_dim * g keys' values and
    // dgroups column groups of n <= KEY_TILE keys.
    unsafe {
        match &kv.data {
            KvData::F32 { k, v } => (
                k.as_slice().as_ptr().add(k_off),
                v.as_slice().as_ptr().add(v_off),
                kv.v_rows(t0) * g,
            ),
            KvData::Bf16 { k, v } => {
                let (k, v) = (k.as_slice().as_ptr(), v.as_slice().as_ptr());
                widen::<V>(k.add(k_off), wk, (g1 - g0) * kv.head_dim * g);
                for cg in 0..kv.dgroups {
                    widen::<V>(v.add(kv.v_off(h, cg, t0)), wv.add(cg * n * g), n * g);
                }
                (wk.cast_const(), wv.cast_const(), n * g)
            }
        }
    }
}

/// Widens `len` bf16 values at `src` into f32 at `dst` ([`F32x::load_bf16`]; the same exact
/// widening, one value at a time, for the tail).
///
/// # Safety
/// `len` readable values at `src`, `len` writable floats at `dst`.
#[inline(always)]
unsafe fn widen<V: F32x>(src: *const bf16, dst: *mut f32, len: usize) {
    let l = V::LANES;
    let mut i = 0;
    // SAFETY: every access is below len (contract).
    unsafe {
        while i + l <= len {
            <bf16 as Elem>::load::<V>(src.add(i)).store(dst.add(i));
            i += l;
        }
        while i < len {
            *dst.add(i) = Elem::to_f32(*src.add(i));
            i += 1;
        }
    }
}

/// The operands of one [`outer_block`]: `out[i][..] = r * out[i][..] + sum_t b[t][i] *
/// a[t][..]` over `steps` steps, `a` and `out` rows `ld` apart, `r = rescale` per query lane
/// (`None`: start from zero), prefetching from `next` on, `next_step` bytes per step.
#[derive(Clone, Copy)]
struct Outer {
    b: *const f32,
    a: *const f32,
    steps: usize,
    ld: usize,
    out: *mut f32,
    rescale: Option<*const f32>,
    next: *const u8,
    next_step: usize,
}

/// [`outer_block`] for `nq` (1 to 4) query vectors, prefetching when `pf`.
///
/// # Safety
/// As [`outer_block`] with `NQ = nq`.
#[inline(always)]
unsafe fn outer_tile<V: F32x>(nq: usize, pf: bool, op: Outer) {
    macro_rules! call {
        ($n:literal) => {
            if pf {
                outer_block::<V, $n, true>(op)
            } else {
                outer_block::<V, $n, false>(op)
            }
        };
    }
    // SAFETY: forwarded; nq <= NQ of every call below.
    unsafe {
        match nq {
            1 => call!(1),
            2 => call!(2),
            3 => call!(3),
            _ => call!(4),
        }
    }
}

/// The micro-kernel of both tile products ([`Outer`]) for the `KEY_GROUP` rows `i` of one
/// packed group and `NQ` query vectors, by `KEY_GROUP` broadcasts of `b` and `NQ` vector loads
/// of `a` per step `t`:
/// - `S^T` for 8 keys: `b` a packed key group, `a = Q^T`, `steps = d`, no rescale;
/// - `O^T` for 8 value columns: `b` a packed value column group, `a = P^T`, `steps` = the
///   tile's keys, `rescale = alpha` (none on the first tile).
///
/// With `PF`, also prefetches `steps` runs of `next_step` bytes from `next` on into L2 (the
/// next tile's `steps * KEY_GROUP` values, f32 or bf16).
///
/// # Safety
/// `b` holds `steps * KEY_GROUP` floats; `a` has `steps` rows `ld` apart and `out` `KEY_GROUP`
/// rows `ld` apart, each with `NQ * LANES` valid floats; `rescale`, when given, holds
/// `NQ * LANES` floats.
// Index loops over the const-size accumulator arrays read like the math and unroll fully.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn outer_block<V: F32x, const NQ: usize, const PF: bool>(op: Outer) {
    let Outer {
        b,
        a,
        steps,
        ld,
        out,
        rescale,
        next,
        next_step,
    } = op;
    let l = V::LANES;
    // SAFETY: per the contract above; the instruction set is forwarded.
    unsafe {
        let mut acc = [[V::splat(0.0); NQ]; KEY_GROUP];
        if let Some(r) = rescale {
            let mut rv = [V::splat(0.0); NQ];
            for j in 0..NQ {
                rv[j] = V::load(r.add(j * l));
            }
            for i in 0..KEY_GROUP {
                for j in 0..NQ {
                    acc[i][j] = V::load(out.add(i * ld + j * l)).mul(rv[j]);
                }
            }
        }
        let (mut bt, mut at, mut nc) = (b, a, next);
        for _ in 0..steps {
            if PF {
                V::prefetch_l2(nc.cast());
                nc = nc.wrapping_add(next_step);
            }
            let mut av = [V::splat(0.0); NQ];
            for j in 0..NQ {
                av[j] = V::load(at.add(j * l));
            }
            for i in 0..KEY_GROUP {
                let bb = V::splat(*bt.add(i));
                for j in 0..NQ {
                    acc[i][j] = bb.mul_add(av[j], acc[i][j]);
                }
            }
            bt = bt.add(KEY_GROUP);
            at = at.add(ld);
        }
        for i in 0..KEY_GROUP {
            for j in 0..NQ {
                acc[i][j].store(out.add(i * ld + j * l));
            }
        }
    }
}

/// Online-softmax step down the `n` rows of a `P^T` tile (in place from `S^T`) for `nq`
/// query vectors: per lane the new running max `m`, `P = exp(S - m)`, the rescale factor
/// `alpha = exp(m_old - m)` and the tile's sum `tsum`.
///
/// # Safety
/// `s` has `n` rows `ld` apart with `nq * LANES` valid floats; the slices hold `nq * LANES`.
#[inline(always)]
unsafe fn softmax_cols<V: F32x>(
    s: *mut f32,
    n: usize,
    ld: usize,
    nq: usize,
    m: &mut [f32],
    alpha: &mut [f32],
    tsum: &mut [f32],
) {
    let l = V::LANES;
    // SAFETY: per the contract above; the instruction set is forwarded.
    unsafe {
        for v in 0..nq {
            let col = s.add(v * l);
            let mut mx = V::splat(f32::NEG_INFINITY);
            for r in 0..n {
                mx = V::load(col.add(r * ld)).max(mx);
            }
            let m_old = V::load(m.as_ptr().add(v * l));
            let m_new = mx.max(m_old);
            let mut sum = V::splat(0.0);
            for r in 0..n {
                let p = exp(V::load(col.add(r * ld)).sub(m_new));
                p.store(col.add(r * ld));
                sum = sum.add(p);
            }
            exp(m_old.sub(m_new)).store(alpha.as_mut_ptr().add(v * l));
            m_new.store(m.as_mut_ptr().add(v * l));
            sum.store(tsum.as_mut_ptr().add(v * l));
        }
    }
}

#[cfg(test)]
mod tests;
