//! Flow-matching Euler sampling and the chunk procedure (docs/design/spec.md §2, fixture README).
//!
//! Per chunk: (1) the video loop, then a timestep-0 pass that writes the imagined video into the
//! cache as predicted; (2) the action loop attending to it, then the reference's timestep-0 pass
//! writing predicted actions; (3) after execution, cache construction: drop predicted entries,
//! one pass over the real latents and one over the executed actions at timestep 0, both written
//! as real, and `frame_st_id` advances.
//!
//! Work the reference does but never uses is skipped, with identical results:
//! - the action loop's final predicted write is never attended to (the next cache construction
//!   drops it first), so only the eviction it causes is applied;
//! - with action guidance 1 the unconditional row of every action pass is discarded, so action
//!   passes (and the predicted video they read) run on the conditional row only;
//! - with video guidance 1 likewise for the video steps;
//! - write-only passes stop after the last layer's K/V.

use candle_core::Tensor;

use crate::actions::ActionChunk;
use crate::cache::{ChunkRecord, EntryKind, KvCache, Modality};
use crate::error::{Result, WamError};
use crate::model::{Pass, TextCond};
use crate::noise::{ChunkNoise, NoiseRng};
use crate::rope::{action_positions, video_positions};
use crate::tokens::{action_tokens, action_untokens, patchify, unpatchify};
use crate::WorldActionModel;

/// Timesteps are `1000 · sigma`.
pub const NUM_TRAIN_TIMESTEPS: f64 = 1000.0;

/// The shifted flow-matching schedule: `shift·σ / (1 + (shift − 1)·σ)` over
/// `σ = linspace(1, 0, steps + 1)` without its last element.
pub fn flow_sigmas(steps: usize, shift: f64) -> Vec<f64> {
    (0..steps)
        .map(|i| {
            let s = linspace_point(1.0, 0.0, steps + 1, i);
            shift * s / (1.0 + (shift - 1.0) * s)
        })
        .collect()
}

/// Point `i` of `torch.linspace(start, end, n)` in f64 (torch fills the first half from the
/// start and the second half from the end).
fn linspace_point(start: f64, end: f64, n: usize, i: usize) -> f64 {
    if n == 1 {
        return start;
    }
    let step = (end - start) / (n - 1) as f64;
    if i < n / 2 {
        start + step * i as f64
    } else {
        end - step * (n - 1 - i) as f64
    }
}

/// What to generate a chunk from.
#[derive(Debug, Clone, Copy)]
pub struct ChunkRequest<'a> {
    /// Pin latent frame 0 of the chunk to this encoded observation `[1, C, 1, lat_h, lat_w]`
    /// at timestep 0, with action frame 0 pinned to zeros: chunk 0 of an episode, and the first
    /// chunk after a Prefix or Reset revision. Required when the cache starts at frame 0.
    pub first_frame: Option<&'a Tensor>,
    /// The chunk's initial noise.
    pub noise: &'a ChunkNoise,
}

/// A generated chunk.
#[derive(Debug, Clone)]
pub struct ChunkOutput {
    /// Imagined latents after the video loop, `[1, C, frame_chunk_size, lat_h, lat_w]`
    /// (normalised, as the VAE decoder expects after de-normalisation).
    pub pred_latents: Tensor,
    /// The action chunk for the robot, in robot units, time-major
    /// `[frame_chunk_size · action_per_frame, used channels]`.
    pub actions: ActionChunk,
}

impl WorldActionModel {
    /// Draws one chunk's noise (video first, then actions) from a session's stream.
    pub fn sample_noise(&self, rng: &mut NoiseRng) -> Result<ChunkNoise> {
        let cfg = self.transformer.config();
        let run = &self.run;
        let dev = self.transformer.device();
        let video = rng.tensor(
            &[
                1,
                cfg.in_channels,
                run.frame_chunk_size,
                run.lat_h,
                run.lat_w,
            ],
            dev,
        )?;
        let action = rng.tensor(
            &[
                1,
                cfg.action_dim,
                run.frame_chunk_size,
                run.action_per_frame,
                1,
            ],
            dev,
        )?;
        Ok(ChunkNoise { video, action })
    }

    fn check_latents(&self, t: &Tensor, name: &str, frames: Option<usize>) -> Result<()> {
        let cfg = self.transformer.config();
        let d = t.dims();
        let ok = d.len() == 5
            && d[0] == 1
            && d[1] == cfg.in_channels
            && d[2] >= 1
            && frames.is_none_or(|f| d[2] == f)
            && d[3] == self.run.lat_h
            && d[4] == self.run.lat_w;
        if !ok {
            let f = frames.map_or("F".to_string(), |f| f.to_string());
            return Err(WamError::invalid(
                name,
                format!(
                    "expected [1, {}, {f}, {}, {}], got {d:?}",
                    cfg.in_channels, self.run.lat_h, self.run.lat_w
                ),
            ));
        }
        Ok(())
    }

