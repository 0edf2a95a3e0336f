//! Building blocks of the Wan2.2 VAE, read side by side with diffusers'
//! `autoencoder_kl_wan.py`. Activations are kept **time-major**, `[B, T, C, H, W]`, so that a
//! run of frames is a contiguous batch of images for `conv2d` and no permutes are needed
//! between layers; the public API converts to and from the reference `[B, C, T, H, W]`.
//!
//! Streaming: every causal temporal convolution owns one [`Slot`] of the stream state
//! (the reference's `feat_cache[idx]`), assigned at construction in call order.

use std::sync::atomic::{AtomicU8, Ordering};

use candle_core::{DType, Tensor, D};

use super::direct::DirectConv;
use crate::error::Result;
use crate::weights::Scope;

/// Which kernel computes the VAE's spatial convolutions on the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvImpl {
    /// The direct kernel of [`super::direct`] (default on CPU).
    Direct,
    /// candle's `conv2d`, one call per temporal tap, summed (always used on other devices).
    Conv2dTaps,
}

static CONV_IMPL: AtomicU8 = AtomicU8::new(0);

/// Selects the CPU convolution kernel process-wide (for benchmarks and cross-checks; both give
/// the same results up to float rounding).
pub fn set_conv_impl(imp: ConvImpl) {
    CONV_IMPL.store(imp as u8, Ordering::Relaxed);
}

/// The CPU convolution kernel in use.
pub fn conv_impl() -> ConvImpl {
    if CONV_IMPL.load(Ordering::Relaxed) == ConvImpl::Conv2dTaps as u8 {
        ConvImpl::Conv2dTaps
    } else {
        ConvImpl::Direct
    }
}

fn use_direct(x: &Tensor, k: usize) -> bool {
    k > 1 && x.device().is_cpu() && conv_impl() == ConvImpl::Direct
}

fn to_vec(x: &Tensor) -> Result<Vec<f32>> {
    Ok(x.flatten_all()?.to_vec1::<f32>()?)
}

