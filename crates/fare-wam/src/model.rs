//! The transformer: weights by reference name and one forward pass in video or action mode.
//!
//! Read side by side with LingBot-VA's `WanTransformer3DModel.forward` (inference branch).
//! The computation is the reference's; three things are organised differently, all exact:
//! - the time embedding and its 6·width projection run once per distinct timestep, not once per
//!   token (every token of a latent frame shares its timestep), and are gathered per token;
//! - the text projection and every layer's cross-attention K/V are computed once per session
//!   ([`TextCond`]), since the text is fixed for an episode;
//! - a pass whose outputs are not needed (cache construction, the predicted write) stops after
//!   the last layer's K/V.
//!
//! The backend ([`Backend`]) is chosen when the model is loaded and fixes the one form each
//! weight is held in: candle tensors for candle's ops (any device), or packed once for the CPU
//! kernels (the tensors are dropped after packing). The prologue (embeddings, time embedding)
//! and the output head are written once ([`crate::prologue`]) over each backend's primitives.
//!
//! The dtype ([`Dtype`]) fixes the number format of the linear layers' weights and of the KV
//! cache: f32, or bf16 (half the memory; a bf16 checkpoint's weights are kept as stored). Norm
//! weights, modulation tables, biases, activations, the text's cross-attention K/V and the
//! sampler stay f32. In bf16 a pass rounds its self-attention K/V to bf16 (nearest, ties to
//! even) as it computes them, and its own attention reads them as stored, as every later pass
//! reads them from the cache; attention widens them to f32 (exact) and computes the scores,
//! the softmax and the weighted sum in f32 with f32 queries, on both backends (the kernels per
//! key tile, `PackedKv` in bf16; candle's ops convert the blocks it concatenates), so a
//! cached token costs half the bytes and the arithmetic keeps f32. A layer packed for the
//! kernels widens its bf16 weight as the kernel loads it (exact) and computes in f32; a layer
//! run with candle's ops (every layer on candle's backend; on the kernels backend the text
//! projection and the cross-attention's K/V, which run once per session) multiplies in bf16,
//! its input rounded to bf16 as PyTorch's autocast does (natively on CUDA), and returns f32.

use std::sync::Arc;

use candle_core::{DType, Device, IndexOp, Tensor};
use fare_kernels::{KvDtype, PackedKv, PackedLinear};

use crate::cache::{EntryKind, KvCache, KvStore, Modality, SegmentData};
use crate::config::{Dtype, WanConfig};
use crate::error::{Result, WamError};
use crate::ops;
use crate::prologue::{CandleOps, Prologue};
use crate::rope::RopeTable;
use crate::weights::TensorSource;

/// How a loaded model runs its forward passes; chosen once, when the model is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// fare-kernels' vectorised CPU kernels over weights packed at load (CPU only; the default
    /// there).
    Kernels,
    /// candle's generic ops over candle tensors (any device; the only backend off the CPU, and
    /// on the CPU the oracle the kernels are checked against).
    Candle,
}

impl Backend {
    /// The default backend for `device`: [`Backend::Kernels`] on the CPU, else
    /// [`Backend::Candle`].
    pub fn default_for(device: &Device) -> Self {
        if device.is_cpu() {
            Backend::Kernels
        } else {
            Backend::Candle
        }
    }
}

/// The form a linear layer is loaded in: packed for the kernels or kept as candle tensors, and
/// the dtype of its weight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Form {
    pack: bool,
    dtype: Dtype,
}

impl Form {
    /// The same dtype as candle tensors (layers that run with candle's ops on either backend).
    fn unpacked(self) -> Form {
        Form {
            pack: false,
            ..self
        }
    }
}

/// A linear layer in PyTorch layout (`weight [out, in]`, `bias [out]`), held in one form.
#[derive(Debug, Clone)]
pub struct Linear {
    out_dim: usize,
    in_dim: usize,
    weights: LinearWeights,
}

