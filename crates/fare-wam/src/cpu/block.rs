//! One block of a pass: the projections, a batch row through the block, and the token split
//! of single-row passes.

use candle_core::Tensor;
use fare_kernels::{KvDtype, KvSegment, PackedKv};

use super::attention::{attend, SegmentView};
use super::linear::{linear, rms_norm_inplace};
use super::pool::Buf;
use super::{kernel, profile, Host};
use crate::error::{Result, WamError};
use crate::model::{Block, Geometry, Linear};
use crate::rope::RopeTable;

/// What every row task of a layer shares.
pub(super) struct LayerCtx<'a> {
    pub(super) block: &'a Block,
    pub(super) m: &'a [Vec<f32>],
    pub(super) row_group: &'a [u32],
    pub(super) rope: &'a RopeTable,
    pub(super) geo: Geometry,
    pub(super) kv_only: bool,
    /// The element type the pass's K/V are packed in (the cache's).
    pub(super) kv_dtype: KvDtype,
    pub(super) segments: &'a [SegmentView<'a>],
    /// The layer's text K/V per row.
    pub(super) text: &'a [KvSegment<'a>],
    /// Layer 0's projections of row 0 when they serve every row.
    pub(super) shared: Option<SharedQkv<'a>>,
}

/// Row 0's q projection and packed K/V at layer 0, shared by every row; q is absent when only
/// the K/V are needed.
pub(super) type SharedQkv<'a> = (Option<&'a [f32]>, &'a PackedKv);

/// LayerNorm-modulate and the self-attention projections of `seq` tokens `x`: q (when asked)
/// and k after RMSNorm and RoPE, and v. `row_group`, `cos` and `sin` are those tokens' rows.
#[allow(clippy::too_many_arguments)]
pub(super) fn project_qkv(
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
pub(super) fn layer_row(ctx: &LayerCtx<'_>, r: usize, x: &mut [f32]) -> Result<PackedKv> {
    let Geometry {
        seq, c, heads, hd, ..
    } = ctx.geo;
    let b = ctx.block;
    let m = ctx.m;
    let pack = |k: &[f32], v: &[f32]| -> Result<PackedKv> {
        profile::time(profile::Kind::KvPacking, || {
            PackedKv::new(k, v, seq, c, heads, hd, ctx.kv_dtype)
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
pub(super) const SPLIT_MIN_TOKENS: usize = 4;

/// A pass with a single batch row (the action passes: 32 tokens) through one block as two
/// halves of its tokens on two tasks. Tokens only meet inside self-attention, so the halves
/// project their own q/k/v in parallel, meet once to pack the pass's K/V, and run the rest of
/// the block in parallel: two coarse parallel regions per layer instead of a dozen kernel
/// splits of 4-17 MFLOP each, which a peer thread woken from sleep joins too late to help
/// (measured, `small`, 1088 cached tokens, best of 15: one thread 2.7 ms, two threads with
/// kernel splits 2.9-3.1 ms, with this split 2.25-2.46 ms). Same bits as [`layer_row`]: every
/// kernel here computes a token the same way alone or in a batch (checked: the determinism
/// digest of `tests/cache_semantics.rs` is unchanged with the split switched off).
pub(super) fn layer_split(ctx: &LayerCtx<'_>, x: &mut [f32]) -> Result<PackedKv> {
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
        PackedKv::new(&k, &v, seq, c, heads, hd, ctx.kv_dtype)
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