/// A convolution as the direct CPU kernel takes it: the geometry, and the weight and bias
/// flattened.
#[derive(Debug)]
struct Direct {
    geometry: DirectConv,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Direct {
    fn new(geometry: DirectConv, weight: &Tensor, bias: &Tensor) -> Result<Self> {
        Ok(Self {
            geometry,
            weight: to_vec(weight)?,
            bias: to_vec(bias)?,
        })
    }

    /// Whether `x` goes through this kernel rather than candle's `conv2d` (see [`use_direct`]).
    fn applies(&self, x: &Tensor) -> bool {
        use_direct(x, self.geometry.k)
    }

    /// [`DirectConv::run`] on `x`, `b` × `t_in` frames `[I, H, W]`, for the output frames
    /// `windows`: `[b, windows.len(), O, H', W']`.
    fn run(
        &self,
        x: &Tensor,
        b: usize,
        t_in: usize,
        windows: &[Vec<Option<usize>>],
    ) -> Result<Tensor> {
        let (h, w) = (x.dim(D::Minus2)?, x.dim(D::Minus1)?);
        let out = self.geometry.run(
            &to_vec(x)?,
            b,
            t_in,
            h,
            w,
            windows,
            &self.weight,
            &self.bias,
        );
        let (ho, wo) = self.geometry.out_size(h, w);
        let shape = (b, windows.len(), self.geometry.co, ho, wo);
        Ok(Tensor::from_vec(out, shape, x.device())?)
    }
}

/// Frames of history the causal convolutions keep (the reference's `CACHE_T`).
pub const CACHE_T: usize = 2;
/// `F.normalize`'s epsilon (the RMS norm divides by `max(||x||, eps)`).
const NORMALIZE_EPS: f64 = 1e-12;

/// One entry of the streaming feature cache.
#[derive(Clone, Debug, Default)]
pub enum Slot {
    /// Nothing seen yet (the reference's `None`).
    #[default]
    Empty,
    /// The decoder's temporal upsampler after its first frame (the reference's `"Rep"`).
    Rep,
    /// The last frames seen by this layer, `[B, T<=2, C, H, W]`.
    Frames(Tensor),
}

/// Allocates slot indices in call order (the reference's `feat_idx`).
#[derive(Debug, Default)]
pub struct SlotCounter(usize);

impl SlotCounter {
    fn next(&mut self) -> usize {
        self.0 += 1;
        self.0 - 1
    }
    /// Number of slots allocated so far.
    pub fn count(&self) -> usize {
        self.0
    }
}

/// Frames `[start, start+len)` along the time axis.
fn frames(x: &Tensor, start: usize, len: usize) -> Result<Tensor> {
    Ok(x.narrow(1, start, len)?)
}

/// `[B, T, C, H, W]` -> `[B*T, C, H, W]` (copying when not contiguous).
fn as_images(x: &Tensor) -> Result<(Tensor, usize, usize)> {
    let (b, t, c, h, w) = x.dims5()?;
    Ok((x.contiguous()?.reshape((b * t, c, h, w))?, b, t))
}

/// The reference's cache rule: keep the last `CACHE_T` frames of the layer input; when the
/// input is shorter, prepend the last cached frame of the previous call.
fn next_cache(x: &Tensor, old: &Slot) -> Result<Tensor> {
    let t = x.dim(1)?;
    let keep = t.min(CACHE_T);
    let mut cache = frames(x, t - keep, keep)?;
    if keep < CACHE_T {
        if let Slot::Frames(prev) = old {
            let pt = prev.dim(1)?;
            cache = Tensor::cat(&[&frames(prev, pt - 1, 1)?, &cache], 1)?;
        }
    }
    Ok(cache)
}

/// A causal 3-D convolution (`WanCausalConv3d`), computed as a sum of 2-D convolutions over
/// its temporal taps. Zero padding frames are never materialised: a tap that would only see
/// padding is skipped for those output frames.
#[derive(Debug)]
pub struct CausalConv3d {
    /// Per temporal tap `k`, the 2-D kernel `weight[:, :, k]`, `[O, I, kh, kw]`.
    taps: Vec<Tensor>,
    bias: Tensor,
    /// Causal zero frames in front (`2 * padding_t`).
    time_pad: usize,
    spatial_pad: usize,
    stride_t: usize,
    out_channels: usize,
    /// The weight `[O, I, kt, k, k]` and bias for the direct CPU kernel.
    direct: Direct,
}

impl CausalConv3d {
    /// Loads `weight` `[O, I, kt, k, k]` and `bias` `[O]`.
    pub fn new(
        vb: &Scope,
        in_c: usize,
        out_c: usize,
        kernel: (usize, usize),
        padding: (usize, usize),
        stride_t: usize,
    ) -> Result<Self> {
        let (kt, ks) = kernel;
        let weight = vb.get("weight", &[out_c, in_c, kt, ks, ks])?;
        let bias = vb.get("bias", &[out_c])?;
        let taps = (0..kt)
            .map(|k| Ok(weight.narrow(2, k, 1)?.squeeze(2)?.contiguous()?))
            .collect::<Result<Vec<_>>>()?;
        let geometry = DirectConv {
            ci: in_c,
            co: out_c,
            kt,
            k: ks,
            stride: 1,
            pad_top: padding.1,
            pad_left: padding.1,
            pad_bottom: padding.1,
            pad_right: padding.1,
        };
        Ok(Self {
            taps,
            direct: Direct::new(geometry, &weight, &bias)?,
            bias: bias.reshape((1, out_c, 1, 1))?,
            time_pad: 2 * padding.0,
            spatial_pad: padding.1,
            stride_t,
            out_channels: out_c,
        })
    }