/// The one form a linear layer's weights are held in.
#[derive(Debug, Clone)]
enum LinearWeights {
    /// Candle tensors `[out, in]` and `[out]`, for candle's ops.
    Tensors { weight: Tensor, bias: Tensor },
    /// Packed once at load for fare-kernels' micro-kernels (weight and bias).
    Packed(Arc<PackedLinear>),
}

impl Linear {
    /// Loads `name.weight` (in the form's dtype) and `name.bias` (f32); with `form.pack`,
    /// packs them for the CPU kernels and keeps only the packed form.
    fn load(
        src: &TensorSource,
        name: &str,
        (out, inp): (usize, usize),
        dev: &Device,
        form: Form,
    ) -> Result<Self> {
        let wname = format!("{name}.weight");
        let weight = src.get_as(&wname, &[out, inp], dev, form.dtype.candle())?;
        let bias = src.get(&format!("{name}.bias"), &[out], dev)?;
        let weights = if form.pack {
            let b: Vec<f32> = bias.to_vec1()?;
            let flat = weight.flatten_all()?;
            let p = match form.dtype {
                Dtype::F32 => PackedLinear::new(&flat.to_vec1::<f32>()?, out, inp, Some(&b)),
                Dtype::Bf16 => {
                    PackedLinear::new_bf16(&flat.to_vec1::<half::bf16>()?, out, inp, Some(&b))
                }
            }
            .map_err(|e| WamError::invalid(name, e.to_string()))?;
            LinearWeights::Packed(Arc::new(p))
        } else {
            LinearWeights::Tensors { weight, bias }
        };
        Ok(Linear {
            out_dim: out,
            in_dim: inp,
            weights,
        })
    }

    /// `x · Wᵀ + b` over the last dimension with candle's ops; an error on a layer packed for
    /// the kernels backend.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.weights {
            LinearWeights::Tensors { weight, bias } => ops::linear(x, weight, bias),
            LinearWeights::Packed(_) => Err(WamError::invalid(
                "linear",
                "this layer was packed for the kernels backend; candle's ops need a model \
                 loaded with Backend::Candle",
            )),
        }
    }

    /// The packed form, when the layer was packed for the kernels backend.
    pub(crate) fn packed(&self) -> Option<&PackedLinear> {
        match &self.weights {
            LinearWeights::Packed(p) => Some(p),
            LinearWeights::Tensors { .. } => None,
        }
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Parameters (weight and bias).
    fn params(&self) -> usize {
        self.out_dim * self.in_dim + self.out_dim
    }

    /// Bytes the layer's weights occupy in the form they are held in.
    fn bytes(&self) -> usize {
        match &self.weights {
            LinearWeights::Tensors { weight, bias } => tensor_bytes(weight) + tensor_bytes(bias),
            LinearWeights::Packed(p) => p.bytes(),
        }
    }
}

fn tensor_bytes(t: &Tensor) -> usize {
    t.elem_count() * t.dtype().size_in_bytes()
}

/// `condition_embedder` / `condition_embedder_action`: timestep → (temb, 6·width projection).
#[derive(Debug, Clone)]
pub(crate) struct TimeEmbedder {
    pub(crate) linear_1: Linear,
    pub(crate) linear_2: Linear,
    pub(crate) time_proj: Linear,
    pub(crate) freq_dim: usize,
}

impl TimeEmbedder {
    fn load(
        src: &TensorSource,
        prefix: &str,
        cfg: &WanConfig,
        dev: &Device,
        form: Form,
    ) -> Result<Self> {
        let dim = cfg.dim();
        let lin =
            |name: &str, shape| Linear::load(src, &format!("{prefix}.{name}"), shape, dev, form);
        Ok(TimeEmbedder {
            linear_1: lin("time_embedder.linear_1", (dim, cfg.freq_dim))?,
            linear_2: lin("time_embedder.linear_2", (dim, dim))?,
            time_proj: lin("time_proj", (6 * dim, dim))?,
            freq_dim: cfg.freq_dim,
        })
    }
}

