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

use std::sync::Arc;

use candle_core::{DType, Device, IndexOp, Tensor, D};
use fare_kernels::{PackedKv, PackedLinear};

use crate::cache::{EntryKind, KvCache, KvStore, Modality, SegmentData};
use crate::config::WanConfig;
use crate::error::{Result, WamError};
use crate::ops;
use crate::rope::RopeTable;
use crate::weights::TensorSource;

/// Base of the sinusoidal timestep embedding (diffusers' `max_period`).
pub const TIMESTEP_MAX_PERIOD: f32 = 10000.0;

/// A linear layer in PyTorch layout: `weight [out, in]`, `bias [out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Tensor,
    /// `[out]`.
    pub bias: Tensor,
    /// On the CPU, the same weight and bias packed once for fare-kernels' micro-kernels.
    pub packed: Option<Arc<PackedLinear>>,
}

impl Linear {
    fn load(src: &TensorSource, name: &str, out: usize, inp: usize, dev: &Device) -> Result<Self> {
        let weight = src.get(&format!("{name}.weight"), &[out, inp], dev)?;
        let bias = src.get(&format!("{name}.bias"), &[out], dev)?;
        let packed = if dev.is_cpu() {
            let w: Vec<f32> = weight.flatten_all()?.to_vec1()?;
            let b: Vec<f32> = bias.to_vec1()?;
            let p = PackedLinear::new(&w, out, inp, Some(&b))
                .map_err(|e| WamError::invalid(name, e.to_string()))?;
            Some(Arc::new(p))
        } else {
            None
        };
        Ok(Linear {
            weight,
            bias,
            packed,
        })
    }

    /// `x · Wᵀ + b` over the last dimension.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::linear(x, &self.weight, &self.bias)
    }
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
    fn load(src: &TensorSource, prefix: &str, cfg: &WanConfig, dev: &Device) -> Result<Self> {
        let dim = cfg.dim();
        Ok(TimeEmbedder {
            linear_1: Linear::load(
                src,
                &format!("{prefix}.time_embedder.linear_1"),
                dim,
                cfg.freq_dim,
                dev,
            )?,
            linear_2: Linear::load(
                src,
                &format!("{prefix}.time_embedder.linear_2"),
                dim,
                dim,
                dev,
            )?,
            time_proj: Linear::load(src, &format!("{prefix}.time_proj"), 6 * dim, dim, dev)?,
            freq_dim: cfg.freq_dim,
        })
    }

    /// Returns (temb `[G, dim]`, projection `[G, 6·dim]`) for `G` timesteps.
    fn forward(&self, timesteps: &[f32], dev: &Device) -> Result<(Tensor, Tensor)> {
        let emb = sinusoidal_embedding(timesteps, self.freq_dim);
        let emb = Tensor::from_vec(emb, (timesteps.len(), self.freq_dim), dev)?;
        let temb = self
            .linear_2
            .forward(&ops::silu(&self.linear_1.forward(&emb)?)?)?;
        let proj = self.time_proj.forward(&ops::silu(&temb)?)?;
        Ok((temb, proj))
    }
}

