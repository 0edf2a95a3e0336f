//! Attention glue: the kernel call, and the cache's segments as the kernel reads them.

use fare_kernels::{KvBlock, KvSegment, PackedAttentionJob, PackedKv};

use super::{kernel, profile};
use crate::error::{Result, WamError};

/// Exact softmax attention of `seq` queries (`[seq, c]`) over the concatenation of
/// `segments`, into `out` (same layout); timed under profile kind `kind`.
pub(super) fn attend(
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

/// One cache segment of one layer, ready for the attention kernel.
pub(super) enum SegmentView<'a> {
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
    pub(super) fn row(&self, r: usize, c: usize) -> Result<KvSegment<'a>> {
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
