//! Camera layouts and the observation encoder the server calls: multi-view RGB keyframes in,
//! normalised VAE latents in the model's canvas layout out (and back, for imagined latents).

use std::sync::Arc;

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::{EncoderError, Result};
use crate::vae::{VaeStreamState, WanVae};

/// Largest accepted side of an input camera image, in pixels. Anything larger is certainly a
/// client bug (and would cost seconds to resize), so it is rejected with a typed error.
pub const MAX_INPUT_SIDE: u32 = 8192;

/// Maximum value of an 8-bit channel, for the [0, 255] <-> [-1, 1] mapping.
const PIXEL_MAX: f32 = 255.0;

/// One camera of a layout: its name and the size it is resized to before encoding.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Camera name, e.g. `cam_high`.
    pub name: String,
    /// Target height in pixels (a multiple of the VAE's 16).
    pub height: usize,
    /// Target width in pixels.
    pub width: usize,
}

/// How camera views are arranged on the latent canvas, as LingBot-VA does it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CameraLayout {
    /// RoboTwin: the first camera (`cam_high`) at `height`x`width`; the two wrist cameras at
    /// half size, encoded together on their own stream, placed side by side (left, right) and
    /// stacked above the first: a canvas of `3/2 height` x `width`.
    RobotwinTShape {
        /// Camera names in order: high, left wrist, right wrist.
        cameras: [String; 3],
        /// cam_high target height (256 for RoboTwin).
        height: usize,
        /// cam_high target width (320 for RoboTwin).
        width: usize,
    },
    /// Every camera at `height`x`width`, encoded as one batch on one stream and placed side by
    /// side in order (Franka-style): a canvas of `height` x `n * width`.
    SideBySide {
        /// Camera names in order.
        cameras: Vec<String>,
        /// Target height of every camera.
        height: usize,
        /// Target width of every camera.
        width: usize,
    },
}

/// The Wan2.2 VAE's spatial compression: a latent pixel covers this many image pixels per
/// side (its patch size 2 times 2^3 downsampling levels).
pub const WAN22_SPATIAL_FACTOR: usize = 16;

/// Which input of [`CameraLayout::for_canvas`] is at fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CanvasInput {
    /// The layout's name.
    Kind,
    /// The camera list.
    Cameras,
    /// The canvas height in latents.
    LatH,
    /// The canvas width in latents.
    LatW,
}

/// A layout that cannot tile the latent canvas; `input` says which argument is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct CanvasError {
    /// The argument at fault.
    pub input: CanvasInput,
    /// Why.
    pub message: String,
}

impl CameraLayout {
    /// The layout `kind` (`robotwin` or `side_by_side`) of `cameras` whose views tile a
    /// `lat_h x lat_w` latent canvas at `spatial_factor` pixels per latent: the views are
    /// resized (bilinearly, as the reference does) to these sizes, so the client may send any.
    /// RoboTwin: cam_high takes 2/3 of the canvas height, each wrist half its size, side by
    /// side above it. Side by side: every camera an equal share of the width.
    pub fn for_canvas(
        kind: &str,
        cameras: Vec<String>,
        lat_h: usize,
        lat_w: usize,
        spatial_factor: usize,
    ) -> std::result::Result<Self, CanvasError> {
        let fail = |input, message: String| Err(CanvasError { input, message });
        let f = spatial_factor;
        match kind {
            "robotwin" => {
                let n = cameras.len();
                let Ok(cameras) = <[String; 3]>::try_from(cameras) else {
                    return fail(
                        CanvasInput::Cameras,
                        format!(
                            "the robotwin layout needs exactly 3 cameras (high, left wrist, \
                             right wrist), got {n}"
                        ),
                    );
                };
                if lat_h % 3 != 0 || lat_w % 2 != 0 {
                    return fail(
                        CanvasInput::LatH,
                        format!(
                            "the robotwin layout needs lat_h divisible by 3 and lat_w even, got \
                             {lat_h} x {lat_w}"
                        ),
                    );
                }
                Ok(Self::RobotwinTShape {
                    cameras,
                    height: lat_h * 2 / 3 * f,
                    width: lat_w * f,
                })
            }
            "side_by_side" => {
                let n = cameras.len();
                if n == 0 || lat_w % n != 0 {
                    return fail(
                        CanvasInput::LatW,
                        format!("side_by_side needs lat_w ({lat_w}) divisible by the {n} cameras"),
                    );
                }
                Ok(Self::SideBySide {
                    cameras,
                    height: lat_h * f,
                    width: lat_w / n * f,
                })
            }
            other => fail(CanvasInput::Kind, format!("unknown layout {other:?}")),
        }
    }