/// Self- or cross-attention projections with full-width QK RMSNorm.
#[derive(Debug, Clone)]
pub(crate) struct Attention {
    pub(crate) to_q: Linear,
    pub(crate) to_k: Linear,
    pub(crate) to_v: Linear,
    pub(crate) to_out: Linear,
    pub(crate) norm_q: Tensor,
    pub(crate) norm_k: Tensor,
}

impl Attention {
    /// `form` is q's and out's, `form_kv` k's and v's (the cross-attention's k and v only ever
    /// project the text, once per session, with candle's ops).
    fn load(
        src: &TensorSource,
        prefix: &str,
        dim: usize,
        dev: &Device,
        (form, form_kv): (Form, Form),
    ) -> Result<Self> {
        let lin = |name: &str, form| {
            Linear::load(src, &format!("{prefix}.{name}"), (dim, dim), dev, form)
        };
        Ok(Attention {
            to_q: lin("to_q", form)?,
            to_k: lin("to_k", form_kv)?,
            to_v: lin("to_v", form_kv)?,
            to_out: lin("to_out.0", form)?,
            norm_q: src.get(&format!("{prefix}.norm_q.weight"), &[dim], dev)?,
            norm_k: src.get(&format!("{prefix}.norm_k.weight"), &[dim], dev)?,
        })
    }
}

#[derive(Debug, Clone)]
pub(crate) struct Block {
    pub(crate) attn1: Attention,
    pub(crate) attn2: Attention,
    pub(crate) norm2: Option<(Tensor, Tensor)>,
    pub(crate) ffn_in: Linear,
    pub(crate) ffn_out: Linear,
    /// `scale_shift_table` as `[6, dim]`.
    pub(crate) modulation: Tensor,
}

impl Block {
    fn load(
        src: &TensorSource,
        i: usize,
        cfg: &WanConfig,
        dev: &Device,
        form: Form,
    ) -> Result<Self> {
        let dim = cfg.dim();
        let p = format!("blocks.{i}");
        let norm2 = if cfg.cross_attn_norm {
            Some((
                src.get(&format!("{p}.norm2.weight"), &[dim], dev)?,
                src.get(&format!("{p}.norm2.bias"), &[dim], dev)?,
            ))
        } else {
            None
        };
        Ok(Block {
            attn1: Attention::load(src, &format!("{p}.attn1"), dim, dev, (form, form))?,
            attn2: Attention::load(
                src,
                &format!("{p}.attn2"),
                dim,
                dev,
                (form, form.unpacked()),
            )?,
            norm2,
            ffn_in: Linear::load(
                src,
                &format!("{p}.ffn.net.0.proj"),
                (cfg.ffn_dim, dim),
                dev,
                form,
            )?,
            ffn_out: Linear::load(
                src,
                &format!("{p}.ffn.net.2"),
                (dim, cfg.ffn_dim),
                dev,
                form,
            )?,
            modulation: src
                .get(&format!("{p}.scale_shift_table"), &[1, 6, dim], dev)?
                .reshape((6, dim))?,
        })
    }
}

/// The text conditioning of a session: per layer, the cross-attention K/V of each batch row
/// (row 0 = the instruction, row 1 = the negative prompt when guidance is on), in the one
/// format of the backend that prepared it.
#[derive(Debug, Clone)]
pub struct TextCond {
    pub(crate) rows: usize,
    pub(crate) kv: TextKv,
}

/// The cross-attention K/V of a [`TextCond`].
#[derive(Debug, Clone)]
pub(crate) enum TextKv {
    /// Per layer `[rows, text_len, dim]` tensors, keys after `norm_k` (the candle backend).
    Tensors { k: Vec<Tensor>, v: Vec<Tensor> },
    /// Per layer and row, packed for the attention kernel (the kernels backend).
    Packed(Vec<Vec<PackedKv>>),
}

impl TextCond {
    /// Batch rows available (1, or 2 with the negative prompt).
    pub fn rows(&self) -> usize {
        self.rows
    }
}

/// Sizes of one pass: tokens per row, width, heads, head dimension and the norms' epsilon.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geometry {
    pub(crate) seq: usize,
    pub(crate) c: usize,
    pub(crate) heads: usize,
    pub(crate) hd: usize,
    pub(crate) eps: f32,
}

