//! The forward pass on the CPU, over f32 buffers with the vectorised kernels of fare-kernels.
//!
//! Same computation as [`Transformer::run_pass_generic`] (candle ops, any device), organised for
//! speed: activations live in plain buffers, LayerNorm-modulate and the gated residuals read
//! the per-timestep modulation tables through a per-token group index (no per-token gather),
//! RoPE and GELU run in place, and attention reads the cache's segments where they are
//! (no concatenation, no copy). Candle tensors are only touched at the edges: the weights and
//! the cache's K/V are borrowed as slices, and the pass's own K/V become the new segment's
//! tensors without a copy.

use candle_core::{Device, Storage, Tensor};
use fare_kernels::{AttentionJob, KvBlock};

use crate::cache::{KvCache, SegmentData};
use crate::error::{Result, WamError};
use crate::model::{sinusoidal_embedding, Linear, Pass, TextCond, Transformer};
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

    /// The kinds of work timed.
    pub const KINDS: [&str; 6] = [
        "linear",
        "attention",
        "cross-attention",
        "norms",
        "rope",
        "other",
    ];
    static TOTALS: [AtomicU64; 8] = [const { AtomicU64::new(0) }; 8];
    /// Whole passes by mode (overlapping the kinds above): video.
    pub const VIDEO_PASSES: usize = 6;
    /// Whole passes by mode: action.
    pub const ACTION_PASSES: usize = 7;
    static ON: OnceLock<AtomicBool> = OnceLock::new();

    fn on() -> bool {
        ON.get_or_init(|| AtomicBool::new(std::env::var_os("FARE_WAM_PROFILE").is_some()))
            .load(Ordering::Relaxed)
    }

    /// Times `f` under kind `k` when profiling is on.
    #[inline]
    pub(crate) fn time<R>(k: usize, f: impl FnOnce() -> R) -> R {
        if !on() {
            return f();
        }
        let t = Instant::now();
        let r = f();
        TOTALS[k].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        r
    }

    static FLOPS: [AtomicU64; 2] = [const { AtomicU64::new(0) }; 2];

    /// Counts floating-point operations of linear layers (0) or attention (1); always on.
    #[inline]
    pub(crate) fn flops(kind: usize, n: u64) {
        FLOPS[kind].fetch_add(n, Ordering::Relaxed);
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
        let kinds = KINDS
            .iter()
            .zip(&TOTALS)
            .map(|(k, t)| (*k, t.swap(0, Ordering::Relaxed) as f64 * 1e-9))
            .collect();
        let pass = |i: usize| TOTALS[i].swap(0, Ordering::Relaxed) as f64 * 1e-9;
        (kinds, [pass(VIDEO_PASSES), pass(ACTION_PASSES)])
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
    profile::flops(0, 2 * (rows * in_dim * out_dim) as u64);
    profile::time(0, || {
        fare_kernels::linear(x, rows, in_dim, w.slice(), Some(b.slice()), &mut out)
    })
    .map_err(kernel)?;
    Ok(out)
}