    /// Applies the convolution to `x` `[B, T, I, H, W]`, with `cache` frames (if any) logically
    /// prepended, as the reference's `forward(x, cache_x)`.
    pub fn forward(&self, x: &Tensor, cache: Option<&Tensor>) -> Result<Tensor> {
        let mut pad = self.time_pad;
        let x = match cache {
            Some(c) if self.time_pad > 0 => {
                pad -= c.dim(1)?.min(pad);
                Tensor::cat(&[c, x], 1)?
            }
            _ => x.clone(),
        };
        let (b, t_in, _, _, _) = x.dims5()?;
        let kt = self.taps.len();
        let t_total = t_in + pad;
        if t_total < kt {
            return Err(candle_core::Error::Msg(format!(
                "causal conv needs {kt} frames, got {t_total}"
            ))
            .into());
        }
        let t_out = (t_total - kt) / self.stride_t + 1;
        if self.direct.applies(&x) {
            let windows: Vec<Vec<Option<usize>>> = (0..t_out)
                .map(|j| {
                    (0..kt)
                        .map(|k| (j * self.stride_t + k).checked_sub(pad))
                        .collect()
                })
                .collect();
            return self.direct.run(&x, b, t_in, &windows);
        }
        let mut acc: Option<Tensor> = None;
        for (k, tap) in self.taps.iter().enumerate() {
            // Output j reads padded frame j*s + k, i.e. real frame j*s + k - pad.
            let first = (0..t_out).find(|j| j * self.stride_t + k >= pad);
            let Some(j0) = first else { continue };
            let n = t_out - j0;
            let src0 = j0 * self.stride_t + k - pad;
            let sel = if self.stride_t == 1 {
                frames(&x, src0, n)?
            } else {
                let idx: Vec<u32> = (0..n).map(|j| (src0 + j * self.stride_t) as u32).collect();
                let idx = Tensor::new(idx.as_slice(), x.device())?;
                x.index_select(&idx, 1)?
            };
            let (imgs, _, _) = as_images(&sel)?;
            let y = imgs.conv2d(tap, self.spatial_pad, 1, 1, 1)?;
            let (_, o, h, w) = y.dims4()?;
            let y = y.reshape((b, n, o, h, w))?;
            acc = Some(match acc {
                None if j0 == 0 => y,
                None => {
                    let zeros = Tensor::zeros((b, j0, o, h, w), DType::F32, x.device())?;
                    Tensor::cat(&[&zeros, &y], 1)?
                }
                Some(a) if j0 == 0 => (a + y)?,
                Some(a) => {
                    let head = frames(&a, 0, j0)?;
                    let tail = (frames(&a, j0, n)? + y)?;
                    Tensor::cat(&[&head, &tail], 1)?
                }
            });
        }
        let acc = acc.expect("the last tap always sees a real frame");
        let (_, t, o, h, w) = acc.dims5()?;
        debug_assert_eq!(o, self.out_channels);
        let out = acc
            .reshape((b * t, o, h, w))?
            .broadcast_add(&self.bias)?
            .reshape((b, t, o, h, w))?;
        Ok(out)
    }
}

/// A plain 2-D convolution with bias applied to every frame, with possibly asymmetric zero
/// padding `(top, left, bottom, right)`.
#[derive(Debug)]
pub struct FrameConv2d {
    weight: Tensor,
    bias: Tensor,
    padding: (usize, usize, usize, usize),
    stride: usize,
    direct: Direct,
}

impl FrameConv2d {
    /// Loads `weight` `[O, I, k, k]` and `bias` `[O]`.
    pub fn new(
        vb: &Scope,
        in_c: usize,
        out_c: usize,
        k: usize,
        padding: (usize, usize, usize, usize),
        stride: usize,
    ) -> Result<Self> {
        let weight = vb.get("weight", &[out_c, in_c, k, k])?;
        let bias = vb.get("bias", &[out_c])?;
        let geometry = DirectConv {
            ci: in_c,
            co: out_c,
            kt: 1,
            k,
            stride,
            pad_top: padding.0,
            pad_left: padding.1,
            pad_bottom: padding.2,
            pad_right: padding.3,
        };
        Ok(Self {
            direct: Direct::new(geometry, &weight, &bias)?,
            weight,
            bias: bias.reshape((1, out_c, 1, 1))?,
            padding,
            stride,
        })
    }