/// One forward pass to run.
#[derive(Debug)]
pub(crate) struct Pass {
    pub mode: Modality,
    /// `[1, L, features]`: patchified latents or action vectors (shared by every row).
    pub tokens: Tensor,
    /// Batch rows to compute (1 = conditional only, 2 = [cond, uncond]).
    pub rows: usize,
    /// Distinct timesteps of the pass.
    pub timesteps: Vec<f32>,
    /// For each token, its index into `timesteps`.
    pub token_timestep: Vec<u32>,
    /// Per-token RoPE positions.
    pub positions: Vec<[f64; 3]>,
    /// Write this pass's K/V into the cache as a new entry of this kind.
    pub write: Option<(EntryKind, usize)>,
    /// Whether the output head is needed.
    pub need_output: bool,
}

impl Pass {
    /// The cache entry this pass writes (`rows` rows of `len` tokens holding `kv`), when it
    /// writes one.
    pub(crate) fn entry(&self, rows: usize, len: usize, kv: KvStore) -> Option<SegmentData> {
        self.write.map(|(kind, chunk)| SegmentData {
            chunk,
            kind,
            modality: self.mode,
            rows,
            len,
            kv,
        })
    }
}

/// The LingBot-VA transformer's weights.
#[derive(Debug, Clone)]
pub struct Transformer {
    pub(crate) cfg: WanConfig,
    pub(crate) device: Device,
    pub(crate) patch_embedding: Linear,
    pub(crate) action_embedder: Linear,
    pub(crate) text_linear_1: Linear,
    pub(crate) text_linear_2: Linear,
    pub(crate) time_video: TimeEmbedder,
    pub(crate) time_action: TimeEmbedder,
    pub(crate) blocks: Vec<Block>,
    pub(crate) proj_out: Linear,
    pub(crate) action_proj_out: Linear,
    /// `scale_shift_table` of the output head as `[2, dim]`.
    pub(crate) out_modulation: Tensor,
    /// The backend chosen at load; it fixed the form of the weights.
    pub(crate) backend: Backend,
    /// The dtype of the linear layers' weights, chosen at load.
    pub(crate) dtype: Dtype,
}

impl Transformer {
    /// Loads every tensor the forward pass uses, by its reference name, for the device's
    /// default backend ([`Backend::default_for`]).
    pub fn load(cfg: &WanConfig, src: &TensorSource, dev: &Device) -> Result<Self> {
        Self::load_with(cfg, src, dev, Backend::default_for(dev))
    }

    /// [`Transformer::load`] for a chosen backend ([`Backend::Kernels`] needs the CPU), in f32.
    pub fn load_with(
        cfg: &WanConfig,
        src: &TensorSource,
        dev: &Device,
        backend: Backend,
    ) -> Result<Self> {
        Self::load_as(cfg, src, dev, backend, Dtype::F32)
    }

    /// [`Transformer::load_with`] with the linear layers' weights in `dtype`.
    pub fn load_as(
        cfg: &WanConfig,
        src: &TensorSource,
        dev: &Device,
        backend: Backend,
        dtype: Dtype,
    ) -> Result<Self> {
        if backend == Backend::Kernels && !dev.is_cpu() {
            return Err(WamError::invalid(
                "backend",
                "the kernels backend runs on the CPU only; use Backend::Candle on this device",
            ));
        }
        let pack = Form {
            pack: backend == Backend::Kernels,
            dtype,
        };
        let dim = cfg.dim();
        let blocks = (0..cfg.num_layers)
            .map(|i| Block::load(src, i, cfg, dev, pack))
            .collect::<Result<Vec<_>>>()?;
        // The text projections run once per session, with candle's ops on either backend.
        let text = |name: &str, shape| Linear::load(src, name, shape, dev, pack.unpacked());
        Ok(Transformer {
            cfg: cfg.clone(),
            device: dev.clone(),
            patch_embedding: Linear::load(
                src,
                "patch_embedding_mlp",
                (dim, cfg.patch_features()),
                dev,
                pack,
            )?,
            action_embedder: Linear::load(
                src,
                "action_embedder",
                (dim, cfg.action_dim),
                dev,
                pack,
            )?,
            text_linear_1: text(
                "condition_embedder.text_embedder.linear_1",
                (dim, cfg.text_dim),
            )?,
            text_linear_2: text("condition_embedder.text_embedder.linear_2", (dim, dim))?,
            time_video: TimeEmbedder::load(src, "condition_embedder", cfg, dev, pack)?,
            time_action: TimeEmbedder::load(src, "condition_embedder_action", cfg, dev, pack)?,
            blocks,
            proj_out: Linear::load(src, "proj_out", (cfg.out_features(), dim), dev, pack)?,
            action_proj_out: Linear::load(
                src,
                "action_proj_out",
                (cfg.action_dim, dim),
                dev,
                pack,
            )?,
            out_modulation: src
                .get("scale_shift_table", &[1, 2, dim], dev)?
                .reshape((2, dim))?,
            backend,
            dtype,
        })
    }

