//! The forward pass on the CPU, over f32 buffers with the vectorised kernels of fare-kernels.
//!
//! Same computation as [`Transformer::run_pass_generic`] (candle ops, any device), organised for
//! speed: activations live in plain buffers, LayerNorm-modulate and the gated residuals read
//! the per-timestep modulation tables through a per-token group index (no per-token gather),
//! RoPE and GELU run in place, and attention reads the cache's segments where they are
//! (no concatenation, no copy). The linear layers use weights packed once at load
//! ([`fare_kernels::PackedLinear`]); each pass packs its own K/V once per layer and batch row
//! ([`fare_kernels::PackedKv`]) and uses them both for its own attention and, on a write, as the
//! new cache segment, so cached keys are never re-packed. Candle tensors are only touched at the
//! edges (embedding input, outputs, segments written by the generic path, which are read in
//! place).

use candle_core::{Device, Storage, Tensor};
use fare_kernels::{KvBlock, KvSegment, PackedAttentionJob, PackedKv};
use rayon::prelude::*;

use crate::cache::{KvCache, KvStore, SegmentData};
use crate::error::{Result, WamError};
use crate::model::{sinusoidal_embedding, Block, Linear, Pass, TextCond, Transformer};
use crate::rope::RopeTable;

/// A read borrow of a contiguous f32 CPU tensor's values.
struct Host<'a> {
    guard: candle_core::StorageRef<'a>,
    offset: usize,
    len: usize,
}

impl<'a> Host<'a> {
    fn new(t: &'a Tensor) -> Result<Self> {
        let (guard, layout) = t.storage_and_layout();
        if !layout.is_contiguous() {
            return Err(WamError::invalid(
                "tensor",
                "CPU kernels need contiguous tensors",
            ));
        }
        if !matches!(&*guard, Storage::Cpu(_)) {
            return Err(WamError::invalid("tensor", "CPU kernels need CPU tensors"));
        }
        Ok(Host {
            offset: layout.start_offset(),
            len: t.elem_count(),
            guard,
        })
    }

    fn slice(&self) -> &[f32] {
        match &*self.guard {
            Storage::Cpu(cpu) => match cpu.as_slice::<f32>() {
                Ok(s) => &s[self.offset..self.offset + self.len],
                Err(_) => &[],
            },
            _ => &[],
        }
    }
}

/// Opt-in time accounting per kernel kind (`FARE_WAM_PROFILE=1`), for the benchmark's
/// breakdown; off by default and then costs one relaxed load per kernel call.
pub mod profile {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::OnceLock;
    use std::time::Instant;