/// diffusers' `Timesteps(freq_dim, flip_sin_to_cos=True, downscale_freq_shift=0)` in the same
/// f32 arithmetic: `[cos(t·e_j) …, sin(t·e_j) …]` with `e_j = exp(−ln(10000)·j / half)`.
pub fn sinusoidal_embedding(timesteps: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let neg_log = -TIMESTEP_MAX_PERIOD.ln();
    let freqs: Vec<f32> = (0..half)
        .map(|j| {
            let e = neg_log * j as f32 / half as f32;
            (e as f64).exp() as f32
        })
        .collect();
    let mut out = Vec::with_capacity(timesteps.len() * dim);
    for &t in timesteps {
        let args: Vec<f32> = freqs.iter().map(|&f| t * f).collect();
        out.extend(args.iter().map(|&a| (a as f64).cos() as f32));
        out.extend(args.iter().map(|&a| (a as f64).sin() as f32));
    }
    out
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
    fn load(src: &TensorSource, prefix: &str, dim: usize, dev: &Device) -> Result<Self> {
        Ok(Attention {
            to_q: Linear::load(src, &format!("{prefix}.to_q"), dim, dim, dev)?,
            to_k: Linear::load(src, &format!("{prefix}.to_k"), dim, dim, dev)?,
            to_v: Linear::load(src, &format!("{prefix}.to_v"), dim, dim, dev)?,
            to_out: Linear::load(src, &format!("{prefix}.to_out.0"), dim, dim, dev)?,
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
    fn load(src: &TensorSource, i: usize, cfg: &WanConfig, dev: &Device) -> Result<Self> {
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
            attn1: Attention::load(src, &format!("{p}.attn1"), dim, dev)?,
            attn2: Attention::load(src, &format!("{p}.attn2"), dim, dev)?,
            norm2,
            ffn_in: Linear::load(src, &format!("{p}.ffn.net.0.proj"), cfg.ffn_dim, dim, dev)?,
            ffn_out: Linear::load(src, &format!("{p}.ffn.net.2"), dim, cfg.ffn_dim, dev)?,
            modulation: src
                .get(&format!("{p}.scale_shift_table"), &[1, 6, dim], dev)?
                .reshape((6, dim))?,
        })
    }
}

/// The text conditioning of a session: per layer, the cross-attention K/V of each batch row
/// (row 0 = the instruction, row 1 = the negative prompt when guidance is on).
#[derive(Debug, Clone)]
pub struct TextCond {
    pub(crate) rows: usize,
    /// On the CPU path, per layer and row, the same K/V packed for the attention kernel.
    pub(crate) packed: Option<Vec<Vec<PackedKv>>>,
    /// Per layer `[rows, text_len, dim]`, after `norm_k`.
    pub(crate) k: Vec<Tensor>,
    /// Per layer `[rows, text_len, dim]`.
    pub(crate) v: Vec<Tensor>,
}

impl TextCond {
    /// Batch rows available (1, or 2 with the negative prompt).
    pub fn rows(&self) -> usize {
        self.rows
    }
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
    /// Run passes with the CPU kernels (the default on CPU) or with candle's generic ops.
    pub(crate) cpu_kernels: bool,
}

impl Transformer {
    /// Loads every tensor the forward pass uses, by its reference name.
    pub fn load(cfg: &WanConfig, src: &TensorSource, dev: &Device) -> Result<Self> {
        let dim = cfg.dim();
        let blocks = (0..cfg.num_layers)
            .map(|i| Block::load(src, i, cfg, dev))
            .collect::<Result<Vec<_>>>()?;
        Ok(Transformer {
            cfg: cfg.clone(),
            device: dev.clone(),
            patch_embedding: Linear::load(
                src,
                "patch_embedding_mlp",
                dim,
                cfg.patch_features(),
                dev,
            )?,
            action_embedder: Linear::load(src, "action_embedder", dim, cfg.action_dim, dev)?,
            text_linear_1: Linear::load(
                src,
                "condition_embedder.text_embedder.linear_1",
                dim,
                cfg.text_dim,
                dev,
            )?,
            text_linear_2: Linear::load(
                src,
                "condition_embedder.text_embedder.linear_2",
                dim,
                dim,
                dev,
            )?,
            time_video: TimeEmbedder::load(src, "condition_embedder", cfg, dev)?,
            time_action: TimeEmbedder::load(src, "condition_embedder_action", cfg, dev)?,
            blocks,
            proj_out: Linear::load(src, "proj_out", cfg.out_features(), dim, dev)?,
            action_proj_out: Linear::load(src, "action_proj_out", cfg.action_dim, dim, dev)?,
            out_modulation: src
                .get("scale_shift_table", &[1, 2, dim], dev)?
                .reshape((2, dim))?,
            cpu_kernels: dev.is_cpu(),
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
        let packed = if self.cpu_kernels {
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
                        PackedKv::new(&kh[span.clone()], &vh[span], tl, c, heads, hd)
                            .map_err(|e| WamError::invalid("text", e.to_string()))
                    })
                    .collect::<Result<Vec<_>>>()?;
                layers.push(per_row);
            }
            Some(layers)
        } else {
            None
        };
        Ok(TextCond { rows, packed, k, v })
    }

    /// Chooses candle's generic ops instead of the CPU kernels (on CPU; other devices always
    /// use the generic ops). Both compute the same function; tests compare them.
    pub fn set_generic_ops(&mut self, generic: bool) {
        self.cpu_kernels = !generic && self.device.is_cpu();
    }

    /// Whether passes run on the CPU kernels.
    pub fn uses_cpu_kernels(&self) -> bool {
        self.cpu_kernels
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
        if self.cpu_kernels {
            self.run_pass_cpu(cache, text, pass)
        } else {
            self.run_pass_generic(cache, text, pass)
        }
    }

    /// The forward pass with candle's ops (any device).
    pub(crate) fn run_pass_generic(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        pass: Pass,
    ) -> Result<Option<Tensor>> {
        let cfg = &self.cfg;
        let dim = cfg.dim();
        let heads = cfg.num_attention_heads;
        let eps = cfg.eps as f32;
        let (_, seq, _) = pass.tokens.dims3()?;
        let rows = pass.rows;
        cache.make_room(seq)?;

        let (embed, time) = match pass.mode {
            Modality::Video => (&self.patch_embedding, &self.time_video),
            Modality::Action => (&self.action_embedder, &self.time_action),
        };
        let x0 = embed.forward(&pass.tokens)?; // [1, L, dim]
        let mut x = if rows == 1 {
            x0
        } else {
            x0.broadcast_as((rows, seq, dim))?.contiguous()?
        };
        let (temb, tproj) = time.forward(&pass.timesteps, &self.device)?;
        let groups = pass.timesteps.len();
        let idx = Tensor::from_slice(&pass.token_timestep, seq, &self.device)?;
        let tproj = tproj.reshape((groups, 6, dim))?;
        let rope = RopeTable::new(cfg.rope_split(), &pass.positions, &self.device)?;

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
                tk.push(vec![text.k[li].get(r)?]);
                tv.push(vec![text.v[li].get(r)?]);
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

        if let Some((kind, chunk)) = pass.write {
            cache.push(SegmentData {
                chunk,
                kind,
                modality: pass.mode,
                rows,
                len: seq,
                kv: KvStore::Tensors {
                    k: written_k,
                    v: written_v,
                },
            })?;
        }
        if !pass.need_output {
            return Ok(None);
        }
        // output head: modulation from temb (not its projection)
        let m = temb
            .unsqueeze(1)?
            .broadcast_add(&self.out_modulation.unsqueeze(0)?)?
            .index_select(&idx, 0)?;
        let shift = m.i((.., 0, ..))?.contiguous()?;
        let scale = m.i((.., 1, ..))?.contiguous()?;
        let h = ops::layer_norm_modulate(&x, &shift, &scale, eps)?;
        let out = match pass.mode {
            Modality::Video => self.proj_out.forward(&h)?,
            Modality::Action => self.action_proj_out.forward(&h)?,
        };
        Ok(Some(out))
    }

    /// Total parameter count the forward pass uses.
    pub fn parameter_count(&self) -> usize {
        let lin = |l: &Linear| l.weight.elem_count() + l.bias.elem_count();
        let att = |a: &Attention| {
            lin(&a.to_q) + lin(&a.to_k) + lin(&a.to_v) + lin(&a.to_out) + 2 * self.cfg.dim()
        };
        let time = |t: &TimeEmbedder| lin(&t.linear_1) + lin(&t.linear_2) + lin(&t.time_proj);
        let blocks: usize = self
            .blocks
            .iter()
            .map(|b| {
                att(&b.attn1)
                    + att(&b.attn2)
                    + lin(&b.ffn_in)
                    + lin(&b.ffn_out)
                    + b.modulation.elem_count()
                    + b.norm2.as_ref().map_or(0, |_| 2 * self.cfg.dim())
            })
            .sum();
        blocks
            + lin(&self.patch_embedding)
            + lin(&self.action_embedder)
            + lin(&self.text_linear_1)
            + lin(&self.text_linear_2)
            + time(&self.time_video)
            + time(&self.time_action)
            + lin(&self.proj_out)
            + lin(&self.action_proj_out)
            + self.out_modulation.elem_count()
    }
}