    /// Applies to images `[N, I, H, W]`.
    pub fn forward_images(&self, x: &Tensor) -> Result<Tensor> {
        let (n, _, _, _) = x.dims4()?;
        if self.direct.applies(x) {
            // The images as one batch of frames, each output frame reading its own image.
            let windows: Vec<Vec<Option<usize>>> = (0..n).map(|i| vec![Some(i)]).collect();
            return Ok(self.direct.run(x, 1, n, &windows)?.squeeze(0)?);
        }
        let (t, l, b, r) = self.padding;
        let (x, pad) = if t == l && l == b && b == r {
            (x.clone(), t)
        } else {
            (
                x.pad_with_zeros(2, t, b)?.pad_with_zeros(D::Minus1, l, r)?,
                0,
            )
        };
        Ok(x.conv2d(&self.weight, pad, self.stride, 1, 1)?
            .broadcast_add(&self.bias)?)
    }
}

/// `WanRMS_norm`: L2-normalise over channels, times `sqrt(C) * gamma` (no bias in the VAE).
#[derive(Debug)]
pub struct RmsNorm {
    /// `gamma * sqrt(C)`, broadcastable over the channel axis.
    scale: Tensor,
    channel_dim: usize,
}

impl RmsNorm {
    /// `images == false`: gamma `[C, 1, 1, 1]`, applied to `[B, T, C, H, W]`;
    /// `images == true`: gamma `[C, 1, 1]`, applied to `[N, C, H*W]`.
    pub fn new(vb: &Scope, dim: usize, images: bool) -> Result<Self> {
        let shape: Vec<usize> = if images {
            vec![dim, 1, 1]
        } else {
            vec![dim, 1, 1, 1]
        };
        let gamma = vb.get("gamma", &shape)?;
        let scale = (gamma.flatten_all()? * (dim as f64).sqrt())?;
        let (scale, channel_dim) = if images {
            (scale.reshape((1, dim, 1))?, 1)
        } else {
            (scale.reshape((1, 1, dim, 1, 1))?, 2)
        };
        Ok(Self { scale, channel_dim })
    }

    /// Normalises over the channel axis.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let norm = x
            .sqr()?
            .sum_keepdim(self.channel_dim)?
            .sqrt()?
            .maximum(NORMALIZE_EPS)?;
        Ok(x.broadcast_div(&norm)?.broadcast_mul(&self.scale)?)
    }
}

/// Runs a cached causal conv: the reference's `cache_x = ...; x = conv(x, feat_cache[idx]);
/// feat_cache[idx] = cache_x` pattern.
fn cached_conv(conv: &CausalConv3d, slot: &mut Slot, x: &Tensor) -> Result<Tensor> {
    let new_cache = next_cache(x, slot)?;
    let out = match slot {
        Slot::Frames(c) => conv.forward(x, Some(c))?,
        _ => conv.forward(x, None)?,
    };
    *slot = Slot::Frames(new_cache);
    Ok(out)
}

/// A causal conv owning one stream slot.
#[derive(Debug)]
pub struct StreamConv {
    conv: CausalConv3d,
    slot: usize,
}

impl StreamConv {
    /// A 3x3x3 causal conv with padding 1 (the VAE's standard conv).
    pub fn k3(vb: &Scope, in_c: usize, out_c: usize, slots: &mut SlotCounter) -> Result<Self> {
        Ok(Self {
            conv: CausalConv3d::new(vb, in_c, out_c, (3, 3), (1, 1), 1)?,
            slot: slots.next(),
        })
    }

    /// Applies with the stream's cache.
    pub fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        cached_conv(&self.conv, &mut state[self.slot], x)
    }
}

/// `WanResidualBlock`: RMS norm, SiLU, causal conv, twice, plus a 1x1x1 shortcut.
#[derive(Debug)]
pub struct ResidualBlock {
    norm1: RmsNorm,
    conv1: StreamConv,
    norm2: RmsNorm,
    conv2: StreamConv,
    shortcut: Option<CausalConv3d>,
}

impl ResidualBlock {
    /// Loads `norm1`, `conv1`, `norm2`, `conv2` and, when `in_c != out_c`, `conv_shortcut`.
    pub fn new(vb: &Scope, in_c: usize, out_c: usize, slots: &mut SlotCounter) -> Result<Self> {
        let norm1 = RmsNorm::new(&vb.pp("norm1"), in_c, false)?;
        let conv1 = StreamConv::k3(&vb.pp("conv1"), in_c, out_c, slots)?;
        let norm2 = RmsNorm::new(&vb.pp("norm2"), out_c, false)?;
        let conv2 = StreamConv::k3(&vb.pp("conv2"), out_c, out_c, slots)?;
        let shortcut = if in_c != out_c {
            Some(CausalConv3d::new(
                &vb.pp("conv_shortcut"),
                in_c,
                out_c,
                (1, 1),
                (0, 0),
                1,
            )?)
        } else {
            None
        };
        Ok(Self {
            norm1,
            conv1,
            norm2,
            conv2,
            shortcut,
        })
    }