    /// What a timed span was spent on: the kernel kinds, then whole passes by mode (which
    /// overlap the kernels they run).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Kind {
        /// Linear layers (projections, FFN).
        Linear,
        /// Self-attention over the cache.
        Attention,
        /// Cross-attention to the text.
        CrossAttention,
        /// Layer and RMS norms, modulation.
        Norms,
        /// Rotary position embeddings.
        Rope,
        /// Everything else (activations).
        Other,
        /// Packing K/V for the cache.
        KvPacking,
        /// A whole video pass.
        VideoPass,
        /// A whole action pass.
        ActionPass,
    }

    impl Kind {
        /// The kernel kinds, in report order.
        pub const KERNELS: [Kind; 7] = [
            Kind::Linear,
            Kind::Attention,
            Kind::CrossAttention,
            Kind::Norms,
            Kind::Rope,
            Kind::Other,
            Kind::KvPacking,
        ];

        /// Its name in the benchmark's breakdown.
        pub fn name(self) -> &'static str {
            match self {
                Kind::Linear => "linear",
                Kind::Attention => "attention",
                Kind::CrossAttention => "cross-attention",
                Kind::Norms => "norms",
                Kind::Rope => "rope",
                Kind::Other => "other",
                Kind::KvPacking => "kv packing",
                Kind::VideoPass => "video passes",
                Kind::ActionPass => "action passes",
            }
        }
    }

    static TOTALS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];
    static ON: OnceLock<AtomicBool> = OnceLock::new();

    fn on() -> bool {
        ON.get_or_init(|| AtomicBool::new(std::env::var_os("FARE_WAM_PROFILE").is_some()))
            .load(Ordering::Relaxed)
    }

    /// Times `f` under kind `k` when profiling is on.
    #[inline]
    pub(crate) fn time<R>(k: Kind, f: impl FnOnce() -> R) -> R {
        if !on() {
            return f();
        }
        let t = Instant::now();
        let r = f();
        TOTALS[k as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        r
    }

    static FLOPS: [AtomicU64; 2] = [const { AtomicU64::new(0) }; 2];

    /// What executed FLOPs are counted under.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub(crate) enum Flops {
        /// Linear layers.
        Linear,
        /// Attention (self and cross).
        Attention,
    }

    /// Counts floating-point operations of `kind`; always on.
    #[inline]
    pub(crate) fn flops(kind: Flops, n: u64) {
        FLOPS[kind as usize].fetch_add(n, Ordering::Relaxed);
    }

    /// (linear, attention) FLOPs executed since the last call, and resets them.
    pub fn take_flops() -> (u64, u64) {
        (
            FLOPS[0].swap(0, Ordering::Relaxed),
            FLOPS[1].swap(0, Ordering::Relaxed),
        )
    }

    /// Accumulated seconds per kind since the last call, and resets them; then the seconds
    /// spent in whole video passes and whole action passes.
    pub fn take() -> (Vec<(&'static str, f64)>, [f64; 2]) {
        let secs = |k: Kind| TOTALS[k as usize].swap(0, Ordering::Relaxed) as f64 * 1e-9;
        let kinds = Kind::KERNELS.iter().map(|&k| (k.name(), secs(k))).collect();
        (kinds, [secs(Kind::VideoPass), secs(Kind::ActionPass)])
    }
}

/// Activation buffers recycled across passes on the calling thread. A pass needs a few dozen
/// buffers of up to a few MB; allocating them fresh costs page faults (measured: about half a
/// million faults over two `small` chunks, ~10% of the CPU time spent in the kernel). A reused
/// buffer keeps its old contents: every kernel here overwrites its output fully.
mod pool {
    use std::cell::RefCell;
    use std::ops::{Deref, DerefMut};

    /// Buffers kept per thread at most.
    const KEEP: usize = 64;

    thread_local! {
        static FREE: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
    }

    /// A pooled buffer of `len` f32 values (contents unspecified); returns to the pool on drop.
    pub(crate) struct Buf(Vec<f32>);

    impl Buf {
        /// A buffer of exactly `len` values.
        pub(crate) fn take(len: usize) -> Buf {
            let mut v = FREE.with(|f| {
                let mut f = f.borrow_mut();
                let best = f
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.capacity() >= len)
                    .min_by_key(|(_, v)| v.capacity())
                    .map(|(i, _)| i);
                match best {
                    Some(i) => f.swap_remove(i),
                    None => Vec::with_capacity(len),
                }
            });
            if v.len() >= len {
                v.truncate(len);
            } else {
                v.resize(len, 0.0);
            }
            Buf(v)
        }

        /// A pooled copy of `src` repeated `times` times.
        pub(crate) fn repeat(src: &[f32], times: usize) -> Buf {
            let mut b = Buf::take(src.len() * times);
            for chunk in b.chunks_mut(src.len().max(1)) {
                chunk.copy_from_slice(src);
            }
            b
        }

