//! The forward pass on the CPU, over f32 buffers with the vectorised kernels of fare-kernels.
//!
//! Same computation as [`Transformer::run_pass_generic`] (candle ops, any device), organised for
//! speed: activations live in plain buffers, LayerNorm-modulate and the gated residuals read
//! the per-timestep modulation tables through a per-token group index (no per-token gather),
//! RoPE and GELU run in place, and attention reads the cache's segments where they are
//! (no concatenation, no copy). The linear layers use weights packed once at load
//! ([`fare_kernels::PackedLinear`]); each pass packs its own K/V once per layer and batch row
//! ([`fare_kernels::PackedKv`], in bf16 for a bf16 model) and uses them both for its own
//! attention and, on a write, as the new cache segment, so cached keys are never re-packed.
//! Candle tensors are only touched at the edges (embedding input, outputs, segments written by
//! the generic path, which are read in place, or widened to f32 first when bf16).
//!
//! This is the [`Backend::Kernels`](crate::Backend::Kernels) backend: a model loaded for it
//! holds its linear layers only in packed form (the text projections, which run once per
//! session through candle's ops, stay tensors) and prepares its text K/V only packed. The
//! prologue and head are shared with the candle backend ([`crate::prologue`]).
//!
//! # Layout
//! - `mod.rs`: host views of candle tensors; [`profile`]: opt-in time and FLOP accounting.
//! - `pool`: the per-thread activation buffer pool.
//! - `linear`: linear layers, norms, modulation tables, the prologue/head primitives.
//! - `attention`: the attention kernel call and the cache's segments as it reads them.
//! - `block`: one block per batch row, or per token half for single-row passes.
//! - `pass`: the pass driver.

pub mod profile;

mod attention;
mod block;
mod linear;
mod pass;
mod pool;

use candle_core::{Storage, Tensor};

use crate::error::{Result, WamError};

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

fn kernel(e: fare_kernels::KernelError) -> WamError {
    WamError::invalid("kernel", e.to_string())
}
