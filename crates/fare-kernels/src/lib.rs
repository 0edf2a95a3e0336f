//! Vectorised CPU kernels where candle is slow: activations, norms, RoPE, gated residuals,
//! linear layers (through `gemm`, or pre-packed with our own micro-kernels) and flash-style
//! softmax attention over a segmented KV cache (plain or pre-packed segments).
//! Plain Rust on row-major `f32` slices; fare-wam wraps them for candle tensors.
//!
//! # Layout
//! - [`activation`] - `gelu_tanh_inplace`, `silu_inplace`, `exp_inplace`.
//! - [`norm`] - `layer_norm_modulate` (adaptive LN of a DiT block), `layer_norm_affine`,
//!   `rms_norm`.
//! - [`residual`] - `gated_residual_add`.
//! - [`rope`] - `rope_interleaved_inplace`.
//! - [`matmul`](mod@matmul) - `linear` (PyTorch weight layout, bias folded in), `matmul`.
//! - [`packed_linear`] - [`PackedLinear`]: a linear layer packed once at model load, run by
//!   our own AVX-512 / AVX2 / scalar micro-kernels (no per-call packing of the weight).
//! - [`packed_attention`] - [`PackedKv`] (an immutable cache segment packed once when it is
//!   written, its values in f32 or bf16: [`KvDtype`]) and [`attention_packed`] over a mix of
//!   packed and plain [`KvSegment`]s.
//! - [`isa`] - run-time instruction-set choice ([`Isa`]); `error`: [`KernelError`].
//! - internal: `simd` (one vector trait for AVX-512, AVX2+FMA and scalar), `par` (fixed
//!   work splitting), `aligned` (cache-line aligned buffers for packed operands).
//!
//! # Contracts
//! - **Shapes**: every kernel validates its arguments first and returns a [`KernelError`]
//!   naming the offending argument; on error nothing has been written. No kernel panics on
//!   bad input.
//! - **Determinism**: results are bitwise identical for any rayon thread count and across
//!   runs: work is split into tiles/chunks whose sizes depend only on the shapes, each
//!   reduction runs inside one task, and elementwise tails use the same vector code as the
//!   body. Results may differ in the last bits between instruction sets ([`Isa::active`]
//!   is fixed per process; set `FARE_KERNELS_ISA` to force one).
//! - **Accuracy** (each tested against an f64 reference on every supported instruction set):
//!   exp/silu relative `<= 1e-6`; gelu `<= 1e-6 |ref| + 1e-7 |x|` (relative `<= 1e-6` for
//!   `x >= -2`); norms `<= 1e-6 (M + 1)` with `M` the magnitude of the output's terms; RoPE `<= 2.5e-7` of the pair norm; gated
//!   residual one rounding; linear/matmul/[`PackedLinear`] `<= 1e-5` of `sum |a||b|`;
//!   attention `<= 1e-5 max|v|`. Module docs give details and special-value behaviour.
//!   [`PackedLinear`] and [`attention_packed`] are moreover independent of the tiling: a row
//!   (a query) gives the same bits alone or in a batch, and packed or plain keys give the
//!   same bits. [`PackedLinear`] differs in the last bits from `linear`. Operands stored in
//!   bf16 ([`PackedLinear::new_bf16`], [`PackedKv`] in [`KvDtype::Bf16`]) give the bits of
//!   their f32 form holding the rounded values.
//! - **Threads**: kernels run on the current rayon pool (use `ThreadPool::install` to pick
//!   one); small inputs stay on the calling thread (`PackedLinear` below 4 MFLOP,
//!   `attention_packed` below 8 MFLOP). `gemm` is always called single-threaded inside our
//!   own tiles.
//! - **Speed**: `gemm` is built with its `x86-v4` feature (AVX-512 micro-kernels, chosen at
//!   run time). `cargo run --release -p fare-kernels --example bench` measures every kernel on
//!   the small preset's shapes (`-- --only packed` compares [`PackedLinear`] with `linear` and
//!   [`attention_packed`] over pre-packed segments with the same call on plain blocks);
//!   `bench/torch_bench.py` gives PyTorch's numbers for the same.

// Every unsafe block says why it is sound, on the line before it (`// SAFETY: ...`).
#![deny(clippy::undocumented_unsafe_blocks)]

pub mod activation;
mod aligned;
mod error;
pub mod isa;
pub mod matmul;
pub mod norm;
pub mod packed_attention;
pub mod packed_linear;
mod par;
pub mod residual;
pub mod rope;
mod simd;
#[cfg(test)]
mod testutil;

pub use activation::{exp_inplace, gelu_tanh_inplace, silu_inplace};
pub use error::KernelError;
pub use isa::Isa;
pub use matmul::{linear, matmul, Tile};
pub use norm::{layer_norm_affine, layer_norm_modulate, rms_norm};
pub use packed_attention::{
    attention_packed, KvBlock, KvDtype, KvSegment, PackedAttentionJob, PackedKv,
};
pub use packed_linear::PackedLinear;
pub use residual::gated_residual_add;
pub use rope::rope_interleaved_inplace;
