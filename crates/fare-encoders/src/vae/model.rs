//! The Wan2.2 VAE: streaming causal encoder (mean only, normalised) and decoder.

use candle_core::{Device, Tensor};

use super::config::VaeConfig;
use super::layers::{
    AvgDown, CausalConv3d, Downsample, DupUp, MidBlock, ResidualBlock, RmsNorm, Slot, SlotCounter,
    StreamConv, Upsample,
};
use crate::error::{EncoderError, Result};
use crate::weights::{Scope, TensorStore};

/// A block's `n` residual blocks `resnets.{j}`, the first from `in_c` to `out_c` channels,
/// the others at `out_c`.
fn residual_blocks(
    vb: &Scope,
    n: usize,
    in_c: usize,
    out_c: usize,
    slots: &mut SlotCounter,
) -> Result<Vec<ResidualBlock>> {
    (0..n)
        .map(|j| {
            let c = if j == 0 { in_c } else { out_c };
            ResidualBlock::new(&vb.pp(format!("resnets.{j}")), c, out_c, slots)
        })
        .collect()
}

/// `WanResidualDownBlock`: residual blocks, optional downsampler, plus the average-down shortcut.
#[derive(Debug)]
struct DownBlock {
    resnets: Vec<ResidualBlock>,
    down: Option<Downsample>,
    shortcut: AvgDown,
}

impl DownBlock {
    fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        let mut y = x.clone();
        for r in &self.resnets {
            y = r.forward(&y, state)?;
        }
        if let Some(d) = &self.down {
            y = d.forward(&y, state)?;
        }
        Ok((y + self.shortcut.forward(x)?)?)
    }
}

/// `WanResidualUpBlock`: residual blocks, optional upsampler, plus the duplicate-up shortcut.
#[derive(Debug)]
struct UpBlock {
    resnets: Vec<ResidualBlock>,
    up: Option<Upsample>,
    shortcut: Option<DupUp>,
}

impl UpBlock {
    fn forward(&self, x: &Tensor, state: &mut [Slot], first_chunk: bool) -> Result<Tensor> {
        let mut y = x.clone();
        for r in &self.resnets {
            y = r.forward(&y, state)?;
        }
        if let Some(u) = &self.up {
            y = u.forward(&y, state)?;
        }
        if let Some(s) = &self.shortcut {
            y = (y + s.forward(x, first_chunk)?)?;
        }
        Ok(y)
    }
}

/// `WanEncoder3d` (residual variant) followed by `quant_conv`.
#[derive(Debug)]
pub struct WanEncoder {
    conv_in: StreamConv,
    down: Vec<DownBlock>,
    mid: MidBlock,
    norm_out: RmsNorm,
    conv_out: StreamConv,
    quant_conv: CausalConv3d,
    slots: usize,
}

impl WanEncoder {
    /// Loads `encoder.*` and `quant_conv.*`.
    pub fn new(cfg: &VaeConfig, vb: &Scope) -> Result<Self> {
        let enc = vb.pp("encoder");
        let mut slots = SlotCounter::default();
        let mut dims = vec![cfg.base_dim];
        dims.extend(cfg.dim_mult.iter().map(|m| cfg.base_dim * m));
        let conv_in = StreamConv::k3(&enc.pp("conv_in"), cfg.in_channels, dims[0], &mut slots)?;
        let levels = cfg.dim_mult.len();
        let mut down = Vec::with_capacity(levels);
        for i in 0..levels {
            let (in_c, out_c) = (dims[i], dims[i + 1]);
            let last = i == levels - 1;
            let t_down = !last && cfg.temperal_downsample[i];
            let bvb = enc.pp(format!("down_blocks.{i}"));
            let resnets = residual_blocks(&bvb, cfg.num_res_blocks, in_c, out_c, &mut slots)?;
            let down_s = if last {
                None
            } else {
                Some(Downsample::new(
                    &bvb.pp("downsampler"),
                    out_c,
                    t_down,
                    &mut slots,
                )?)
            };
            let shortcut = AvgDown::new(
                in_c,
                out_c,
                if t_down { 2 } else { 1 },
                if last { 1 } else { 2 },
            )?;
            down.push(DownBlock {
                resnets,
                down: down_s,
                shortcut,
            });
        }
        let top = dims[levels];
        let mid = MidBlock::new(&enc.pp("mid_block"), top, &mut slots)?;
        let norm_out = RmsNorm::new(&enc.pp("norm_out"), top, false)?;
        let conv_out = StreamConv::k3(&enc.pp("conv_out"), top, 2 * cfg.z_dim, &mut slots)?;
        let quant_conv = CausalConv3d::new(
            &vb.pp("quant_conv"),
            2 * cfg.z_dim,
            2 * cfg.z_dim,
            (1, 1),
            (0, 0),
            1,
        )?;
        Ok(Self {
            conv_in,
            down,
            mid,
            norm_out,
            conv_out,
            quant_conv,
            slots: slots.count(),
        })
    }

