//! The primitives of the generic (candle ops, any device) forward pass. The CPU fast path
//! (`cpu.rs`) computes the same with fare-kernels.
//!
//! Shapes: activations are `[rows, tokens, width]` (or any leading dims for elementwise ops);
//! per-token modulation tensors are `[tokens, width]` and broadcast over rows.

use candle_core::{DType, Tensor, D};

use crate::error::{Result, WamError};
use crate::rope::RopeTable;

/// `x · Wᵀ + b` over the last dimension; `w` is `[out, in]` (PyTorch layout). A `w` held in
/// another dtype than `x` (bf16) multiplies in `w`'s dtype, `x` rounded to it, as PyTorch's
/// autocast does; the product comes back in `x`'s dtype before the bias is added.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims
        .last()
        .ok_or_else(|| WamError::invalid("x", "rank 0"))?;
    let n = x.elem_count() / inp.max(1);
    let out = w.dim(0)?;
    let x2 = x.reshape((n, inp))?;
    let prod = if w.dtype() == x.dtype() {
        x2.matmul(&w.t()?)?
    } else {
        x2.to_dtype(w.dtype())?
            .matmul(&w.t()?)?
            .to_dtype(x.dtype())?
    };
    let y = prod.broadcast_add(b)?;
    let mut od = dims;
    *od.last_mut().expect("rank checked") = out;
    Ok(y.reshape(od)?)
}

/// SiLU.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    Ok(x.silu()?)
}

/// GELU with the tanh approximation (PyTorch `gelu(approximate='tanh')`).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    Ok(x.gelu()?)
}

/// RMSNorm over the last dimension with affine weight.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    Ok(candle_nn::ops::rms_norm(&x.contiguous()?, w, eps)?)
}

fn layer_norm_plain(x: &Tensor, eps: f32) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    let ones = Tensor::ones(c, DType::F32, x.device())?;
    let zeros = Tensor::zeros(c, DType::F32, x.device())?;
    Ok(candle_nn::ops::layer_norm(
        &x.contiguous()?,
        &ones,
        &zeros,
        eps,
    )?)
}

/// `LayerNorm(x) · (1 + scale) + shift` with LayerNorm without affine; `shift`, `scale` are
/// `[tokens, width]` and broadcast over the rows of `x` `[rows, tokens, width]`.
pub fn layer_norm_modulate(x: &Tensor, shift: &Tensor, scale: &Tensor, eps: f32) -> Result<Tensor> {
    let n = layer_norm_plain(x, eps)?;
    Ok(n.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)?)
}

/// LayerNorm with affine weight and bias.
pub fn layer_norm_affine(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    Ok(candle_nn::ops::layer_norm(&x.contiguous()?, w, b, eps)?)
}

/// `x + gate · y` with `gate` `[tokens, width]` broadcast over rows.
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    Ok((x + y.broadcast_mul(gate)?)?)
}

/// Interleaved RoPE of `x` `[rows, tokens, heads·d]`.
pub fn rope(x: &Tensor, table: &RopeTable, heads: usize) -> Result<Tensor> {
    let (r, l, c) = x.dims3()?;
    let d = c / heads;
    let xh = x.reshape((r, l, heads, d))?.transpose(1, 2)?.contiguous()?;
    let y = candle_nn::rotary_emb::rope_i(&xh, &table.cos, &table.sin)?;
    Ok(y.transpose(1, 2)?.contiguous()?.reshape((r, l, c))?)
}

/// Softmax attention (no mask, scale 1/√d) of `q` `[rows, L, heads·d]` over, for each row, the
/// concatenation of the key/value blocks `[len_i, heads·d]` in `keys[row]` / `values[row]`.
/// Blocks held in another dtype than `q` (a bf16 KV cache) are converted to `q`'s first
/// (bf16 to f32: exact), so the scores, the softmax and the weighted sum run in `q`'s dtype.
pub fn attention(
    q: &Tensor,
    keys: &[Vec<Tensor>],
    values: &[Vec<Tensor>],
    heads: usize,
) -> Result<Tensor> {
    let (rows, l, c) = q.dims3()?;
    if keys.len() != rows || values.len() != rows {
        return Err(WamError::invalid("attention", "one key/value list per row"));
    }
    let d = c / heads;
    let scale = 1.0 / (d as f64).sqrt();
    let mut outs = Vec::with_capacity(rows);
    for r in 0..rows {
        let k = cat_as(&keys[r], q.dtype())?;
        let v = cat_as(&values[r], q.dtype())?;
        let lk = k.dim(0)?;
        let k = k.reshape((lk, heads, d))?.transpose(0, 1)?.contiguous()?;
        let v = v.reshape((lk, heads, d))?.transpose(0, 1)?.contiguous()?;
        let qr = q
            .get(r)?
            .reshape((l, heads, d))?
            .transpose(0, 1)?
            .contiguous()?;
        let s = (qr.matmul(&k.t()?)? * scale)?;
        let p = candle_nn::ops::softmax_last_dim(&s)?;
        let o = p
            .matmul(&v)?
            .transpose(0, 1)?
            .contiguous()?
            .reshape((l, c))?;
        outs.push(o);
    }
    Ok(Tensor::stack(&outs, 0)?)
}

/// The blocks concatenated along dimension 0, in `dtype` (blocks already in it are not
/// copied before the concatenation).
fn cat_as(blocks: &[Tensor], dtype: DType) -> Result<Tensor> {
    let blocks = blocks
        .iter()
        .map(|b| b.to_dtype(dtype))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Tensor::cat(&blocks, 0)?)
}