    /// The model config.
    pub fn config(&self) -> &WanConfig {
        &self.cfg
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Projects the text embeddings and precomputes every layer's cross-attention K/V.
    /// `cond` and `uncond` are `[1, text_len, text_dim]`.
    pub fn prepare_text(&self, cond: &Tensor, uncond: Option<&Tensor>) -> Result<TextCond> {
        let td = self.cfg.text_dim;
        let check = |t: &Tensor, name: &str| -> Result<()> {
            let d = t.dims();
            if d.len() != 3 || d[0] != 1 || d[2] != td || d[1] == 0 {
                return Err(WamError::invalid(
                    name,
                    format!("expected [1, text_len, {td}], got {d:?}"),
                ));
            }
            Ok(())
        };
        check(cond, "text_emb")?;
        let text = match uncond {
            Some(u) => {
                check(u, "negative_text_emb")?;
                if u.dims() != cond.dims() {
                    return Err(WamError::invalid(
                        "negative_text_emb",
                        format!(
                            "must have the instruction's shape {:?}, got {:?}",
                            cond.dims(),
                            u.dims()
                        ),
                    ));
                }
                Tensor::cat(&[cond, u], 0)?
            }
            None => cond.clone(),
        };
        let text = text.to_device(&self.device)?.to_dtype(DType::F32)?;
        let h = ops::gelu_tanh(&self.text_linear_1.forward(&text)?)?;
        let txt = self.text_linear_2.forward(&h)?;
        let eps = self.cfg.eps as f32;
        let mut k = Vec::with_capacity(self.blocks.len());
        let mut v = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            k.push(ops::rms_norm(
                &b.attn2.to_k.forward(&txt)?,
                &b.attn2.norm_k,
                eps,
            )?);
            v.push(b.attn2.to_v.forward(&txt)?);
        }
        let rows = text.dim(0)?;
        let kv = if self.backend == Backend::Kernels {
            let heads = self.cfg.num_attention_heads;
            let hd = self.cfg.attention_head_dim;
            let c = self.cfg.dim();
            let mut layers = Vec::with_capacity(k.len());
            for (kl, vl) in k.iter().zip(&v) {
                let tl = kl.dim(1)?;
                let kh: Vec<f32> = kl.flatten_all()?.to_vec1()?;
                let vh: Vec<f32> = vl.flatten_all()?.to_vec1()?;
                let per_row = (0..rows)
                    .map(|r| {
                        let span = r * tl * c..(r + 1) * tl * c;
                        PackedKv::new(&kh[span.clone()], &vh[span], tl, c, heads, hd, KvDtype::F32)
                            .map_err(|e| WamError::invalid("text", e.to_string()))
                    })
                    .collect::<Result<Vec<_>>>()?;
                layers.push(per_row);
            }
            TextKv::Packed(layers)
        } else {
            TextKv::Tensors { k, v }
        };
        Ok(TextCond { rows, kv })
    }