    /// The RoboTwin layout: cam_high 256x320 and the two wrists at 128x160 (canvas 384x320).
    pub fn robotwin() -> Self {
        Self::RobotwinTShape {
            cameras: [
                "cam_high".to_string(),
                "cam_left_wrist".to_string(),
                "cam_right_wrist".to_string(),
            ],
            height: 256,
            width: 320,
        }
    }

    /// Cameras in the order frames must list their views, with their target sizes.
    pub fn cameras(&self) -> Vec<CameraSpec> {
        match self {
            Self::RobotwinTShape {
                cameras,
                height,
                width,
            } => cameras
                .iter()
                .enumerate()
                .map(|(i, n)| CameraSpec {
                    name: n.clone(),
                    height: if i == 0 { *height } else { height / 2 },
                    width: if i == 0 { *width } else { width / 2 },
                })
                .collect(),
            Self::SideBySide {
                cameras,
                height,
                width,
            } => cameras
                .iter()
                .map(|n| CameraSpec {
                    name: n.clone(),
                    height: *height,
                    width: *width,
                })
                .collect(),
        }
    }

    /// Canvas size in pixels, `(height, width)`.
    pub fn canvas_size(&self) -> (usize, usize) {
        match self {
            Self::RobotwinTShape { height, width, .. } => (height + height / 2, *width),
            Self::SideBySide {
                cameras,
                height,
                width,
            } => (*height, width * cameras.len()),
        }
    }

    /// Each camera's rectangle on the pixel canvas: `(top, left, height, width)`.
    pub fn canvas_rects(&self) -> Vec<(usize, usize, usize, usize)> {
        match self {
            Self::RobotwinTShape { height, width, .. } => {
                let (h2, w2) = (height / 2, width / 2);
                vec![(h2, 0, *height, *width), (0, 0, h2, w2), (0, w2, h2, w2)]
            }
            Self::SideBySide {
                cameras,
                height,
                width,
            } => (0..cameras.len())
                .map(|i| (0, i * width, *height, *width))
                .collect(),
        }
    }