    fn check_text(&self, text: &TextCond) -> Result<()> {
        if text.rows() < self.run.cache_rows() {
            return Err(WamError::invalid(
                "negative_text_emb",
                "guidance is on, so the text conditioning needs the negative prompt",
            ));
        }
        Ok(())
    }

    fn video_pass(
        &self,
        latents: &Tensor,
        frame_start: usize,
        frame_t: &[f32],
        rows: usize,
        write: Option<(EntryKind, usize)>,
        need_output: bool,
    ) -> Result<Pass> {
        let cfg = self.transformer.config();
        let frames = latents.dim(2)?;
        let (gh, gw) = (
            self.run.lat_h / cfg.patch_size[1],
            self.run.lat_w / cfg.patch_size[2],
        );
        let (timesteps, frame_group) = group_timesteps(frame_t);
        let token_timestep = frame_group
            .iter()
            .flat_map(|&g| std::iter::repeat_n(g, gh * gw))
            .collect();
        Ok(Pass {
            mode: Modality::Video,
            tokens: patchify(latents, cfg.patch_size)?,
            rows,
            timesteps,
            token_timestep,
            positions: video_positions(frames, gh, gw, frame_start),
            write,
            need_output,
        })
    }

    fn action_pass(
        &self,
        actions: &Tensor,
        frame_start: usize,
        frame_t: &[f32],
        rows: usize,
        write: Option<(EntryKind, usize)>,
    ) -> Result<Pass> {
        let frames = actions.dim(2)?;
        let per_frame = self.run.action_per_frame;
        let (timesteps, frame_group) = group_timesteps(frame_t);
        let token_timestep = frame_group
            .iter()
            .flat_map(|&g| std::iter::repeat_n(g, per_frame))
            .collect();
        Ok(Pass {
            mode: Modality::Action,
            tokens: action_tokens(actions)?,
            rows,
            timesteps,
            token_timestep,
            positions: action_positions(frames, per_frame, frame_start),
            write,
            need_output: write.is_none(),
        })
    }

    /// One forward pass that writes nothing (the fixture's `fwd.*` cases): video latents
    /// `[1, C, F, lat_h, lat_w]` or actions `[1, action_dim, F, A, 1]` at timestep `t` for every
    /// frame, frames starting at `frame_start`, over every row of `text`. Returns the reference's
    /// output layout: video `[rows, L·n, C]` (`b (l n) c`), actions `[rows, F·A, action_dim]`.
    pub fn forward(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        mode: Modality,
        input: &Tensor,
        t: f32,
        frame_start: usize,
    ) -> Result<Tensor> {
        let rows = text.rows();
        let frames = input.dim(2)?;
        let frame_t = vec![t; frames];
        let pass = match mode {
            Modality::Video => {
                self.check_latents(input, "latents", None)?;
                self.video_pass(input, frame_start, &frame_t, rows, None, true)?
            }
            Modality::Action => {
                let input = input.broadcast_mul(&self.codec.mask_tensor(input.device())?)?;
                self.action_pass(&input, frame_start, &frame_t, rows, None)?
            }
        };
        let out = self
            .transformer
            .run_pass(cache, text, pass)?
            .expect("output requested");
        let (b, l, c) = out.dims3()?;
        match mode {
            Modality::Video => {
                let oc = self.transformer.config().out_channels;
                Ok(out.reshape((b, l * c / oc, oc))?)
            }
            Modality::Action => Ok(out),
        }
    }

