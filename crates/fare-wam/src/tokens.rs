//! What the transformer reads and writes, as token layouts: latents as video patch tokens and
//! back ([`patchify`], [`unpatchify`]), action tensors as action tokens and back
//! ([`action_tokens`], [`action_untokens`]), and a timestep as its sinusoidal features
//! ([`sinusoidal_embedding`]). Each follows the reference's layout exactly (the einops pattern
//! is in its doc).

use candle_core::{Tensor, D};

use crate::error::{Result, WamError};

/// Base of the sinusoidal timestep embedding (diffusers' `max_period`).
pub const TIMESTEP_MAX_PERIOD: f32 = 10000.0;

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