    /// Patchified time-major input `[B, T, in_channels, h, w]` -> `[B, T', 2*z, h', w']`
    /// (mean and log-variance), advancing `state`.
    fn forward(&self, x: &Tensor, state: &mut [Slot]) -> Result<Tensor> {
        let mut y = self.conv_in.forward(x, state)?;
        for b in &self.down {
            y = b.forward(&y, state)?;
        }
        y = self.mid.forward(&y, state)?;
        y = self.norm_out.forward(&y)?.silu()?;
        y = self.conv_out.forward(&y, state)?;
        self.quant_conv.forward(&y, None)
    }
}

/// `post_quant_conv` followed by `WanDecoder3d` (residual variant).
#[derive(Debug)]
pub struct WanDecoder {
    post_quant_conv: CausalConv3d,
    conv_in: StreamConv,
    mid: MidBlock,
    up: Vec<UpBlock>,
    norm_out: RmsNorm,
    conv_out: StreamConv,
    slots: usize,
}

impl WanDecoder {
    /// Loads `post_quant_conv.*` and `decoder.*`.
    pub fn new(cfg: &VaeConfig, vb: &Scope) -> Result<Self> {
        let dec = vb.pp("decoder");
        let mut slots = SlotCounter::default();
        let base = cfg.decoder_base_dim;
        let levels = cfg.dim_mult.len();
        let mut dims = vec![base * cfg.dim_mult[levels - 1]];
        dims.extend(cfg.dim_mult.iter().rev().map(|m| base * m));
        let t_up: Vec<bool> = cfg.temperal_downsample.iter().rev().copied().collect();
        let post_quant_conv = CausalConv3d::new(
            &vb.pp("post_quant_conv"),
            cfg.z_dim,
            cfg.z_dim,
            (1, 1),
            (0, 0),
            1,
        )?;
        let conv_in = StreamConv::k3(&dec.pp("conv_in"), cfg.z_dim, dims[0], &mut slots)?;
        let mid = MidBlock::new(&dec.pp("mid_block"), dims[0], &mut slots)?;
        let mut up = Vec::with_capacity(levels);
        for i in 0..levels {
            let (in_c, out_c) = (dims[i], dims[i + 1]);
            let up_flag = i != levels - 1;
            let temporal = up_flag && t_up[i];
            let bvb = dec.pp(format!("up_blocks.{i}"));
            let resnets = residual_blocks(&bvb, cfg.num_res_blocks + 1, in_c, out_c, &mut slots)?;
            let (ups, shortcut) = if up_flag {
                (
                    Some(Upsample::new(
                        &bvb.pp("upsampler"),
                        out_c,
                        out_c,
                        temporal,
                        &mut slots,
                    )?),
                    Some(DupUp::new(in_c, out_c, if temporal { 2 } else { 1 }, 2)?),
                )
            } else {
                (None, None)
            };
            up.push(UpBlock {
                resnets,
                up: ups,
                shortcut,
            });
        }
        let last = dims[levels];
        let norm_out = RmsNorm::new(&dec.pp("norm_out"), last, false)?;
        let conv_out = StreamConv::k3(&dec.pp("conv_out"), last, cfg.out_channels, &mut slots)?;
        Ok(Self {
            post_quant_conv,
            conv_in,
            mid,
            up,
            norm_out,
            conv_out,
            slots: slots.count(),
        })
    }