/// Patchifies latents `[1, C, F, H, W]` into tokens `[1, F'·H'·W', C·pf·ph·pw]` in the
/// reference's `b c (f p1) (h p2) (w p3) -> b (f h w) (c p1 p2 p3)` order.
pub fn patchify(latents: &Tensor, patch: [usize; 3]) -> Result<Tensor> {
    let (b, c, f, h, w) = latents.dims5()?;
    let [pf, ph, pw] = patch;
    if f % pf != 0 || h % ph != 0 || w % pw != 0 {
        return Err(WamError::invalid(
            "latents",
            format!(
                "shape {:?} is not divisible by patch {patch:?}",
                latents.dims()
            ),
        ));
    }
    let t = latents
        .reshape(&[b, c, f / pf, pf, h / ph, ph, w / pw, pw][..])?
        .permute([0, 2, 4, 6, 1, 3, 5, 7])?
        .contiguous()?;
    Ok(t.reshape((b, (f / pf) * (h / ph) * (w / pw), c * pf * ph * pw))?)
}

/// Inverse of the output layout: `[B, F'·H'·W', pf·ph·pw·C]` (the reference's `(n c)` order)
/// into latents `[B, C, F, H, W]`.
pub fn unpatchify(
    tokens: &Tensor,
    patch: [usize; 3],
    channels: usize,
    grid: [usize; 3],
) -> Result<Tensor> {
    let (b, _, _) = tokens.dims3()?;
    let [pf, ph, pw] = patch;
    let [gf, gh, gw] = grid;
    let t = tokens
        .reshape(&[b, gf, gh, gw, pf, ph, pw, channels][..])?
        .permute([0, 7, 1, 4, 2, 5, 3, 6])?
        .contiguous()?;
    Ok(t.reshape((b, channels, gf * pf, gh * ph, gw * pw))?)
}

/// Action tensor `[1, C, F, A, 1]` into tokens `[1, F·A, C]` (`b c f h w -> b (f h w) c`).
pub fn action_tokens(actions: &Tensor) -> Result<Tensor> {
    let (b, c, f, a, w) = actions.dims5()?;
    Ok(actions
        .permute([0, 2, 3, 4, 1])?
        .contiguous()?
        .reshape((b, f * a * w, c))?)
}

/// Output tokens `[B, F·A, C]` back into `[B, C, F, A, 1]`.
pub fn action_untokens(tokens: &Tensor, frames: usize) -> Result<Tensor> {
    let (b, l, c) = tokens.dims3()?;
    Ok(tokens
        .reshape((b, frames, l / frames, c))?
        .permute([0, 3, 1, 2])?
        .contiguous()?
        .unsqueeze(D::Minus1)?)
}