        /// Moves the values out (e.g. into a tensor); the storage leaves the pool.
        pub(crate) fn into_vec(mut self) -> Vec<f32> {
            std::mem::take(&mut self.0)
        }
    }

    impl Deref for Buf {
        type Target = [f32];
        fn deref(&self) -> &[f32] {
            &self.0
        }
    }

    impl DerefMut for Buf {
        fn deref_mut(&mut self) -> &mut [f32] {
            &mut self.0
        }
    }

    impl Drop for Buf {
        fn drop(&mut self) {
            let v = std::mem::take(&mut self.0);
            if v.capacity() == 0 {
                return;
            }
            FREE.with(|f| {
                let mut f = f.borrow_mut();
                if f.len() < KEEP {
                    f.push(v);
                }
            });
        }
    }
}

use pool::Buf;

fn kernel(e: fare_kernels::KernelError) -> WamError {
    WamError::invalid("kernel", e.to_string())
}

/// `x [rows, in] · Wᵀ + b` into a new buffer.
fn linear(x: &[f32], rows: usize, l: &Linear) -> Result<Buf> {
    let (out_dim, in_dim) = l.weight.dims2()?;
    let w = Host::new(&l.weight)?;
    let b = Host::new(&l.bias)?;
    let mut out = Buf::take(rows * out_dim);
    profile::flops(profile::Flops::Linear, 2 * (rows * in_dim * out_dim) as u64);
    profile::time(profile::Kind::Linear, || match &l.packed {
        Some(p) => p.forward(x, rows, &mut out),
        None => fare_kernels::linear(x, rows, in_dim, w.slice(), Some(b.slice()), &mut out),
    })
    .map_err(kernel)?;
    Ok(out)
}

fn rms_norm_inplace(x: &mut Buf, rows: usize, width: usize, w: &Tensor, eps: f32) -> Result<()> {
    let w = Host::new(w)?;
    let mut out = Buf::take(x.len());
    profile::time(profile::Kind::Norms, || {
        fare_kernels::rms_norm(x, rows, width, eps, w.slice(), &mut out)
    })
    .map_err(kernel)?;
    std::mem::swap(x, &mut out);
    Ok(())
}

/// Per-timestep tables of one block: part p of `base[6, C] + proj[g, 6C]` as `[G, C]`.
fn modulation_tables(
    base: &[f32],
    proj: &[f32],
    groups: usize,
    dim: usize,
    parts: usize,
) -> Vec<Vec<f32>> {
    (0..parts)
        .map(|p| {
            let mut t = vec![0f32; groups * dim];
            for g in 0..groups {
                let src = &proj[g * parts * dim + p * dim..g * parts * dim + (p + 1) * dim];
                let b = &base[p * dim..(p + 1) * dim];
                for ((o, s), bb) in t[g * dim..(g + 1) * dim].iter_mut().zip(src).zip(b) {
                    *o = bb + s;
                }
            }
            t
        })
        .collect()
}

/// Exact softmax attention of `seq` queries (`[seq, c]`) over the concatenation of
/// `segments`, into `out` (same layout); timed under profile kind `kind`.
fn attend(
    q: &[f32],
    segments: &[KvSegment<'_>],
    seq: usize,
    c: usize,
    heads: usize,
    out: &mut [f32],
    kind: profile::Kind,
) -> Result<()> {
    let hd = c / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let keys: usize = segments
        .iter()
        .map(|s| match s {
            KvSegment::Packed { len, .. } => *len,
            KvSegment::Plain(b) => b.len,
        })
        .sum();
    profile::flops(profile::Flops::Attention, 4 * (seq * keys * c) as u64);
    let mut jobs = [PackedAttentionJob {
        q,
        q_len: seq,
        q_row_stride: c,
        segments,
        out,
        out_row_stride: c,
    }];
    profile::time(kind, || {
        fare_kernels::attention_packed(&mut jobs, heads, hd, scale)
    })
    .map_err(kernel)
}

/// Sizes of one pass.
#[derive(Clone, Copy)]
struct Geometry {
    seq: usize,
    c: usize,
    heads: usize,
    hd: usize,
    eps: f32,
}

/// One cache segment of one layer, ready for the attention kernel.
enum SegmentView<'a> {
    /// Packed per row (written by this CPU path).
    Packed {
        rows: &'a [PackedKv],
        start: usize,
        len: usize,
        chunk: usize,
    },
    /// Tensor-stored (written by the generic path): all rows as one slice.
    Plain {
        k: &'a [f32],
        v: &'a [f32],
        stored: usize,
        start: usize,
        rows: usize,
        chunk: usize,
    },
}