    /// One latent frame (time-major, after `post_quant_conv`) -> its video frames.
    fn forward_frame(&self, z: &Tensor, state: &mut [Slot], first_chunk: bool) -> Result<Tensor> {
        let mut y = self.conv_in.forward(z, state)?;
        y = self.mid.forward(&y, state)?;
        for b in &self.up {
            y = b.forward(&y, state, first_chunk)?;
        }
        y = self.norm_out.forward(&y)?.silu()?;
        self.conv_out.forward(&y, state)
    }
}

/// The streaming state of one encoder stream: the feature cache of every causal conv plus
/// the number of frames consumed. Cloning is cheap (tensors are reference-counted and never
/// modified in place), which is how chunk-boundary snapshots are taken.
#[derive(Clone, Debug)]
pub struct VaeStreamState {
    slots: Vec<Slot>,
    frames_seen: usize,
}

impl VaeStreamState {
    /// Frames (video frames for the encoder, latent frames for the decoder) consumed so far.
    pub fn frames_seen(&self) -> usize {
        self.frames_seen
    }

    /// Whether nothing was consumed yet.
    pub fn is_fresh(&self) -> bool {
        self.frames_seen == 0
    }

    /// Bytes held by the cached feature tensors (for memory accounting).
    pub fn cache_bytes(&self) -> usize {
        self.slots
            .iter()
            .map(|s| match s {
                Slot::Frames(t) => t.elem_count() * t.dtype().size_in_bytes(),
                _ => 0,
            })
            .sum()
    }
}

/// The whole VAE: config, encoder and decoder.
#[derive(Debug)]
pub struct WanVae {
    cfg: VaeConfig,
    encoder: WanEncoder,
    decoder: WanDecoder,
    /// `[1, z, 1, 1, 1]`
    mean: Tensor,
    /// `[1, z, 1, 1, 1]`
    std: Tensor,
    device: Device,
}

/// `[B, C, T, H, W] <-> [B, T, C, H, W]`.
fn swap_ct(x: &Tensor) -> Result<Tensor> {
    Ok(x.permute((0, 2, 1, 3, 4))?.contiguous()?)
}

impl WanVae {
    /// Builds the VAE from tensors under the reference names.
    pub fn new(cfg: VaeConfig, store: &TensorStore) -> Result<Self> {
        cfg.validate("<vae config>")?;
        let root = store.pp("");
        let encoder = WanEncoder::new(&cfg, &root)?;
        let decoder = WanDecoder::new(&cfg, &root)?;
        let device = store.device().clone();
        let z = cfg.z_dim;
        let mean = Tensor::from_slice(&cfg.latents_mean, (1, z, 1, 1, 1), &device)?;
        let std = Tensor::from_slice(&cfg.latents_std, (1, z, 1, 1, 1), &device)?;
        Ok(Self {
            cfg,
            encoder,
            decoder,
            mean,
            std,
            device,
        })
    }

    /// Loads `dir/config.json` and `dir/diffusion_pytorch_model.safetensors` (or its shards).
    pub fn from_dir(dir: &std::path::Path, device: &Device) -> Result<Self> {
        let cfg = VaeConfig::from_file(&dir.join("config.json"))?;
        let store = TensorStore::open_dir(dir, "diffusion_pytorch_model", device)?;
        Self::new(cfg, &store)
    }