    /// `[B, T, I, H, W] -> [B, T, O, H, W]`.
    pub fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        let h = match &self.shortcut {
            Some(s) => s.forward(x, None)?,
            None => x.clone(),
        };
        let y = self.norm1.forward(x)?.silu()?;
        let y = self.conv1.forward(&y, state)?;
        let y = self.norm2.forward(&y)?.silu()?;
        let y = self.conv2.forward(&y, state)?;
        Ok((y + h)?)
    }
}

/// `WanAttentionBlock`: single-head self-attention over the pixels of each frame.
#[derive(Debug)]
pub struct AttentionBlock {
    norm: RmsNorm,
    qkv_w: Tensor,
    qkv_b: Tensor,
    proj_w: Tensor,
    proj_b: Tensor,
    dim: usize,
}

impl AttentionBlock {
    /// Loads `norm.gamma`, `to_qkv` (1x1 conv to 3C) and `proj` (1x1 conv).
    pub fn new(vb: &Scope, dim: usize) -> Result<Self> {
        let qkv = vb.pp("to_qkv");
        let proj = vb.pp("proj");
        Ok(Self {
            norm: RmsNorm::new(&vb.pp("norm"), dim, true)?,
            qkv_w: qkv
                .get("weight", &[3 * dim, dim, 1, 1])?
                .reshape((1, 3 * dim, dim))?,
            qkv_b: qkv.get("bias", &[3 * dim])?.reshape((1, 3 * dim, 1))?,
            proj_w: proj
                .get("weight", &[dim, dim, 1, 1])?
                .reshape((1, dim, dim))?,
            proj_b: proj.get("bias", &[dim])?.reshape((1, dim, 1))?,
            dim,
        })
    }

    /// `[B, T, C, H, W]`, attention within each frame.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let n = b * t;
        let c3 = 3 * self.dim;
        let xs = x.contiguous()?.reshape((n, c, h * w))?;
        let y = self.norm.forward(&xs)?;
        let qkv = self
            .qkv_w
            .broadcast_as((n, c3, c))?
            .matmul(&y)?
            .broadcast_add(&self.qkv_b)?; // [N, 3C, HW]
        let q = qkv.narrow(1, 0, c)?.transpose(1, 2)?.contiguous()?; // [N, HW, C]
        let k = qkv.narrow(1, c, c)?.contiguous()?; // [N, C, HW]
        let v = qkv.narrow(1, 2 * c, c)?.transpose(1, 2)?.contiguous()?; // [N, HW, C]
        let scores = (q.matmul(&k)? * (1.0 / (c as f64).sqrt()))?;
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let o = probs.matmul(&v)?.transpose(1, 2)?.contiguous()?; // [N, C, HW]
        let o = self
            .proj_w
            .broadcast_as((n, c, c))?
            .matmul(&o)?
            .broadcast_add(&self.proj_b)?;
        Ok((o.reshape((b, t, c, h, w))? + x)?)
    }
}

/// `WanMidBlock` with one attention layer: resnet, attention, resnet.
#[derive(Debug)]
pub struct MidBlock {
    res0: ResidualBlock,
    attn: AttentionBlock,
    res1: ResidualBlock,
}

impl MidBlock {
    /// Loads `resnets.0`, `attentions.0`, `resnets.1`.
    pub fn new(vb: &Scope, dim: usize, slots: &mut SlotCounter) -> Result<Self> {
        let res0 = ResidualBlock::new(&vb.pp("resnets.0"), dim, dim, slots)?;
        let attn = AttentionBlock::new(&vb.pp("attentions.0"), dim)?;
        let res1 = ResidualBlock::new(&vb.pp("resnets.1"), dim, dim, slots)?;
        Ok(Self { res0, attn, res1 })
    }