    /// The backend chosen at load.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The dtype of the linear layers' weights, chosen at load.
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// Runs one forward pass over `cache`, evicting first as the reference does, and writing
    /// the pass's K/V as a new entry when asked. Returns the output `[rows, L, out_features]`
    /// when `need_output`.
    pub(crate) fn run_pass(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        pass: Pass,
    ) -> Result<Option<Tensor>> {
        if pass.rows > text.rows {
            return Err(WamError::invalid(
                "rows",
                format!(
                    "pass needs {} batch rows but the text conditioning has {}",
                    pass.rows, text.rows
                ),
            ));
        }
        match self.backend {
            Backend::Kernels => self.run_pass_cpu(cache, text, pass),
            Backend::Candle => self.run_pass_generic(cache, text, pass),
        }
    }

    /// The sizes of `pass` on this model.
    pub(crate) fn geometry(&self, pass: &Pass) -> Result<Geometry> {
        let (_, seq, _) = pass.tokens.dims3()?;
        Ok(Geometry {
            seq,
            c: self.cfg.dim(),
            heads: self.cfg.num_attention_heads,
            hd: self.cfg.attention_head_dim,
            eps: self.cfg.eps as f32,
        })
    }

    /// The forward pass with candle's ops (any device).
    pub(crate) fn run_pass_generic(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        pass: Pass,
    ) -> Result<Option<Tensor>> {
        let cfg = &self.cfg;
        let Geometry {
            seq,
            c: dim,
            heads,
            eps,
            ..
        } = self.geometry(&pass)?;
        let rows = pass.rows;
        let TextKv::Tensors {
            k: text_k,
            v: text_v,
        } = &text.kv
        else {
            return Err(WamError::invalid(
                "text",
                "this text conditioning was prepared by the kernels backend (packed K/V); \
                 prepare it with the same model",
            ));
        };
        cache.make_room(seq)?;

        let o = CandleOps {
            device: &self.device,
            eps,
        };
        // x0: [1, L, dim]
        let Prologue { x0, temb, tproj } =
            self.prologue(&o, pass.mode, &pass.tokens, &pass.timesteps)?;
        let mut x = if rows == 1 {
            x0
        } else {
            x0.broadcast_as((rows, seq, dim))?.contiguous()?
        };
        let groups = pass.timesteps.len();
        let idx = Tensor::from_slice(&pass.token_timestep, seq, &self.device)?;
        let tproj = tproj.reshape((groups, 6, dim))?;
        let rope = RopeTable::new(cfg.rope_split(), &pass.positions, &self.device)?;
        let kv_dtype = self.dtype.candle();

        let mut written_k = Vec::new();
        let mut written_v = Vec::new();
        let last = self.blocks.len() - 1;
        for (li, b) in self.blocks.iter().enumerate() {
            // modulation per distinct timestep, gathered per token: [L, 6, dim]
            let m = tproj
                .broadcast_add(&b.modulation.unsqueeze(0)?)?
                .index_select(&idx, 0)?;
            let part = |i: usize| -> Result<Tensor> { Ok(m.i((.., i, ..))?.contiguous()?) };
            let (shift, scale, gate) = (part(0)?, part(1)?, part(2)?);

            // 1. self-attention over the cache and the pass's own tokens
            let h = ops::layer_norm_modulate(&x, &shift, &scale, eps)?;
            let k = ops::rms_norm(&b.attn1.to_k.forward(&h)?, &b.attn1.norm_k, eps)?;
            let k = ops::rope(&k, &rope, heads)?;
            let v = b.attn1.to_v.forward(&h)?;
            // K/V as the cache stores them (bf16 for a bf16 model), for this pass's own
            // attention too: later passes read the same values.
            let (k, v) = (k.to_dtype(kv_dtype)?, v.to_dtype(kv_dtype)?);
            if pass.write.is_some() {
                written_k.push(k.clone());
                written_v.push(v.clone());
            }
            if li == last && !pass.need_output {
                break;
            }
            let q = ops::rms_norm(&b.attn1.to_q.forward(&h)?, &b.attn1.norm_q, eps)?;
            let q = ops::rope(&q, &rope, heads)?;
            let mut blocks_k = Vec::with_capacity(rows);
            let mut blocks_v = Vec::with_capacity(rows);
            for r in 0..rows {
                let mut ks = Vec::with_capacity(cache.segments().len() + 1);
                let mut vs = Vec::with_capacity(cache.segments().len() + 1);
                for s in cache.segments() {
                    ks.push(s.k(li, r)?);
                    vs.push(s.v(li, r)?);
                }
                ks.push(k.get(r)?);
                vs.push(v.get(r)?);
                blocks_k.push(ks);
                blocks_v.push(vs);
            }
            let attn = ops::attention(&q, &blocks_k, &blocks_v, heads)?;
            let out = b.attn1.to_out.forward(&attn)?;
            x = ops::gated_residual(&x, &out, &gate)?;

            // 2. cross-attention over the text (no RoPE, no gate)
            let h = match &b.norm2 {
                Some((w, bias)) => ops::layer_norm_affine(&x, w, bias, eps)?,
                None => x.clone(),
            };
            let q = ops::rms_norm(&b.attn2.to_q.forward(&h)?, &b.attn2.norm_q, eps)?;
            let mut tk = Vec::with_capacity(rows);
            let mut tv = Vec::with_capacity(rows);
            for r in 0..rows {
                tk.push(vec![text_k[li].get(r)?]);
                tv.push(vec![text_v[li].get(r)?]);
            }
            let attn = ops::attention(&q, &tk, &tv, heads)?;
            x = (x + b.attn2.to_out.forward(&attn)?)?;

            // 3. feed-forward
            let (c_shift, c_scale, c_gate) = (part(3)?, part(4)?, part(5)?);
            let h = ops::layer_norm_modulate(&x, &c_shift, &c_scale, eps)?;
            let ff = b
                .ffn_out
                .forward(&ops::gelu_tanh(&b.ffn_in.forward(&h)?)?)?;
            x = ops::gated_residual(&x, &ff, &c_gate)?;
        }

        let kv = KvStore::Tensors {
            k: written_k,
            v: written_v,
        };
        if let Some(entry) = pass.entry(rows, seq, kv) {
            cache.push(entry)?;
        }
        if !pass.need_output {
            return Ok(None);
        }
        Ok(Some(self.head(
            &o,
            pass.mode,
            &x,
            &temb,
            &pass.token_timestep,
        )?))
    }