    /// The configuration.
    pub fn config(&self) -> &VaeConfig {
        &self.cfg
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A fresh encoder stream.
    pub fn new_encode_state(&self) -> VaeStreamState {
        VaeStreamState {
            slots: vec![Slot::Empty; self.encoder.slots],
            frames_seen: 0,
        }
    }

    /// A fresh decoder stream.
    pub fn new_decode_state(&self) -> VaeStreamState {
        VaeStreamState {
            slots: vec![Slot::Empty; self.decoder.slots],
            frames_seen: 0,
        }
    }

    fn check_pixels(&self, dims: &[usize]) -> Result<()> {
        let f = self.cfg.spatial_factor();
        if dims.len() != 5
            || dims[1] != 3
            || dims[3] % f != 0
            || dims[4] % f != 0
            || dims[3] == 0
            || dims[4] == 0
        {
            return Err(EncoderError::FrameCount(format!(
                "pixels must be [B, 3, T, H, W] with H and W positive multiples of {f}, got {dims:?}"
            )));
        }
        Ok(())
    }

    /// Encodes pixels `[B, 3, T, H, W]` in [-1, 1] on a stream: the first call of a stream
    /// takes exactly 1 frame, later calls a positive multiple of `scale_factor_temporal`
    /// frames. Returns the normalised posterior mean `[B, z, T', H/16, W/16]`
    /// (`(mu - latents_mean) / latents_std`), exactly what encoding the concatenated clip in
    /// one go gives (the reference encodes a clip as 1, 4, 4, ... frames through the same cache).
    /// On error the state is unchanged.
    pub fn encode(&self, state: &mut VaeStreamState, pixels: &Tensor) -> Result<Tensor> {
        self.check_pixels(pixels.dims())?;
        let t = pixels.dim(2)?;
        let tf = self.cfg.temporal_factor();
        if state.frames_seen == 0 && t != 1 {
            return Err(EncoderError::FrameCount(format!(
                "the first call of a stream takes exactly 1 frame (the first observation), got {t}"
            )));
        }
        if state.frames_seen > 0 && (t == 0 || t % tf != 0) {
            return Err(EncoderError::FrameCount(format!(
                "after the first frame a stream takes a positive multiple of {tf} frames, got {t}"
            )));
        }
        let x = patchify(&swap_ct(pixels)?, self.cfg.patch_size)?;
        let mut slots = state.slots.clone();
        let enc = self.encoder.forward(&x, &mut slots)?;
        let mu = enc.narrow(2, 0, self.cfg.z_dim)?;
        let mu = swap_ct(&mu)?;
        let norm = mu.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        state.slots = slots;
        state.frames_seen += t;
        Ok(norm)
    }

    /// Decodes normalised latents `[B, z, F, h, w]` on a decoder stream, one latent frame at a
    /// time as the reference does. The first latent frame of a fresh stream gives 1 video frame,
    /// every later latent frame 4. Returns pixels `[B, 3, T, 16h, 16w]` clamped to [-1, 1].
    /// On error the state is unchanged.
    pub fn decode(&self, state: &mut VaeStreamState, latents: &Tensor) -> Result<Tensor> {
        let dims = latents.dims();
        if dims.len() != 5 || dims[1] != self.cfg.z_dim || dims[2] == 0 {
            return Err(EncoderError::LatentShape {
                expected: format!("[B, {}, F>=1, h, w]", self.cfg.z_dim),
                actual: dims.to_vec(),
            });
        }
        let z = latents
            .broadcast_mul(&self.std)?
            .broadcast_add(&self.mean)?;
        let z = self.decoder.post_quant_conv.forward(&swap_ct(&z)?, None)?;
        let mut slots = state.slots.clone();
        let mut seen = state.frames_seen;
        let mut outs = Vec::with_capacity(dims[2]);
        for f in 0..dims[2] {
            let zf = z.narrow(1, f, 1)?;
            outs.push(self.decoder.forward_frame(&zf, &mut slots, seen == 0)?);
            seen += 1;
        }
        let y = Tensor::cat(&outs, 1)?;
        let y = unpatchify(&y, self.cfg.patch_size)?.clamp(-1f32, 1f32)?;
        state.slots = slots;
        state.frames_seen = seen;
        swap_ct(&y)
    }
}

/// Time-major patchify: `[B, T, C, H, W] -> [B, T, C*p*p, H/p, W/p]`, channel order as
/// diffusers' `patchify` (`c * p * p + pw * p + ph`).
pub fn patchify(x: &Tensor, p: usize) -> Result<Tensor> {
    if p == 1 {
        return Ok(x.clone());
    }
    let (b, t, c, h, w) = x.dims5()?;
    Ok(x.reshape(vec![b, t, c, h / p, p, w / p, p])?
        .permute(vec![0, 1, 2, 6, 4, 3, 5])?
        .contiguous()?
        .reshape((b, t, c * p * p, h / p, w / p))?)
}

/// Inverse of [`patchify`].
pub fn unpatchify(x: &Tensor, p: usize) -> Result<Tensor> {
    if p == 1 {
        return Ok(x.clone());
    }
    let (b, t, cp, h, w) = x.dims5()?;
    let c = cp / (p * p);
    Ok(x.reshape(vec![b, t, c, p, p, h, w])?
        .permute(vec![0, 1, 2, 5, 4, 6, 3])?
        .contiguous()?
        .reshape((b, t, c, h * p, w * p))?)
}