impl<'a> SegmentView<'a> {
    /// The segment's visible tokens for batch row `r`.
    fn row(&self, r: usize, c: usize) -> Result<KvSegment<'a>> {
        let (rows, chunk) = match self {
            SegmentView::Packed { rows, chunk, .. } => (rows.len(), *chunk),
            SegmentView::Plain { rows, chunk, .. } => (*rows, *chunk),
        };
        if r >= rows {
            return Err(WamError::invalid(
                "cache row",
                format!("segment of chunk {chunk} holds {rows} row(s), row {r} was asked for"),
            ));
        }
        Ok(match *self {
            SegmentView::Packed {
                rows, start, len, ..
            } => KvSegment::Packed {
                kv: &rows[r],
                start,
                len,
            },
            SegmentView::Plain {
                k,
                v,
                stored,
                start,
                ..
            } => {
                let off = (r * stored + start) * c;
                let len = stored - start;
                KvSegment::Plain(KvBlock {
                    k: &k[off..off + len * c],
                    v: &v[off..off + len * c],
                    len,
                    row_stride: c,
                })
            }
        })
    }
}

/// What every row task of a layer shares.
struct LayerCtx<'a> {
    block: &'a Block,
    m: &'a [Vec<f32>],
    row_group: &'a [u32],
    rope: &'a RopeTable,
    geo: Geometry,
    kv_only: bool,
    segments: &'a [SegmentView<'a>],
    /// The layer's text K/V per row.
    text: &'a [KvSegment<'a>],
    /// Layer 0's projections of row 0 when they serve every row.
    shared: Option<SharedQkv<'a>>,
}

/// Row 0's q projection and packed K/V at layer 0, shared by every row; q is absent when only
/// the K/V are needed.
type SharedQkv<'a> = (Option<&'a [f32]>, &'a PackedKv);

/// LayerNorm-modulate and the self-attention projections of `seq` tokens `x`: q (when asked)
/// and k after RMSNorm and RoPE, and v. `row_group`, `cos` and `sin` are those tokens' rows.
#[allow(clippy::too_many_arguments)]
fn project_qkv(
    b: &Block,
    x: &[f32],
    m: &[Vec<f32>],
    row_group: &[u32],
    (cos, sin): (&[f32], &[f32]),
    g: Geometry,
    need_q: bool,
) -> Result<(Option<Buf>, Buf, Buf)> {
    let Geometry {
        seq,
        c,
        heads,
        hd,
        eps,
    } = g;
    let mut h = Buf::take(seq * c);
    profile::time(profile::Kind::Norms, || {
        fare_kernels::layer_norm_modulate(x, seq, c, eps, &m[0], &m[1], row_group, &mut h)
    })
    .map_err(kernel)?;
    let rotated = |lin: &Linear, norm: &Tensor| -> Result<Buf> {
        let mut y = linear(&h, seq, lin)?;
        rms_norm_inplace(&mut y, seq, c, norm, eps)?;
        profile::time(profile::Kind::Rope, || {
            fare_kernels::rope_interleaved_inplace(&mut y, seq, c, heads, hd, cos, sin)
        })
        .map_err(kernel)?;
        Ok(y)
    };
    let k = rotated(&b.attn1.to_k, &b.attn1.norm_k)?;
    let v = linear(&h, seq, &b.attn1.to_v)?;
    let q = if need_q {
        Some(rotated(&b.attn1.to_q, &b.attn1.norm_q)?)
    } else {
        None
    };
    Ok((q, k, v))
}