fn rms_norm_inplace(x: &mut Buf, rows: usize, width: usize, w: &Tensor, eps: f32) -> Result<()> {
    let w = Host::new(w)?;
    let mut out = Buf::take(x.len());
    profile::time(3, || {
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

/// Exact softmax attention of each batch row's queries (`q`, `[rows·seq, c]`) over that
/// row's key/value blocks, into `out` (same layout); timed under profile kind `kind`.
fn attend(
    q: &[f32],
    blocks: &[Vec<KvBlock<'_>>],
    seq: usize,
    c: usize,
    heads: usize,
    out: &mut [f32],
    kind: usize,
) -> Result<()> {
    let hd = c / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let keys: usize = blocks.iter().flat_map(|bl| bl.iter().map(|b| b.len)).sum();
    profile::flops(1, 4 * (seq * keys * c) as u64);
    let mut jobs: Vec<AttentionJob> = out
        .chunks_mut(seq * c)
        .zip(q.chunks(seq * c))
        .zip(blocks)
        .map(|((out, qr), bl)| AttentionJob {
            q: qr,
            q_len: seq,
            q_row_stride: c,
            blocks: bl,
            out,
            out_row_stride: c,
        })
        .collect();
    profile::time(kind, || {
        fare_kernels::attention_batched(&mut jobs, heads, hd, scale)
    })
    .map_err(kernel)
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
            crate::cache::Modality::Video => profile::VIDEO_PASSES,
            crate::cache::Modality::Action => profile::ACTION_PASSES,
        };
        profile::time(kind, || self.run_pass_cpu_inner(cache, text, pass))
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

        let mut written_k = Vec::new();
        let mut written_v = Vec::new();
        let last = self.blocks.len() - 1;
        let mut h = Buf::take(n * c);
        for (li, b) in self.blocks.iter().enumerate() {
            let base = Host::new(&b.modulation)?;
            let m = modulation_tables(base.slice(), &tproj, groups, c, 6);
            drop(base);

            // 1. self-attention. At layer 0 every row holds the same tokens with the same
            // modulation, so row 0's LayerNorm and q/k/v projections serve every row (exact:
            // the rows first differ inside attention, over their own caches).
            let shared = li == 0 && rows > 1;
            let (hn, hrows) = if shared { (seq, 1) } else { (n, rows) };
            profile::time(3, || {
                fare_kernels::layer_norm_modulate(
                    &x[..hn * c],
                    hn,
                    c,
                    eps,
                    &m[0],
                    &m[1],
                    &row_group[..hn],
                    &mut h[..hn * c],
                )
            })
            .map_err(kernel)?;
            let project = |lin: &Linear, norm: Option<&Tensor>, rotate: bool| -> Result<Buf> {
                let mut y = linear(&h[..hn * c], hn, lin)?;
                if let Some(w) = norm {
                    rms_norm_inplace(&mut y, hn, c, w, eps)?;
                }
                if rotate {
                    for r in 0..hrows {
                        profile::time(4, || {
                            fare_kernels::rope_interleaved_inplace(
                                &mut y[r * seq * c..(r + 1) * seq * c],
                                seq,
                                c,
                                heads,
                                hd,
                                &rope.cos_host,
                                &rope.sin_host,
                            )
                        })
                        .map_err(kernel)?;
                    }
                }
                Ok(if shared { Buf::repeat(&y, rows) } else { y })
            };
            let k = project(&b.attn1.to_k, Some(&b.attn1.norm_k), true)?;
            let v = project(&b.attn1.to_v, None, false)?;
            if li == last && !pass.need_output {
                written_k.push(k);
                written_v.push(v);
                break;
            }
            let q = project(&b.attn1.to_q, Some(&b.attn1.norm_q), true)?;
            let mut attn = Buf::take(n * c);
            {
                let segs = cache.segments();
                let ks: Vec<Host> = segs
                    .iter()
                    .map(|s| Host::new(&s.data.k[li]))
                    .collect::<Result<_>>()?;
                let vs: Vec<Host> = segs
                    .iter()
                    .map(|s| Host::new(&s.data.v[li]))
                    .collect::<Result<_>>()?;
                let mut blocks: Vec<Vec<KvBlock>> = Vec::with_capacity(rows);
                for r in 0..rows {
                    let mut bl = Vec::with_capacity(segs.len() + 1);
                    for (si, s) in segs.iter().enumerate() {
                        if r >= s.data.rows {
                            return Err(WamError::invalid(
                                "cache row",
                                format!(
                                    "segment of chunk {} holds {} row(s), row {r} was asked for",
                                    s.data.chunk, s.data.rows
                                ),
                            ));
                        }
                        let off = (r * s.data.len + s.start) * c;
                        let len = s.len();
                        bl.push(KvBlock {
                            k: &ks[si].slice()[off..off + len * c],
                            v: &vs[si].slice()[off..off + len * c],
                            len,
                            row_stride: c,
                        });
                    }
                    bl.push(KvBlock {
                        k: &k[r * seq * c..(r + 1) * seq * c],
                        v: &v[r * seq * c..(r + 1) * seq * c],
                        len: seq,
                        row_stride: c,
                    });
                    blocks.push(bl);
                }
                attend(&q, &blocks, seq, c, heads, &mut attn, 1)?;
            }
            let o = linear(&attn, n, &b.attn1.to_out)?;
            fare_kernels::gated_residual_add(&mut x, &o, n, c, &m[2], &row_group)
                .map_err(kernel)?;
            if pass.write.is_some() {
                written_k.push(k);
                written_v.push(v);
            }

            // 2. cross-attention over the text
            let h2 = match &b.norm2 {
                Some((w, bias)) => {
                    let (w, bias) = (Host::new(w)?, Host::new(bias)?);
                    fare_kernels::layer_norm_affine(&x, n, c, eps, w.slice(), bias.slice(), &mut h)
                        .map_err(kernel)?;
                    &h
                }
                None => &x,
            };
            let mut q = linear(h2, n, &b.attn2.to_q)?;
            rms_norm_inplace(&mut q, n, c, &b.attn2.norm_q, eps)?;
            {
                let tk = Host::new(&text.k[li])?;
                let tv = Host::new(&text.v[li])?;
                let tl = text.k[li].dim(1)?;
                let blocks: Vec<Vec<KvBlock>> = (0..rows)
                    .map(|r| {
                        vec![KvBlock {
                            k: &tk.slice()[r * tl * c..(r + 1) * tl * c],
                            v: &tv.slice()[r * tl * c..(r + 1) * tl * c],
                            len: tl,
                            row_stride: c,
                        }]
                    })
                    .collect();
                attend(&q, &blocks, seq, c, heads, &mut attn, 2)?;
            }
            let o = linear(&attn, n, &b.attn2.to_out)?;
            for (xi, oi) in x.iter_mut().zip(o.iter()) {
                *xi += oi;
            }

            // 3. feed-forward
            profile::time(3, || {
                fare_kernels::layer_norm_modulate(&x, n, c, eps, &m[3], &m[4], &row_group, &mut h)
            })
            .map_err(kernel)?;
            let mut f = linear(&h, n, &b.ffn_in)?;
            profile::time(5, || fare_kernels::gelu_tanh_inplace(&mut f));
            let f = linear(&f, n, &b.ffn_out)?;
            fare_kernels::gated_residual_add(&mut x, &f, n, c, &m[5], &row_group)
                .map_err(kernel)?;
        }

        if let Some((kind, chunk)) = pass.write {
            let to_tensors = |bufs: Vec<Buf>| -> Result<Vec<Tensor>> {
                bufs.into_iter()
                    .map(|b| {
                        Ok(Tensor::from_vec(
                            b.into_vec(),
                            (rows, seq, c),
                            &Device::Cpu,
                        )?)
                    })
                    .collect()
            };
            cache.push(SegmentData {
                chunk,
                kind,
                modality: pass.mode,
                rows,
                len: seq,
                k: to_tensors(written_k)?,
                v: to_tensors(written_v)?,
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