    /// Checks the layout against the VAE's spatial factor (every view must give whole latents).
    pub fn validate(&self, spatial_factor: usize) -> Result<()> {
        let cams = self.cameras();
        if let Self::SideBySide { cameras, .. } = self {
            if cameras.is_empty() {
                return Err(EncoderError::Layout(
                    "side_by_side needs at least one camera".into(),
                ));
            }
        }
        let mut names: Vec<&str> = cams.iter().map(|c| c.name.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        if names.len() != cams.len() {
            return Err(EncoderError::Layout("camera names must be unique".into()));
        }
        for c in &cams {
            if c.height == 0
                || c.width == 0
                || c.height % spatial_factor != 0
                || c.width % spatial_factor != 0
            {
                return Err(EncoderError::Layout(format!(
                    "camera `{}` target {}x{} (HxW) must be a positive multiple of {spatial_factor}",
                    c.name, c.height, c.width
                )));
            }
        }
        Ok(())
    }

    /// Groups of views that share one VAE stream (same size, encoded as one batch):
    /// camera indices per group.
    fn stream_groups(&self) -> Vec<Vec<usize>> {
        match self {
            Self::RobotwinTShape { .. } => vec![vec![0], vec![1, 2]],
            Self::SideBySide { cameras, .. } => vec![(0..cameras.len()).collect()],
        }
    }
}

/// Bilinear resize of an RGB image to `out_h` x `out_w`, as torch's
/// `F.interpolate(mode="bilinear", align_corners=False)` without antialiasing, on the raw
/// 0..255 values. Returns planar `[3, out_h, out_w]` floats.
pub fn resize_bilinear(img: &RgbImage, out_h: usize, out_w: usize) -> Vec<f32> {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    let axis = |inp: usize, out: usize| -> Vec<(usize, usize, f32)> {
        let scale = inp as f32 / out as f32;
        (0..out)
            .map(|d| {
                let src = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
                let i0 = (src as usize).min(inp - 1);
                let i1 = if i0 + 1 < inp { i0 + 1 } else { i0 };
                (i0, i1, src - i0 as f32)
            })
            .collect()
    };
    let ys = axis(in_h, out_h);
    let xs = axis(in_w, out_w);
    let mut out = vec![0f32; 3 * out_h * out_w];
    let px = |y: usize, x: usize, c: usize| raw[(y * in_w + x) * 3 + c] as f32;
    for (oy, &(y0, y1, ly)) in ys.iter().enumerate() {
        for (ox, &(x0, x1, lx)) in xs.iter().enumerate() {
            for c in 0..3 {
                let top = (1.0 - lx) * px(y0, x0, c) + lx * px(y0, x1, c);
                let bot = (1.0 - lx) * px(y1, x0, c) + lx * px(y1, x1, c);
                out[(c * out_h + oy) * out_w + ox] = (1.0 - ly) * top + ly * bot;
            }
        }
    }
    out
}

/// How the decoder's causal state is seeded before decoding imagined latents.
#[derive(Clone, Copy, Debug)]
pub enum DecodeSeed<'a> {
    /// A fresh decoder stream: the first given latent frame is decoded as a first frame
    /// (1 video frame), each later one gives 4. Cheapest, and independent of history.
    Fresh,
    /// Decode these normalised canvas latents `[1, z, Fc, h, w]` first and discard their pixels,
    /// so the imagined latents are decoded as the continuation they were generated as (the
    /// reference decodes a whole episode's latents as one stream). Costs `Fc` extra latent frames.
    Context(&'a Tensor),
}

/// The streaming state of an observation stream: one VAE stream per view group, plus the
/// number of frames consumed. Cheap to clone (see [`VaeStreamState`]); the server saves one at
/// every chunk boundary so Prefix recovery can roll the encoder back with the KV cache.
#[derive(Clone, Debug)]
pub struct ObsStreamState {
    streams: Vec<VaeStreamState>,
    frames_seen: usize,
}

impl ObsStreamState {
    /// Video frames consumed so far (0 for a fresh stream).
    pub fn frames_seen(&self) -> usize {
        self.frames_seen
    }

    /// Bytes held by the cached features of all streams.
    pub fn cache_bytes(&self) -> usize {
        self.streams.iter().map(|s| s.cache_bytes()).sum()
    }
}

/// What the server calls to turn camera keyframes into model latents and imagined latents
/// back into images. Implementations are shared (`&self`); the per-session streaming state
/// is passed in explicitly.
pub trait ObservationEncoder: Send + Sync {
    /// The camera layout frames must follow.
    fn layout(&self) -> &CameraLayout;
    /// Latent channels (48 for Wan2.2).
    fn latent_channels(&self) -> usize;
    /// Latent canvas `(height, width)` (24x20 for RoboTwin).
    fn latent_size(&self) -> (usize, usize);
    /// Video frames per latent frame after the first (4).
    fn frames_per_latent(&self) -> usize;
    /// A fresh stream (episode start, or a Reset hypothesis).
    fn new_stream(&self) -> ObsStreamState;
    /// Encodes frames (each a list of views in camera order). The first call of a stream takes
    /// 1 frame (-> 1 latent frame); later calls take `4*k` frames (-> `k` latent frames).
    /// Returns `[1, z, F_lat, lat_h, lat_w]` normalised latents. On error `state` is unchanged.
    fn encode(&self, state: &mut ObsStreamState, frames: &[Vec<RgbImage>]) -> Result<Tensor>;
    /// Decodes normalised canvas latents `[1, z, F, lat_h, lat_w]` into video frames, each a
    /// list of views in camera order, seeded as `seed` says.
    fn decode(&self, latents: &Tensor, seed: DecodeSeed<'_>) -> Result<Vec<Vec<RgbImage>>>;
}

/// The Wan2.2-VAE observation encoder.
#[derive(Debug, Clone)]
pub struct VaeObservationEncoder {
    vae: Arc<WanVae>,
    layout: CameraLayout,
}

impl VaeObservationEncoder {
    /// Combines a VAE with a camera layout (validated against the VAE's spatial factor).
    pub fn new(vae: Arc<WanVae>, layout: CameraLayout) -> Result<Self> {
        layout.validate(vae.config().spatial_factor())?;
        Ok(Self { vae, layout })
    }