/// One batch row through one block: `x` (`[seq, c]`) is updated in place; returns the row's
/// self-attention K/V packed for the attention kernel (used for the current tokens' attention
/// and kept as the new cache segment on a write).
fn layer_row(ctx: &LayerCtx<'_>, r: usize, x: &mut [f32]) -> Result<PackedKv> {
    let Geometry {
        seq, c, heads, hd, ..
    } = ctx.geo;
    let b = ctx.block;
    let m = ctx.m;
    let pack = |k: &[f32], v: &[f32]| -> Result<PackedKv> {
        profile::time(profile::Kind::KvPacking, || {
            PackedKv::new(k, v, seq, c, heads, hd)
        })
        .map_err(kernel)
    };
    // 1. self-attention over the row's cache and the pass's own tokens
    let q_own;
    let (q, own): (&[f32], PackedKv) = match ctx.shared {
        Some((q, kv)) => (q.unwrap_or(&[]), kv.clone()),
        None => {
            let rope = (&ctx.rope.cos_host[..], &ctx.rope.sin_host[..]);
            let (q, k, v) = project_qkv(b, x, m, ctx.row_group, rope, ctx.geo, !ctx.kv_only)?;
            let own = pack(&k, &v)?;
            q_own = q;
            (q_own.as_deref().unwrap_or(&[]), own)
        }
    };
    if ctx.kv_only {
        return Ok(own);
    }
    let mut segments = Vec::with_capacity(ctx.segments.len() + 1);
    for s in ctx.segments {
        segments.push(s.row(r, c)?);
    }
    segments.push(KvSegment::from(&own));
    finish_layer(ctx, r, x, q, &segments, ctx.row_group)?;
    Ok(own)
}