    /// Applies the three layers.
    pub fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        let x = self.res0.forward(x, state)?;
        let x = self.attn.forward(&x)?;
        self.res1.forward(&x, state)
    }
}

/// The encoder's spatial (and optionally temporal) downsampler (`WanResample` down modes).
#[derive(Debug)]
pub struct Downsample {
    conv: FrameConv2d,
    time: Option<(CausalConv3d, usize)>,
}

impl Downsample {
    /// `resample.1` (3x3 stride 2 after a right/bottom zero pad) and, in 3-D mode, `time_conv`
    /// (3x1x1, stride 2 in time, no padding).
    pub fn new(vb: &Scope, dim: usize, temporal: bool, slots: &mut SlotCounter) -> Result<Self> {
        let conv = FrameConv2d::new(&vb.pp("resample.1"), dim, dim, 3, (0, 0, 1, 1), 2)?;
        let time = if temporal {
            let tc = CausalConv3d::new(&vb.pp("time_conv"), dim, dim, (3, 1), (0, 0), 2)?;
            Some((tc, slots.next()))
        } else {
            None
        };
        Ok(Self { conv, time })
    }

    /// `[B, T, C, H, W] -> [B, T', C, H/2, W/2]`.
    pub fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        let (imgs, b, t) = as_images(x)?;
        let padded = imgs
            .pad_with_zeros(D::Minus1, 0, 1)?
            .pad_with_zeros(2, 0, 1)?;
        let y = self.conv.forward_images(&padded)?;
        let (_, c, h, w) = y.dims4()?;
        let y = y.reshape((b, t, c, h, w))?;
        let Some((tc, slot)) = &self.time else {
            return Ok(y);
        };
        let slot = &mut state[*slot];
        match slot {
            Slot::Frames(prev) => {
                let pt = prev.dim(1)?;
                let last = frames(prev, pt - 1, 1)?;
                let new_cache = frames(&y, t - 1, 1)?;
                let out = tc.forward(&Tensor::cat(&[&last, &y], 1)?, None)?;
                *slot = Slot::Frames(new_cache);
                Ok(out)
            }
            _ => {
                // First call of a stream: remember the frames, no temporal reduction.
                *slot = Slot::Frames(y.clone());
                Ok(y)
            }
        }
    }
}

/// The decoder's upsampler (`WanResample` up modes): optional temporal doubling by a causal
/// conv to 2C channels, then nearest-exact 2x and a 3x3 conv.
#[derive(Debug)]
pub struct Upsample {
    conv: FrameConv2d,
    time: Option<(CausalConv3d, usize)>,
}

impl Upsample {
    /// `resample.1` (3x3, `dim -> out_dim`) and, in 3-D mode, `time_conv` (`dim -> 2*dim`, 3x1x1).
    pub fn new(
        vb: &Scope,
        dim: usize,
        out_dim: usize,
        temporal: bool,
        slots: &mut SlotCounter,
    ) -> Result<Self> {
        let conv = FrameConv2d::new(&vb.pp("resample.1"), dim, out_dim, 3, (1, 1, 1, 1), 1)?;
        let time = if temporal {
            let tc = CausalConv3d::new(&vb.pp("time_conv"), dim, 2 * dim, (3, 1), (1, 0), 1)?;
            Some((tc, slots.next()))
        } else {
            None
        };
        Ok(Self { conv, time })
    }

    /// `[B, T, C, H, W] -> [B, T', O, 2H, 2W]`.
    pub fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        let mut x = x.clone();
        if let Some((tc, slot)) = &self.time {
            let slot = &mut state[*slot];
            match slot {
                Slot::Empty => *slot = Slot::Rep,
                _ => {
                    let (b, t, c, h, w) = x.dims5()?;
                    let keep = t.min(CACHE_T);
                    let mut cache = frames(&x, t - keep, keep)?;
                    if keep < CACHE_T {
                        let pre = match &*slot {
                            Slot::Frames(prev) => frames(prev, prev.dim(1)? - 1, 1)?,
                            _ => Tensor::zeros((b, 1, c, h, w), DType::F32, x.device())?,
                        };
                        cache = Tensor::cat(&[&pre, &cache], 1)?;
                    }
                    let y = match &*slot {
                        Slot::Frames(prev) => tc.forward(&x, Some(prev))?,
                        _ => tc.forward(&x, None)?,
                    };
                    *slot = Slot::Frames(cache);
                    // Channels [i*C, (i+1)*C) of time t become frame 2t + i.
                    x = y
                        .reshape((b, t, 2, c, h, w))?
                        .reshape((b, 2 * t, c, h, w))?;
                }
            }
        }
        let (imgs, b, t) = as_images(&x)?;
        let (_, _, h, w) = imgs.dims4()?;
        let up = imgs.upsample_nearest2d(2 * h, 2 * w)?;
        let y = self.conv.forward_images(&up)?;
        let (_, c, h2, w2) = y.dims4()?;
        Ok(y.reshape((b, t, c, h2, w2))?)
    }
}