    /// Generates one chunk on `cache`: the video loop with its predicted write, then the action
    /// loop. The cache is left holding the predicted entries until [`Self::construct_cache`].
    pub fn generate_chunk(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        req: ChunkRequest<'_>,
    ) -> Result<ChunkOutput> {
        let cfg = self.transformer.config();
        let run = &self.run;
        self.check_text(text)?;
        if cache
            .segments()
            .iter()
            .any(|s| s.data.kind == EntryKind::Predicted)
        {
            return Err(WamError::invalid(
                "cache",
                "holds predicted entries of a chunk that was not constructed yet; generate \
                 hypotheses on snapshots",
            ));
        }
        let fs = cache.frame_st_id();
        if fs == 0 && req.first_frame.is_none() {
            return Err(WamError::invalid(
                "first_frame",
                "the first chunk of an episode needs the encoded first observation",
            ));
        }
        if let Some(f) = req.first_frame {
            self.check_latents(f, "first_frame", Some(1))?;
        }
        let frames = run.frame_chunk_size;
        self.check_latents(&req.noise.video, "noise.video", Some(frames))?;
        let want = [1, cfg.action_dim, frames, run.action_per_frame, 1];
        if req.noise.action.dims() != want {
            return Err(WamError::invalid(
                "noise.action",
                format!("expected {want:?}, got {:?}", req.noise.action.dims()),
            ));
        }
        let chunk = cache.num_chunks();
        let pinned = req.first_frame;
        let rows_video = if run.guidance > 1.0 { 2 } else { 1 };
        let rows_action = if run.action_guidance > 1.0 { 2 } else { 1 };
        let grid = [
            frames / cfg.patch_size[0],
            run.lat_h / cfg.patch_size[1],
            run.lat_w / cfg.patch_size[2],
        ];

        // 1. video loop
        let pin = |lat: Tensor| -> Result<Tensor> {
            match pinned {
                Some(p) => Ok(Tensor::cat(&[p, &lat.narrow(2, 1, frames - 1)?], 2)?),
                None => Ok(lat),
            }
        };
        let sig = flow_sigmas(run.video_steps, run.video_shift);
        let mut lat = req.noise.video.clone();
        for i in 0..=sig.len() {
            lat = pin(lat)?;
            let t = if i < sig.len() {
                (sig[i] * NUM_TRAIN_TIMESTEPS) as f32
            } else {
                0.0
            };
            let mut frame_t = vec![t; frames];
            if pinned.is_some() {
                frame_t[0] = 0.0;
            }
            if i == sig.len() {
                // timestep-0 pass writing the imagined video, read by the action loop
                let pass = self.video_pass(
                    &lat,
                    fs,
                    &frame_t,
                    rows_action,
                    Some((EntryKind::Predicted, chunk)),
                    false,
                )?;
                self.transformer.run_pass(cache, text, pass)?;
                break;
            }
            let pass = self.video_pass(&lat, fs, &frame_t, rows_video, None, true)?;
            let y = self
                .transformer
                .run_pass(cache, text, pass)?
                .expect("output");
            let v = guide(&y, run.guidance, rows_video)?;
            let v = unpatchify(&v, cfg.patch_size, cfg.out_channels, grid)?;
            let next = sig.get(i + 1).copied().unwrap_or(0.0);
            lat = (lat + (v * (next - sig[i]))?)?;
        }
        let lat = pin(lat)?;

        // 2. action loop
        let mask = self.codec.mask_tensor(lat.device())?;
        let sig = flow_sigmas(run.action_steps, run.action_shift);
        let mut act = req.noise.action.clone();
        let pin_act = |a: Tensor| -> Result<Tensor> {
            if pinned.is_some() {
                let z = a.narrow(2, 0, 1)?.zeros_like()?;
                Ok(Tensor::cat(&[&z, &a.narrow(2, 1, frames - 1)?], 2)?)
            } else {
                Ok(a)
            }
        };
        for i in 0..sig.len() {
            act = pin_act(act)?.broadcast_mul(&mask)?;
            let t = (sig[i] * NUM_TRAIN_TIMESTEPS) as f32;
            let mut frame_t = vec![t; frames];
            if pinned.is_some() {
                frame_t[0] = 0.0;
            }
            let pass = self.action_pass(&act, fs, &frame_t, rows_action, None)?;
            let y = self
                .transformer
                .run_pass(cache, text, pass)?
                .expect("output");
            let v = guide(&y, run.action_guidance, rows_action)?;
            let v = action_untokens(&v, frames)?;
            let next = sig.get(i + 1).copied().unwrap_or(0.0);
            act = (act + (v * (next - sig[i]))?)?;
        }
        // The reference's final timestep-0 action pass writes predicted action K/V that the next
        // cache construction drops before anything attends to it: only its eviction could
        // matter, and the action steps before it already made room for as many tokens, so it
        // evicts nothing. Kept so the accounting stays right if that ever changes.
        cache.reserve_unread(run.action_tokens_per_chunk())?;
        let act = pin_act(act)?.broadcast_mul(&mask)?;
        let actions = self.codec.denormalize(&act)?;
        cache.set_pending_first_frame(pinned.cloned());
        Ok(ChunkOutput {
            pred_latents: lat,
            actions,
        })
    }

