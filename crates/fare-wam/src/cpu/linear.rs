//! Linear layers and norms over pooled buffers, and the primitives the shared prologue and
//! head ([`crate::prologue`]) use on the kernels backend.

use candle_core::Tensor;

use super::pool::Buf;
use super::{kernel, profile, Host};
use crate::error::{Result, WamError};
use crate::model::Linear;
use crate::prologue::PassOps;

/// `x [rows, in] · Wᵀ + b` into a new buffer, with the layer's packed weights.
pub(super) fn linear(x: &[f32], rows: usize, l: &Linear) -> Result<Buf> {
    let p = l.packed().ok_or_else(|| {
        WamError::invalid(
            "linear",
            "this layer holds candle tensors (Backend::Candle); the CPU kernels need a model \
             loaded with Backend::Kernels",
        )
    })?;
    let (out_dim, in_dim) = (l.out_dim(), l.in_dim());
    let mut out = Buf::take(rows * out_dim);
    profile::flops(profile::Flops::Linear, 2 * (rows * in_dim * out_dim) as u64);
    profile::time(profile::Kind::Linear, || p.forward(x, rows, &mut out)).map_err(kernel)?;
    Ok(out)
}

pub(super) fn rms_norm_inplace(
    x: &mut Buf,
    rows: usize,
    width: usize,
    w: &Tensor,
    eps: f32,
) -> Result<()> {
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
pub(super) fn modulation_tables(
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

/// The kernels backend's primitives for the shared prologue and head.
pub(super) struct KernelOps {
    pub(super) eps: f32,
}

impl PassOps for KernelOps {
    type Act = Buf;

    fn host(&self, v: Vec<f32>, _rows: usize, _cols: usize) -> Result<Buf> {
        Ok(Buf::from_vec(v))
    }

    fn embed(&self, l: &Linear, tokens: &Tensor) -> Result<Buf> {
        let tokens = tokens.contiguous()?;
        let x = Host::new(&tokens)?;
        linear(x.slice(), x.slice().len() / l.in_dim().max(1), l)
    }

    fn linear(&self, l: &Linear, x: &Buf) -> Result<Buf> {
        linear(x, x.len() / l.in_dim().max(1), l)
    }

    fn silu(&self, x: &Buf) -> Result<Buf> {
        let mut y = Buf::repeat(x, 1);
        fare_kernels::silu_inplace(&mut y);
        Ok(y)
    }

    fn head_modulate(
        &self,
        x: &Buf,
        temb: &Buf,
        base: &Tensor,
        token_timestep: &[u32],
    ) -> Result<Buf> {
        let base = Host::new(base)?;
        let base = base.slice();
        let c = base.len() / 2;
        let groups = temb.len() / c.max(1);
        let seq = token_timestep.len();
        let n = x.len() / c.max(1);
        let row_group: Vec<u32> = (0..n).map(|i| token_timestep[i % seq]).collect();
        // [shift, scale] = out_modulation[2, C] + temb[g]
        let mut tables = [vec![0f32; groups * c], vec![0f32; groups * c]];
        for (p, table) in tables.iter_mut().enumerate() {
            for g in 0..groups {
                for j in 0..c {
                    table[g * c + j] = base[p * c + j] + temb[g * c + j];
                }
            }
        }
        let mut h = Buf::take(n * c);
        fare_kernels::layer_norm_modulate(
            x, n, c, self.eps, &tables[0], &tables[1], &row_group, &mut h,
        )
        .map_err(kernel)?;
        Ok(h)
    }
}