/// The rest of a block for some tokens `x` (`[len, c]`, `len = row_group.len()`) of batch row
/// `r` whose queries `q` are known: self-attention over `segments` (the row's cache, then the
/// pass's own K/V), the gated residual, cross-attention over the row's text and the
/// feed-forward; `x` is updated in place. Tokens are independent here, so any split of a pass's
/// tokens gives the same bits.
fn finish_layer(
    ctx: &LayerCtx<'_>,
    r: usize,
    x: &mut [f32],
    q: &[f32],
    segments: &[KvSegment<'_>],
    row_group: &[u32],
) -> Result<()> {
    let Geometry { c, heads, eps, .. } = ctx.geo;
    let seq = row_group.len();
    let b = ctx.block;
    let m = ctx.m;
    let mut attn = Buf::take(seq * c);
    attend(
        q,
        segments,
        seq,
        c,
        heads,
        &mut attn,
        profile::Kind::Attention,
    )?;
    let o = linear(&attn, seq, &b.attn1.to_out)?;
    fare_kernels::gated_residual_add(x, &o, seq, c, &m[2], row_group).map_err(kernel)?;

    // 2. cross-attention over the row's text (no RoPE, no gate)
    let mut h = Buf::take(seq * c);
    let h2: &[f32] = match &b.norm2 {
        Some((w, bias)) => {
            let (w, bias) = (Host::new(w)?, Host::new(bias)?);
            fare_kernels::layer_norm_affine(x, seq, c, eps, w.slice(), bias.slice(), &mut h)
                .map_err(kernel)?;
            &h
        }
        None => x,
    };
    let mut q2 = linear(h2, seq, &b.attn2.to_q)?;
    rms_norm_inplace(&mut q2, seq, c, &b.attn2.norm_q, eps)?;
    let text = ctx.text.get(r).copied().ok_or_else(|| {
        WamError::invalid(
            "text",
            format!(
                "text holds {} row(s), row {r} was asked for",
                ctx.text.len()
            ),
        )
    })?;
    attend(
        &q2,
        &[text],
        seq,
        c,
        heads,
        &mut attn,
        profile::Kind::CrossAttention,
    )?;
    let o = linear(&attn, seq, &b.attn2.to_out)?;
    for (xi, oi) in x.iter_mut().zip(o.iter()) {
        *xi += oi;
    }

    // 3. feed-forward
    profile::time(profile::Kind::Norms, || {
        fare_kernels::layer_norm_modulate(x, seq, c, eps, &m[3], &m[4], row_group, &mut h)
    })
    .map_err(kernel)?;
    let mut f = linear(&h, seq, &b.ffn_in)?;
    profile::time(profile::Kind::Other, || {
        fare_kernels::gelu_tanh_inplace(&mut f)
    });
    let f = linear(&f, seq, &b.ffn_out)?;
    fare_kernels::gated_residual_add(x, &f, seq, c, &m[5], row_group).map_err(kernel)?;
    Ok(())
}

/// Fewest tokens per half for [`layer_split`] (low enough that the `tiny` preset's 8-token
/// action passes take this path in the tests).
const SPLIT_MIN_TOKENS: usize = 4;

/// A pass with a single batch row (the action passes: 32 tokens) through one block as two
/// halves of its tokens on two tasks. Tokens only meet inside self-attention, so the halves
/// project their own q/k/v in parallel, meet once to pack the pass's K/V, and run the rest of
/// the block in parallel: two coarse parallel regions per layer instead of a dozen kernel
/// splits of 4-17 MFLOP each, which a peer thread woken from sleep joins too late to help
/// (measured, `small`, 1088 cached tokens, best of 15: one thread 2.7 ms, two threads with
/// kernel splits 2.9-3.1 ms, with this split 2.25-2.46 ms). Same bits as [`layer_row`]: every
/// kernel here computes a token the same way alone or in a batch (checked: the determinism
/// digest of `tests/cache_semantics.rs` is unchanged with the split switched off).
fn layer_split(ctx: &LayerCtx<'_>, x: &mut [f32]) -> Result<PackedKv> {
    let Geometry {
        seq, c, heads, hd, ..
    } = ctx.geo;
    let half = seq / 2;
    let pairs = hd / 2;
    let (xa, xb) = x.split_at_mut(half * c);
    let project = |xp: &[f32], t0: usize, len: usize| {
        let rope = (
            &ctx.rope.cos_host[t0 * pairs..(t0 + len) * pairs],
            &ctx.rope.sin_host[t0 * pairs..(t0 + len) * pairs],
        );
        let g = Geometry {
            seq: len,
            ..ctx.geo
        };
        let rg = &ctx.row_group[t0..t0 + len];
        project_qkv(ctx.block, xp, ctx.m, rg, rope, g, !ctx.kv_only)
    };
    let (pa, pb) = rayon::join(|| project(xa, 0, half), || project(xb, half, seq - half));
    let ((qa, ka, va), (qb, kb, vb)) = (pa?, pb?);
    let mut k = Buf::take(seq * c);
    let mut v = Buf::take(seq * c);
    k[..half * c].copy_from_slice(&ka);
    k[half * c..].copy_from_slice(&kb);
    v[..half * c].copy_from_slice(&va);
    v[half * c..].copy_from_slice(&vb);
    let own = profile::time(profile::Kind::KvPacking, || {
        PackedKv::new(&k, &v, seq, c, heads, hd)
    })
    .map_err(kernel)?;
    if ctx.kv_only {
        return Ok(own);
    }
    let mut segments = Vec::with_capacity(ctx.segments.len() + 1);
    for s in ctx.segments {
        segments.push(s.row(0, c)?);
    }
    segments.push(KvSegment::from(&own));
    let (qa, qb) = (qa.as_deref().unwrap_or(&[]), qb.as_deref().unwrap_or(&[]));
    let (rga, rgb) = ctx.row_group.split_at(half);
    let (ra, rb) = rayon::join(
        || finish_layer(ctx, 0, xa, qa, &segments, rga),
        || finish_layer(ctx, 0, xb, qb, &segments, rgb),
    );
    ra?;
    rb?;
    Ok(own)
}

impl Transformer {
    /// The CPU forward pass (see the module docs); same contract as `run_pass`.
    pub(crate) fn run_pass_cpu(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        pass: Pass,
    ) -> Result<Option<Tensor>> {
        let kind = match pass.mode {
            crate::cache::Modality::Video => profile::Kind::VideoPass,
            crate::cache::Modality::Action => profile::Kind::ActionPass,
        };
        // The whole pass runs on a rayon worker: its kernels' splits then go through the
        // worker's own deque instead of each being injected from outside the pool and waited
        // for (measured: an action pass, 32 tokens over 1088 cached, 3.2 ms -> 2.7 ms).
        profile::time(kind, || {
            rayon::scope(|_| self.run_pass_cpu_inner(cache, text, pass))
        })
    }

    fn run_pass_cpu_inner(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        pass: Pass,
    ) -> Result<Option<Tensor>> {
        let cfg = &self.cfg;
        let c = cfg.dim();
        let heads = cfg.num_attention_heads;
        let hd = cfg.attention_head_dim;
        let eps = cfg.eps as f32;
        let (_, seq, feat) = pass.tokens.dims3()?;
        let rows = pass.rows;
        let n = rows * seq;
        cache.make_room(seq)?;

        let (embed, time) = match pass.mode {
            crate::cache::Modality::Video => (&self.patch_embedding, &self.time_video),
            crate::cache::Modality::Action => (&self.action_embedder, &self.time_action),
        };
        let tokens = pass.tokens.contiguous()?;
        let x0 = linear(Host::new(&tokens)?.slice(), seq, embed)?;
        debug_assert_eq!(x0.len(), seq * c, "{feat} features in");
        let mut x = Buf::repeat(&x0, rows);

        // time embedding per distinct timestep
        let groups = pass.timesteps.len();
        let emb = sinusoidal_embedding(&pass.timesteps, time.freq_dim);
        let mut t1 = linear(&emb, groups, &time.linear_1)?;
        fare_kernels::silu_inplace(&mut t1);
        let temb = linear(&t1, groups, &time.linear_2)?;
        let mut st = Buf::repeat(&temb, 1);
        fare_kernels::silu_inplace(&mut st);
        let tproj = linear(&st, groups, &time.time_proj)?;
        let row_group: Vec<u32> = (0..n).map(|i| pass.token_timestep[i % seq]).collect();
        let rope = RopeTable::new(cfg.rope_split(), &pass.positions, &Device::Cpu)?;

        let row_group_row = &row_group[..seq];
        let rope_host = (&rope.cos_host[..], &rope.sin_host[..]);
        let mut written: Vec<Vec<PackedKv>> = Vec::new();
        let last = self.blocks.len() - 1;
        let geo = Geometry {
            seq,
            c,
            heads,
            hd,
            eps,
        };
        for (li, b) in self.blocks.iter().enumerate() {
            let base = Host::new(&b.modulation)?;
            let m = modulation_tables(base.slice(), &tproj, groups, c, 6);
            drop(base);
            let kv_only = li == last && !pass.need_output;

            // At layer 0 every row holds the same tokens with the same modulation, so row 0's
            // LayerNorm and q/k/v projections serve every row (exact: the rows first differ
            // inside attention, over their own caches). Computed once, with every thread.
            let shared = if li == 0 && rows > 1 {
                let (q, k, v) = project_qkv(
                    b,
                    &x[..seq * c],
                    &m,
                    row_group_row,
                    rope_host,
                    geo,
                    !kv_only,
                )?;
                let kv = PackedKv::new(&k, &v, seq, c, heads, hd).map_err(kernel)?;
                Some((q, kv))
            } else {
                None
            };

            // Borrow the cache's segments and the text K/V of this layer.
            let segs = cache.segments();
            let mut hosts = Vec::new();
            for s in segs.iter() {
                if let KvStore::Tensors { k, v } = &s.data.kv {
                    hosts.push((Host::new(&k[li])?, Host::new(&v[li])?));
                }
            }
            let mut plain = hosts.iter();
            let mut views = Vec::with_capacity(segs.len());
            for s in segs.iter() {
                let d = &s.data;
                views.push(match &d.kv {
                    KvStore::Packed(layers) => SegmentView::Packed {
                        rows: &layers[li],
                        start: s.start,
                        len: d.len - s.start,
                        chunk: d.chunk,
                    },
                    KvStore::Tensors { .. } => {
                        let (k, v) = plain.next().expect("one host pair per tensor segment");
                        SegmentView::Plain {
                            k: k.slice(),
                            v: v.slice(),
                            stored: d.len,
                            start: s.start,
                            rows: d.rows,
                            chunk: d.chunk,
                        }
                    }
                });
            }
            let text_hosts;
            let text_rows: Vec<KvSegment> = match &text.packed {
                Some(layers) => layers[li].iter().map(KvSegment::from).collect(),
                None => {
                    let tl = text.k[li].dim(1)?;
                    text_hosts = (Host::new(&text.k[li])?, Host::new(&text.v[li])?);
                    let (tk, tv) = (text_hosts.0.slice(), text_hosts.1.slice());
                    (0..text.rows)
                        .map(|r| {
                            let span = r * tl * c..(r + 1) * tl * c;
                            KvSegment::Plain(KvBlock {
                                k: &tk[span.clone()],
                                v: &tv[span],
                                len: tl,
                                row_stride: c,
                            })
                        })
                        .collect()
                }
            };
            let ctx = LayerCtx {
                block: b,
                m: &m,
                row_group: row_group_row,
                rope: &rope,
                geo,
                kv_only,
                segments: &views,
                text: &text_rows,
                shared: shared.as_ref().map(|(q, kv)| (q.as_deref(), kv)),
            };
            // The batch rows of a pass are independent through the whole layer (each attends
            // to its own cache row and text row), so they run as parallel tasks with no
            // synchronisation inside the layer; a single row (the action passes) is split by
            // tokens instead.
            let own: Vec<PackedKv> = if rows == 1 && seq >= 2 * SPLIT_MIN_TOKENS {
                vec![layer_split(&ctx, &mut x)?]
            } else {
                x.par_chunks_mut(seq * c)
                    .enumerate()
                    .map(|(r, xr)| layer_row(&ctx, r, xr))
                    .collect::<Result<_>>()?
            };
            if pass.write.is_some() {
                written.push(own);
            }
            if kv_only {
                break;
            }
        }
        let mut h = Buf::take(n * c);

        if let Some((kind, chunk)) = pass.write {
            cache.push(SegmentData {
                chunk,
                kind,
                modality: pass.mode,
                rows,
                len: seq,
                kv: KvStore::Packed(written),
            })?;
        }
        if !pass.need_output {
            return Ok(None);
        }
        let base = Host::new(&self.out_modulation)?;
        // output head: [shift, scale] = out_modulation[2, C] + temb[g]
        let mut tables = [vec![0f32; groups * c], vec![0f32; groups * c]];
        for (p, table) in tables.iter_mut().enumerate() {
            for g in 0..groups {
                for j in 0..c {
                    table[g * c + j] = base.slice()[p * c + j] + temb[g * c + j];
                }
            }
        }
        fare_kernels::layer_norm_modulate(
            &x, n, c, eps, &tables[0], &tables[1], &row_group, &mut h,
        )
        .map_err(kernel)?;
        let head = match pass.mode {
            crate::cache::Modality::Video => &self.proj_out,
            crate::cache::Modality::Action => &self.action_proj_out,
        };
        let out = linear(&h, n, head)?;
        let od = out.len() / n;
        Ok(Some(Tensor::from_vec(
            out.into_vec(),
            (rows, seq, od),
            &Device::Cpu,
        )?))
    }
}