    /// Cache construction after the robot executed a chunk: drops predicted entries, then
    /// writes the real latents (prefixed by the chunk's pinned first frame, if it had one) and
    /// the executed actions as real entries, and advances `frame_st_id`.
    /// `real_latents` is `[1, C, F, lat_h, lat_w]`; `executed` has `F_total · action_per_frame`
    /// steps where `F_total` counts the pinned frame too.
    pub fn construct_cache(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        real_latents: &Tensor,
        executed: &ActionChunk,
    ) -> Result<()> {
        self.check_latents(real_latents, "real_latents", None)?;
        let latents = match cache.pending_first_frame() {
            Some(p) => Tensor::cat(&[p, real_latents], 2)?,
            None => real_latents.clone(),
        };
        self.construct_from(cache, text, latents, executed.clone())
    }

    fn construct_from(
        &self,
        cache: &mut KvCache,
        text: &TextCond,
        latents: Tensor,
        executed: ActionChunk,
    ) -> Result<()> {
        self.check_text(text)?;
        let run = &self.run;
        let frames = latents.dim(2)?;
        let actions =
            self.codec
                .normalize(&executed, frames, run.action_per_frame, latents.device())?;
        cache.drop_predicted();
        let fs = cache.frame_st_id();
        let chunk = cache.num_chunks();
        let rows = run.cache_rows();
        let zeros = vec![0.0; frames];
        let pass = self.video_pass(
            &latents,
            fs,
            &zeros,
            rows,
            Some((EntryKind::Real, chunk)),
            false,
        )?;
        self.transformer.run_pass(cache, text, pass)?;
        let pass = self.action_pass(&actions, fs, &zeros, rows, Some((EntryKind::Real, chunk)))?;
        self.transformer.run_pass(cache, text, pass)?;
        cache.finish_chunk(ChunkRecord {
            frame_start: fs,
            latents,
            executed,
        });
        Ok(())
    }

    /// Rebuilds a cache by running cache construction over recorded chunks (the native way to
    /// reconstruct a history prefix; exact where truncation is not, after eviction).
    pub fn replay(&self, text: &TextCond, records: &[ChunkRecord]) -> Result<KvCache> {
        let mut cache = self.new_cache();
        for (i, r) in records.iter().enumerate() {
            if r.frame_start != cache.frame_st_id() {
                return Err(WamError::invalid(
                    format!("records[{i}].frame_start"),
                    format!(
                        "is {} but the replayed cache is at frame {}",
                        r.frame_start,
                        cache.frame_st_id()
                    ),
                ));
            }
            self.construct_from(&mut cache, text, r.latents.clone(), r.executed.clone())?;
        }
        Ok(cache)
    }
}

/// Distinct timesteps of a pass (in first-seen order) and each frame's index into them.
fn group_timesteps(frame_t: &[f32]) -> (Vec<f32>, Vec<u32>) {
    let mut distinct: Vec<f32> = Vec::new();
    let mut group = Vec::with_capacity(frame_t.len());
    for &t in frame_t {
        let g = match distinct.iter().position(|&d| d.to_bits() == t.to_bits()) {
            Some(g) => g,
            None => {
                distinct.push(t);
                distinct.len() - 1
            }
        };
        group.push(g as u32);
    }
    (distinct, group)
}

/// Classifier-free guidance over the batch `[cond, uncond]`: `uncond + g·(cond − uncond)`;
/// the conditional row alone when the pass ran one row.
fn guide(y: &Tensor, scale: f64, rows: usize) -> Result<Tensor> {
    let cond = y.narrow(0, 0, 1)?;
    if rows < 2 {
        return Ok(cond);
    }
    let uncond = y.narrow(0, 1, 1)?;
    Ok((&uncond + ((cond - &uncond)? * scale)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_matches_the_formula() {
        let s = flow_sigmas(4, 5.0);
        assert_eq!(s.len(), 4);
        assert!((s[0] - 1.0).abs() < 1e-15);
        // sigma 0.75 shifted by 5: 3.75 / 4
        assert!((s[1] - 3.75 / 4.0).abs() < 1e-15);
        assert!((s[3] - 1.25 / 2.0).abs() < 1e-15);
        let s = flow_sigmas(5, 1.0);
        assert!((s[4] - 0.2).abs() < 1e-15);
    }

    #[test]
    fn timesteps_group_by_value() {
        let (d, g) = group_timesteps(&[0.0, 700.0, 700.0]);
        assert_eq!(d, vec![0.0, 700.0]);
        assert_eq!(g, vec![0, 1, 1]);
    }
}