/// `AvgDown3D`: the residual shortcut of a down block (space/time to channels, then group mean).
#[derive(Debug, Clone, Copy)]
pub struct AvgDown {
    out_c: usize,
    ft: usize,
    fs: usize,
}

impl AvgDown {
    /// Checks the reference's divisibility condition.
    pub fn new(in_c: usize, out_c: usize, ft: usize, fs: usize) -> Result<Self> {
        if (in_c * ft * fs * fs) % out_c != 0 {
            return Err(candle_core::Error::Msg(format!(
                "AvgDown3D: {in_c}*{ft}*{fs}^2 not divisible by {out_c}"
            ))
            .into());
        }
        Ok(Self { out_c, ft, fs })
    }

    /// `[B, T, C, H, W] -> [B, ceil(T/ft), O, H/fs, W/fs]`; missing frames are zero-padded in front.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let (ft, fs) = (self.ft, self.fs);
        let pad_t = (ft - t % ft) % ft;
        let x = if pad_t > 0 {
            x.pad_with_zeros(1, pad_t, 0)?
        } else {
            x.clone()
        };
        let t2 = (t + pad_t) / ft;
        let (h2, w2) = (h / fs, w / fs);
        let factor = ft * fs * fs;
        // [B, T', ft, C, H', fs, W', fs] -> [B, T', C, ft, fs, fs, H', W']
        let y = x
            .reshape(vec![b, t2, ft, c, h2, fs, w2, fs])?
            .permute(vec![0, 1, 3, 2, 5, 7, 4, 6])?
            .contiguous()?
            .reshape(vec![b, t2, self.out_c, c * factor / self.out_c, h2, w2])?
            .mean(3)?;
        Ok(y)
    }
}

/// `DupUp3D`: the residual shortcut of an up block (channels to space/time by repetition).
#[derive(Debug, Clone, Copy)]
pub struct DupUp {
    out_c: usize,
    ft: usize,
    fs: usize,
    repeats: usize,
}

impl DupUp {
    /// Checks the reference's divisibility condition.
    pub fn new(in_c: usize, out_c: usize, ft: usize, fs: usize) -> Result<Self> {
        let factor = ft * fs * fs;
        if (out_c * factor) % in_c != 0 {
            return Err(candle_core::Error::Msg(format!(
                "DupUp3D: {out_c}*{factor} not divisible by {in_c}"
            ))
            .into());
        }
        Ok(Self {
            out_c,
            ft,
            fs,
            repeats: out_c * factor / in_c,
        })
    }

    /// `[B, T, C, H, W] -> [B, T*ft, O, H*fs, W*fs]`; on the first chunk of a stream the first
    /// `ft - 1` frames are dropped, as the reference does.
    pub fn forward(&self, x: &Tensor, first_chunk: bool) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let (ft, fs) = (self.ft, self.fs);
        let y = x
            .unsqueeze(3)?
            .broadcast_as(vec![b, t, c, self.repeats, h, w])?
            .contiguous()?
            .reshape(vec![b, t, self.out_c, ft, fs, fs, h, w])?
            .permute(vec![0, 1, 3, 2, 6, 4, 7, 5])?
            .contiguous()?
            .reshape((b, t * ft, self.out_c, h * fs, w * fs))?;
        if first_chunk && ft > 1 {
            Ok(y.narrow(1, ft - 1, t * ft - (ft - 1))?)
        } else {
            Ok(y)
        }
    }
}
