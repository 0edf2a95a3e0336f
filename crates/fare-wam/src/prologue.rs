//! The prologue and the output head of a forward pass, written once for both backends.
//!
//! The prologue embeds the pass's tokens (patch or action embedding) and computes the time
//! embedding once per distinct timestep: `temb = linear_2(silu(linear_1(sinusoid(t))))` and
//! its `6·width` projection `time_proj(silu(temb))`. The head LayerNorms the last hidden state
//! with the output modulation `out_modulation + temb[g]` (from `temb`, not its projection)
//! and applies the mode's output projection. Each backend supplies the primitives
//! ([`PassOps`]): candle's ops on tensors ([`CandleOps`]) or fare-kernels on host buffers
//! (the CPU kernels backend). Nothing here changes the arithmetic of either backend.

use candle_core::{Device, IndexOp, Tensor};

use crate::cache::Modality;
use crate::error::Result;
use crate::model::{Linear, TimeEmbedder, Transformer};
use crate::ops;
use crate::tokens::sinusoidal_embedding;

/// The primitives the prologue and head need, per backend.
pub(crate) trait PassOps {
    /// An activation: a tensor or a host buffer, rows of features.
    type Act;
    /// A host matrix `[rows, cols]` as an activation.
    fn host(&self, v: Vec<f32>, rows: usize, cols: usize) -> Result<Self::Act>;
    /// The pass's input tokens `[1, L, features]` through `l`.
    fn embed(&self, l: &Linear, tokens: &Tensor) -> Result<Self::Act>;
    /// `x · Wᵀ + b` over the last dimension.
    fn linear(&self, l: &Linear, x: &Self::Act) -> Result<Self::Act>;
    /// `silu(x)` into a new activation.
    fn silu(&self, x: &Self::Act) -> Result<Self::Act>;
    /// LayerNorm of every token of `x` (all batch rows) modulated by
    /// `shift = base[0] + temb[g]`, `scale = base[1] + temb[g]`, with `g` the token's entry of
    /// `token_timestep` (one batch row's tokens; every row has the same).
    fn head_modulate(
        &self,
        x: &Self::Act,
        temb: &Self::Act,
        base: &Tensor,
        token_timestep: &[u32],
    ) -> Result<Self::Act>;
}

/// What the prologue gives a pass.
pub(crate) struct Prologue<A> {
    /// The embedded tokens of one batch row, `[L, width]` (every row starts the same).
    pub(crate) x0: A,
    /// The time embedding per distinct timestep, `[G, width]`.
    pub(crate) temb: A,
    /// Its projection, `[G, 6·width]`.
    pub(crate) tproj: A,
}

impl TimeEmbedder {
    /// Returns (temb `[G, dim]`, projection `[G, 6·dim]`) for `G` timesteps.
    pub(crate) fn forward<O: PassOps>(&self, o: &O, timesteps: &[f32]) -> Result<(O::Act, O::Act)> {
        let emb = sinusoidal_embedding(timesteps, self.freq_dim);
        let emb = o.host(emb, timesteps.len(), self.freq_dim)?;
        let temb = o.linear(&self.linear_2, &o.silu(&o.linear(&self.linear_1, &emb)?)?)?;
        let proj = o.linear(&self.time_proj, &o.silu(&temb)?)?;
        Ok((temb, proj))
    }
}

impl Transformer {
    /// The embedding and the time embedding of a pass in `mode`.
    pub(crate) fn prologue<O: PassOps>(
        &self,
        o: &O,
        mode: Modality,
        tokens: &Tensor,
        timesteps: &[f32],
    ) -> Result<Prologue<O::Act>> {
        let (embed, time) = match mode {
            Modality::Video => (&self.patch_embedding, &self.time_video),
            Modality::Action => (&self.action_embedder, &self.time_action),
        };
        let x0 = o.embed(embed, tokens)?;
        let (temb, tproj) = time.forward(o, timesteps)?;
        Ok(Prologue { x0, temb, tproj })
    }

    /// The output head over the last hidden state `x` of a pass in `mode`.
    pub(crate) fn head<O: PassOps>(
        &self,
        o: &O,
        mode: Modality,
        x: &O::Act,
        temb: &O::Act,
        token_timestep: &[u32],
    ) -> Result<O::Act> {
        let h = o.head_modulate(x, temb, &self.out_modulation, token_timestep)?;
        let out = match mode {
            Modality::Video => &self.proj_out,
            Modality::Action => &self.action_proj_out,
        };
        o.linear(out, &h)
    }
}

/// The candle backend's primitives (any device).
pub(crate) struct CandleOps<'a> {
    pub(crate) device: &'a Device,
    pub(crate) eps: f32,
}

impl PassOps for CandleOps<'_> {
    type Act = Tensor;

    fn host(&self, v: Vec<f32>, rows: usize, cols: usize) -> Result<Tensor> {
        Ok(Tensor::from_vec(v, (rows, cols), self.device)?)
    }

    fn embed(&self, l: &Linear, tokens: &Tensor) -> Result<Tensor> {
        l.forward(tokens)
    }

    fn linear(&self, l: &Linear, x: &Tensor) -> Result<Tensor> {
        l.forward(x)
    }

    fn silu(&self, x: &Tensor) -> Result<Tensor> {
        ops::silu(x)
    }

    fn head_modulate(
        &self,
        x: &Tensor,
        temb: &Tensor,
        base: &Tensor,
        token_timestep: &[u32],
    ) -> Result<Tensor> {
        let idx = Tensor::from_slice(token_timestep, token_timestep.len(), self.device)?;
        let m = temb
            .unsqueeze(1)?
            .broadcast_add(&base.unsqueeze(0)?)?
            .index_select(&idx, 0)?;
        let shift = m.i((.., 0, ..))?.contiguous()?;
        let scale = m.i((.., 1, ..))?.contiguous()?;
        ops::layer_norm_modulate(x, &shift, &scale, self.eps)
    }
}