    /// Every linear layer and every other weight tensor (norms, modulation tables).
    fn weights(&self) -> (Vec<&Linear>, Vec<&Tensor>) {
        let mut lin = vec![
            &self.patch_embedding,
            &self.action_embedder,
            &self.text_linear_1,
            &self.text_linear_2,
            &self.proj_out,
            &self.action_proj_out,
        ];
        let mut other = vec![&self.out_modulation];
        for t in [&self.time_video, &self.time_action] {
            lin.extend([&t.linear_1, &t.linear_2, &t.time_proj]);
        }
        for b in &self.blocks {
            for a in [&b.attn1, &b.attn2] {
                lin.extend([&a.to_q, &a.to_k, &a.to_v, &a.to_out]);
                other.extend([&a.norm_q, &a.norm_k]);
            }
            lin.extend([&b.ffn_in, &b.ffn_out]);
            other.push(&b.modulation);
            if let Some((w, bias)) = &b.norm2 {
                other.extend([w, bias]);
            }
        }
        (lin, other)
    }

    /// Total parameter count the forward pass uses.
    pub fn parameter_count(&self) -> usize {
        let (lin, other) = self.weights();
        lin.iter().map(|l| l.params()).sum::<usize>()
            + other.iter().map(|t| t.elem_count()).sum::<usize>()
    }

    /// Bytes the weights occupy as held (each weight in one form: tensors, or packed for the
    /// kernels backend, whose panels may be padded).
    pub fn weight_bytes(&self) -> usize {
        let (lin, other) = self.weights();
        lin.iter().map(|l| l.bytes()).sum::<usize>()
            + other.iter().map(|t| tensor_bytes(t)).sum::<usize>()
    }
}
