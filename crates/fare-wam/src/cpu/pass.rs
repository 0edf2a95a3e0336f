//! The pass driver: the prologue, the blocks (rows or token halves in parallel), the cache
//! write and the head.

use candle_core::{DType, Device, Tensor};
use fare_kernels::{KvBlock, KvSegment, PackedKv};
use rayon::prelude::*;

use super::attention::SegmentView;
use super::block::{layer_row, layer_split, project_qkv, LayerCtx, SPLIT_MIN_TOKENS};
use super::linear::modulation_tables;
use super::linear::KernelOps;
use super::pool::Buf;
use super::{kernel, profile, Host};
use crate::cache::{KvCache, KvStore};
use crate::error::Result;
use crate::model::{Geometry, Pass, TextCond, TextKv, Transformer};
use crate::prologue::Prologue;
use crate::rope::RopeTable;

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
        let geo = self.geometry(&pass)?;
        profile::time(kind, || {
            rayon::scope(|_| self.run_pass_cpu_inner(cache, text, pass, geo))
        })
    }

    fn run_pass_cpu_inner(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        pass: Pass,
        geo: Geometry,
    ) -> Result<Option<Tensor>> {
        let cfg = &self.cfg;
        let Geometry {
            seq,
            c,
            heads,
            hd,
            eps,
        } = geo;
        let feat = pass.tokens.dim(2)?;
        let rows = pass.rows;
        let n = rows * seq;
        cache.make_room(seq)?;

        // embeddings, and the time embedding per distinct timestep
        let o = KernelOps { eps };
        let Prologue { x0, temb, tproj } =
            self.prologue(&o, pass.mode, &pass.tokens, &pass.timesteps)?;
        debug_assert_eq!(x0.len(), seq * c, "{feat} features in");
        let mut x = Buf::repeat(&x0, rows);
        let groups = pass.timesteps.len();
        let row_group: Vec<u32> = (0..n).map(|i| pass.token_timestep[i % seq]).collect();
        let rope = RopeTable::new(cfg.rope_split(), &pass.positions, &Device::Cpu)?;

        let row_group_row = &row_group[..seq];
        let kv_dtype = self.dtype.kv();
        let rope_host = (&rope.cos_host[..], &rope.sin_host[..]);
        let mut written: Vec<Vec<PackedKv>> = Vec::new();
        let last = self.blocks.len() - 1;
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
                let kv = PackedKv::new(&k, &v, seq, c, heads, hd, kv_dtype).map_err(kernel)?;
                Some((q, kv))
            } else {
                None
            };

            // Borrow the cache's segments and the text K/V of this layer. Tensor segments (a
            // cache the candle backend wrote) are read in place, bf16 ones widened to f32
            // first (exact).
            let segs = cache.segments();
            let mut widened = Vec::new();
            for s in segs.iter() {
                if let KvStore::Tensors { k, v } = &s.data.kv {
                    widened.push((k[li].to_dtype(DType::F32)?, v[li].to_dtype(DType::F32)?));
                }
            }
            let mut hosts = Vec::with_capacity(widened.len());
            for (k, v) in &widened {
                hosts.push((Host::new(k)?, Host::new(v)?));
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
            let text_rows: Vec<KvSegment> = match &text.kv {
                TextKv::Packed(layers) => layers[li].iter().map(KvSegment::from).collect(),
                TextKv::Tensors { k, v } => {
                    let tl = k[li].dim(1)?;
                    text_hosts = (Host::new(&k[li])?, Host::new(&v[li])?);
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
                kv_dtype,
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

        if let Some(entry) = pass.entry(rows, seq, KvStore::Packed(written)) {
            cache.push(entry)?;
        }
        if !pass.need_output {
            return Ok(None);
        }
        let out = self.head(&o, pass.mode, &x, &temb, &pass.token_timestep)?;
        let od = out.len() / n;
        Ok(Some(Tensor::from_vec(
            out.into_vec(),
            (rows, seq, od),
            &Device::Cpu,
        )?))
    }
}