    /// The VAE.
    pub fn vae(&self) -> &Arc<WanVae> {
        &self.vae
    }

    fn device(&self) -> &Device {
        self.vae.device()
    }

    fn check_frames(&self, state: &ObsStreamState, frames: &[Vec<RgbImage>]) -> Result<()> {
        let cams = self.layout.cameras();
        let tf = self.vae.config().temporal_factor();
        let n = frames.len();
        if state.frames_seen == 0 && n != 1 {
            return Err(EncoderError::FrameCount(format!(
                "the first call of a stream takes exactly 1 frame (the first observation), got {n}"
            )));
        }
        if state.frames_seen > 0 && (n == 0 || n % tf != 0) {
            return Err(EncoderError::FrameCount(format!(
                "after the first observation, frames come in multiples of {tf} (one latent frame each), got {n}"
            )));
        }
        for (fi, views) in frames.iter().enumerate() {
            if views.len() != cams.len() {
                return Err(EncoderError::CameraCount {
                    frame: fi,
                    expected: cams.len(),
                    names: cams
                        .iter()
                        .map(|c| c.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", "),
                    actual: views.len(),
                });
            }
            for (img, cam) in views.iter().zip(&cams) {
                let (w, h) = img.dimensions();
                let reason = if w == 0 || h == 0 {
                    Some("empty image".to_string())
                } else if w > MAX_INPUT_SIDE || h > MAX_INPUT_SIDE {
                    Some(format!("larger than the {MAX_INPUT_SIDE}-pixel limit"))
                } else {
                    None
                };
                if let Some(reason) = reason {
                    return Err(EncoderError::CameraSize {
                        frame: fi,
                        camera: cam.name.clone(),
                        width: w,
                        height: h,
                        reason,
                    });
                }
            }
        }
        Ok(())
    }

    /// `[B = group views, 3, T, h, w]` pixels in [-1, 1].
    fn group_pixels(
        &self,
        frames: &[Vec<RgbImage>],
        group: &[usize],
        cams: &[CameraSpec],
    ) -> Result<Tensor> {
        let (h, w) = (cams[group[0]].height, cams[group[0]].width);
        let t = frames.len();
        let mut data = Vec::with_capacity(group.len() * 3 * t * h * w);
        for &v in group {
            let per_frame: Vec<Vec<f32>> = frames
                .iter()
                .map(|f| resize_bilinear(&f[v], h, w))
                .collect();
            for c in 0..3 {
                for pf in &per_frame {
                    data.extend(
                        pf[c * h * w..(c + 1) * h * w]
                            .iter()
                            .map(|p| p / PIXEL_MAX * 2.0 - 1.0),
                    );
                }
            }
        }
        Ok(Tensor::from_vec(
            data,
            (group.len(), 3, t, h, w),
            self.device(),
        )?)
    }

    /// Places per-group latents on the canvas, as the reference does.
    fn assemble(&self, groups: &[Tensor]) -> Result<Tensor> {
        let side_by_side = |g: &Tensor| -> Result<Tensor> {
            let b = g.dim(0)?;
            let parts = (0..b)
                .map(|i| g.narrow(0, i, 1))
                .collect::<candle_core::Result<Vec<_>>>()?;
            Ok(Tensor::cat(&parts, 4)?)
        };
        match &self.layout {
            CameraLayout::RobotwinTShape { .. } => {
                let top = side_by_side(&groups[1])?;
                Ok(Tensor::cat(&[&top, &groups[0]], 3)?)
            }
            CameraLayout::SideBySide { .. } => side_by_side(&groups[0]),
        }
    }
}

fn to_rgb(
    pixels: &[f32],
    h: usize,
    w: usize,
    rect: (usize, usize, usize, usize),
    canvas_w: usize,
) -> RgbImage {
    let (top, left, rh, rw) = rect;
    let plane = h * canvas_w;
    let mut img = RgbImage::new(rw as u32, rh as u32);
    for y in 0..rh {
        for x in 0..rw {
            let mut px = [0u8; 3];
            for (c, p) in px.iter_mut().enumerate() {
                let v = pixels[c * plane + (top + y) * canvas_w + left + x];
                *p = (((v + 1.0) / 2.0).clamp(0.0, 1.0) * PIXEL_MAX).round() as u8;
            }
            img.put_pixel(x as u32, y as u32, image::Rgb(px));
        }
    }
    let _ = w;
    img
}

impl ObservationEncoder for VaeObservationEncoder {
    fn layout(&self) -> &CameraLayout {
        &self.layout
    }

    fn latent_channels(&self) -> usize {
        self.vae.config().z_dim
    }

    fn latent_size(&self) -> (usize, usize) {
        let (h, w) = self.layout.canvas_size();
        let f = self.vae.config().spatial_factor();
        (h / f, w / f)
    }

    fn frames_per_latent(&self) -> usize {
        self.vae.config().temporal_factor()
    }

    fn new_stream(&self) -> ObsStreamState {
        ObsStreamState {
            streams: self
                .layout
                .stream_groups()
                .iter()
                .map(|_| self.vae.new_encode_state())
                .collect(),
            frames_seen: 0,
        }
    }

    fn encode(&self, state: &mut ObsStreamState, frames: &[Vec<RgbImage>]) -> Result<Tensor> {
        self.check_frames(state, frames)?;
        let cams = self.layout.cameras();
        let groups = self.layout.stream_groups();
        let mut streams = state.streams.clone();
        let mut lat = Vec::with_capacity(groups.len());
        for (g, st) in groups.iter().zip(streams.iter_mut()) {
            let px = self.group_pixels(frames, g, &cams)?;
            lat.push(self.vae.encode(st, &px)?);
        }
        let canvas = self.assemble(&lat)?;
        state.streams = streams;
        state.frames_seen += frames.len();
        Ok(canvas)
    }

    fn decode(&self, latents: &Tensor, seed: DecodeSeed<'_>) -> Result<Vec<Vec<RgbImage>>> {
        let (lh, lw) = self.latent_size();
        let z = self.latent_channels();
        let check = |t: &Tensor| -> Result<()> {
            let d = t.dims();
            if d.len() != 5 || d[0] != 1 || d[1] != z || d[2] == 0 || d[3] != lh || d[4] != lw {
                return Err(EncoderError::LatentShape {
                    expected: format!("[1, {z}, F>=1, {lh}, {lw}]"),
                    actual: d.to_vec(),
                });
            }
            Ok(())
        };
        check(latents)?;
        let mut st = self.vae.new_decode_state();
        if let DecodeSeed::Context(ctx) = seed {
            check(ctx)?;
            self.vae.decode(&mut st, ctx)?;
        }
        let px = self.vae.decode(&mut st, latents)?; // [1, 3, T, H, W]
        let (_, _, t, h, w) = px.dims5()?;
        let rects = self.layout.canvas_rects();
        let mut out = Vec::with_capacity(t);
        for f in 0..t {
            let frame: Vec<f32> = px.narrow(2, f, 1)?.flatten_all()?.to_vec1()?;
            out.push(rects.iter().map(|r| to_rgb(&frame, h, w, *r, w)).collect());
        }
        Ok(out)
    }
}
