//! One episode's state and its step: ingest, generate, imagine, commit. See the crate docs.

use std::sync::{Arc, OnceLock};

use candle_core::Tensor;
use fare_controller::{Revision, ScoreHorizon};
use fare_encoders::observation::{ObsStreamState, ObservationEncoder};
use fare_encoders::{DecodeSeed, TextEncoder};
use fare_wam::{ActionChunk, ChunkRequest, KvCache, NoiseRng, RunConfig, TextCond, WamError};
use image::RgbImage;

use crate::error::{internal, EpisodeError, Result};
use crate::model::EpisodeModel;

/// The chunk last sent to the robot, awaiting its observation: the one record of what the
/// next cache construction splices in front of what the robot reports. A pinned chunk's
/// latent frame 0 (o_t's latent) is held by fare-wam's cache with the chunk's predicted
/// entries, as the reference server holds its `init_latent`; its pinned action steps, which
/// the robot never receives, are held here.
#[derive(Debug, Clone)]
struct Pending {
    /// The whole generated chunk in robot units (pinned steps included).
    actions: ActionChunk,
    /// Whether latent frame 0 was pinned.
    pinned: bool,
}

/// One episode's committed state: its text conditioning, KV cache, VAE stream and the chunk
/// last sent.
pub struct Episode {
    seed: u64,
    horizon: ScoreHorizon,
    text: Arc<TextCond>,
    cache: KvCache,
    stream: ObsStreamState,
    pending: Option<Pending>,
}

impl std::fmt::Debug for Episode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Episode")
            .field("chunks", &self.cache.num_chunks())
            .field("frame_st_id", &self.cache.frame_st_id())
            .finish_non_exhaustive()
    }
}

impl Episode {
    /// The seed of the episode's noise.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The committed KV cache (the predicted entries of the chunk last sent included).
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }

    /// Whether the chunk last sent was pinned; `None` before the first chunk.
    pub fn last_chunk_pinned(&self) -> Option<bool> {
        self.pending.as_ref().map(|p| p.pinned)
    }

    /// What the committed cache holds: the chunk last sent included (by its predicted
    /// entries), not how many chunks the episode has had.
    pub fn cache_stats(&self) -> CacheStats {
        CacheStats {
            chunks: self.cache.held_chunks() as u64,
            bytes: self.cache.bytes() as u64,
        }
    }
}

/// What an episode's committed cache holds ([`Episode::cache_stats`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Chunk segments in the cache.
    pub chunks: u64,
    /// Bytes held.
    pub bytes: u64,
}

/// What the robot executed of the chunk last sent: `[steps, channels]` in robot units, the
/// pinned steps left out (they were never sent).
#[derive(Debug, Clone, Copy)]
pub struct Executed<'a> {
    /// Time-major values.
    pub data: &'a [f32],
    /// Steps.
    pub steps: usize,
    /// Channels per step.
    pub channels: usize,
}

/// o_t as the first frame of a restarted VAE stream.
type Restart = Result<(Tensor, ObsStreamState)>;

/// The episode plus one ingested observation, immutable: every hypothesis generates from
/// it, concurrently if the caller likes (a cache snapshot is O(1), no tensor copies).
pub struct Branch {
    seed: u64,
    horizon: ScoreHorizon,
    text: Arc<TextCond>,
    /// The cache after cache construction of the executed chunk (empty on the first frame).
    cache: KvCache,
    /// The VAE stream after this observation.
    stream: ObsStreamState,
    /// o_t.
    current: Vec<RgbImage>,
    /// Chunk 0: o_0's latent, pinned by Continue.
    initial: Option<Tensor>,
    /// The last real latent frame (decode context of Continue's imagined frames).
    last_real: Tensor,
    /// o_t encoded as a first frame, made on first use by Prefix or Reset.
    restart: OnceLock<Restart>,
}

impl Branch {
    /// The seed of the episode's noise.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The cache after cache construction (what Continue generates on).
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }
}

/// One generated hypothesis: its chunk, with the cache and stream it would commit.
pub struct Candidate {
    revision: Revision,
    /// The whole chunk in robot units (pinned steps included).
    actions: ActionChunk,
    pinned: bool,
    pinned_steps: usize,
    scored_steps: usize,
    kept_chunks: usize,
    cache: KvCache,
    stream: ObsStreamState,
    pred_latents: Tensor,
    decode_context: Option<Tensor>,
    horizon: ScoreHorizon,
    frames_per_chunk: usize,
}

impl Candidate {
    /// The revision it was generated under.
    pub fn revision(&self) -> Revision {
        self.revision
    }

    /// The whole generated chunk, `[steps, channels]` in robot units, pinned steps included.
    pub fn chunk(&self) -> &ActionChunk {
        &self.actions
    }

    /// The steps for the robot: the chunk without its pinned steps, time-major.
    pub fn robot_actions(&self) -> &[f32] {
        &self.actions.data[self.pinned_steps * self.actions.channels..]
    }

    /// The pinned latent frame's steps in robot units (empty when not pinned): no actions
    /// for the robot (their normalised value is pinned to zero).
    pub fn pinned_actions(&self) -> &[f32] {
        &self.actions.data[..self.pinned_steps * self.actions.channels]
    }

    /// Steps of the pinned latent frame (0 when not pinned).
    pub fn pinned_steps(&self) -> usize {
        self.pinned_steps
    }

    /// Steps the robot gets ([`Self::robot_actions`] holds this many rows of
    /// [`Self::channels`]).
    pub fn robot_steps(&self) -> usize {
        self.actions.steps - self.pinned_steps
    }

    /// Action channels per step.
    pub fn channels(&self) -> usize {
        self.actions.channels
    }

    /// The leading robot steps m_q is taken over (`fare.score_horizon`): with the common
    /// horizon those of the F-1 latent frames a pinned hypothesis generates.
    pub fn scored_steps(&self) -> usize {
        self.scored_steps
    }

    /// Chunk segments its cache kept before this chunk's writes.
    pub fn kept_chunks(&self) -> usize {
        self.kept_chunks
    }

    /// The candidate's cache (the predicted entries of its chunk included).
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }
}

/// Decoded imagined frames of a candidate, for verification.
#[derive(Debug, Clone, PartialEq)]
pub struct Imagined {
    /// ô_{t,1}: the first frame the model generated, one image per camera (for e_q).
    pub first: Vec<RgbImage>,
    /// ô_{t,H}: the frame at the scoring horizon, one image per camera (for p^_q).
    pub horizon: Vec<RgbImage>,
}

/// Which decoded frames of an imagined chunk the verification uses: (the first generated
/// frame, for e_q; the frame at the scoring horizon, for p^_q), as indices into the `n`
/// decoded frames of which the first `first_generated` reconstruct o_t.
///
/// With [`ScoreHorizon::Common`] an unpinned candidate (Continue, F latent frames) is judged
/// at the end of its first F-1 latent frames' frames: where a pinned hypothesis, which spends
/// latent frame 0 on o_t, ends. A pinned candidate, and every candidate with
/// [`ScoreHorizon::Full`], is judged at its last frame.
pub fn scored_frames(
    n: usize,
    first_generated: usize,
    pinned: bool,
    frames_per_chunk: usize,
    horizon: ScoreHorizon,
) -> (usize, usize) {
    let generated = n.saturating_sub(first_generated).max(1);
    let f = frames_per_chunk.max(1);
    let scored = match horizon {
        ScoreHorizon::Full => generated,
        ScoreHorizon::Common if pinned || f == 1 => generated,
        ScoreHorizon::Common => (generated * (f - 1) / f).max(1),
    };
    (first_generated, first_generated + scored - 1)
}

/// Rejects executed actions whose quantile-normalised value (the model's input, computed in
/// f32 by fare-wam) is not finite or lies outside `±bound`: a finite but huge value (1e38)
/// overflows the normalisation and would poison the cache with NaN. The error names the
/// wire field `observation.executed_actions.data[i]` with its step and channel.
pub fn check_executed_actions(
    run: &RunConfig,
    channel_names: &[String],
    executed: Executed<'_>,
    bound: f32,
) -> Result<()> {
    for (i, &x) in executed.data.iter().enumerate() {
        let ch = i % executed.channels.max(1);
        let Some(&c) = run.used_action_channel_ids.get(ch) else {
            return Err(EpisodeError::invalid(
                "observation.executed_actions.channels",
                format!(
                    "expected {} channels, got {}",
                    run.used_action_channel_ids.len(),
                    executed.channels
                ),
            ));
        };
        let (q01, q99) = (run.norm_q01[c], run.norm_q99[c]);
        // The same arithmetic as fare-wam's ActionCodec::normalize, in f32.
        let range = q99 - q01 + fare_wam::actions::QUANTILE_EPS;
        let norm = (x - q01) / range * 2.0 - 1.0;
        if !(norm.is_finite() && norm.abs() <= bound) {
            let name = channel_names.get(ch).map_or("?", String::as_str);
            return Err(EpisodeError::invalid(
                format!("observation.executed_actions.data[{i}]"),
                format!(
                    "step {}, channel {ch} ({name}): {x} normalises to {norm} with the model's \
                     quantiles (q01 {q01}, q99 {q99}); |normalised| must be <= {bound} \
                     (actions.max_normalized_abs)",
                    i / executed.channels.max(1)
                ),
            ));
        }
    }
    Ok(())
}

fn check_frames(got: usize, want: usize, what: &str) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(EpisodeError::Internal(format!(
            "{what}: expected {want} latent frames, the encoder gave {got}"
        )))
    }
}

impl EpisodeModel {
    /// A new episode: encodes the instruction. `history_capacity` is the number of chunks
    /// back a Prefix may still anchor at (it bounds the chunk records kept for replays).
    pub fn open(
        &self,
        instruction: &str,
        seed: u64,
        horizon: ScoreHorizon,
        history_capacity: usize,
    ) -> Result<Episode> {
        let cond = self.text.encode(instruction).map_err(|e| {
            EpisodeError::invalid("instruction", format!("the text encoder rejects it: {e}"))
        })?;
        let text = self
            .model
            .prepare_text(&cond, Some(&self.negative))
            .map_err(internal("text conditioning"))?;
        Ok(Episode {
            seed,
            horizon,
            text: Arc::new(text),
            cache: self
                .model
                .new_cache()
                .with_record_limit(self.record_limit(history_capacity)),
            stream: self.encoder.new_stream(),
            pending: None,
        })
    }

    /// Ingests one observation on a branch (the episode is not modified): `keyframes` are
    /// the frames captured since the last chunk (the initial frame alone before chunk 0),
    /// each one image per camera; `executed` what the robot executed of the chunk last sent
    /// (`None` exactly on the initial frame). The keyframes are encoded on a copy of the
    /// episode's VAE stream and cache construction writes them with the executed chunk, its
    /// pinned steps put back in front, on a snapshot of the cache.
    pub fn ingest(
        &self,
        ep: &Episode,
        keyframes: &[Vec<RgbImage>],
        executed: Option<Executed<'_>>,
    ) -> Result<Branch> {
        let current = keyframes
            .last()
            .ok_or_else(|| EpisodeError::invalid("observation.keyframes", "no keyframes"))?
            .clone();
        match (executed, &ep.pending) {
            (None, None) => {
                // The initial frame: a fresh stream, o_0 pinned by chunk 0.
                let mut stream = self.encoder.new_stream();
                let latent = self
                    .encoder
                    .encode(&mut stream, keyframes)
                    .map_err(internal("encoding the first observation"))?;
                check_frames(latent.dim(2).unwrap_or(0), 1, "first observation")?;
                Ok(Branch {
                    seed: ep.seed,
                    horizon: ep.horizon,
                    text: ep.text.clone(),
                    cache: ep.cache.clone(),
                    stream,
                    current,
                    initial: Some(latent.clone()),
                    last_real: latent,
                    restart: OnceLock::new(),
                })
            }
            (Some(executed), Some(sent)) => {
                let run = self.model.run_config();
                check_executed_actions(
                    run,
                    &self.channel_names,
                    executed,
                    self.max_normalized_abs,
                )?;
                let mut stream = ep.stream.clone();
                let real = self
                    .encoder
                    .encode(&mut stream, keyframes)
                    .map_err(internal("encoding the keyframes"))?;
                let f_real = real.dim(2).map_err(internal("real latents"))?;
                let want = run.frame_chunk_size - usize::from(sent.pinned);
                check_frames(f_real, want, "keyframes")?;
                // A pinned chunk's pinned steps were never sent; cache construction gets the
                // model's values for them in front of what the robot executed.
                let pinned_steps = if sent.pinned { run.action_per_frame } else { 0 };
                let mut data = sent.actions.data[..pinned_steps * sent.actions.channels].to_vec();
                data.extend_from_slice(executed.data);
                let executed =
                    ActionChunk::new(data, pinned_steps + executed.steps, executed.channels)
                        .map_err(|e| match e {
                            WamError::InvalidArgument { field, message } => EpisodeError::invalid(
                                format!("observation.executed_{field}"),
                                message,
                            ),
                            e => EpisodeError::Internal(e.to_string()),
                        })?;
                let mut cache = ep.cache.clone();
                self.model
                    .construct_cache(&mut cache, &ep.text, &real, &executed)
                    .map_err(internal("cache construction"))?;
                let last_real = real
                    .narrow(2, f_real - 1, 1)
                    .map_err(internal("last real latent"))?;
                Ok(Branch {
                    seed: ep.seed,
                    horizon: ep.horizon,
                    text: ep.text.clone(),
                    cache,
                    stream,
                    current,
                    initial: None,
                    last_real,
                    restart: OnceLock::new(),
                })
            }
            (None, Some(_)) => Err(EpisodeError::FailedPrecondition(
                "the session is past its initial frame: observations need executed_actions".into(),
            )),
            (Some(_), None) => Err(EpisodeError::FailedPrecondition(
                "the session has not started: the first observation is the initial frame".into(),
            )),
        }
    }

    /// o_t as the first frame of a restarted stream (chunk 0: the stream already starts at
    /// o_0), made once per branch.
    fn restart(&self, b: &Branch) -> Restart {
        if let Some(initial) = &b.initial {
            return Ok((initial.clone(), b.stream.clone()));
        }
        b.restart
            .get_or_init(|| {
                let mut stream = self.encoder.new_stream();
                let latent = self
                    .encoder
                    .encode(&mut stream, std::slice::from_ref(&b.current))
                    .map_err(internal("encoding o_t as a first frame"))?;
                Ok((latent, stream))
            })
            .clone()
    }

    /// The cache a revision generates on, with its pinned first frame and VAE stream.
    ///
    /// - `Continue`: the full branch cache;
    /// - `Prefix { anchor }`: the branch cache truncated to chunks `0..=anchor` (rebuilt by
    ///   replaying the chunk records where eviction made truncation inexact), then o_t pinned
    ///   at the position right after the kept prefix on a restarted stream;
    /// - `Reset`: an empty cache with o_t pinned the same way (the chunk-0 path).
    fn revised(
        &self,
        b: &Branch,
        revision: Revision,
    ) -> Result<(KvCache, Option<Tensor>, ObsStreamState)> {
        match revision {
            Revision::Continue => Ok((b.cache.clone(), b.initial.clone(), b.stream.clone())),
            Revision::Prefix { anchor: keep } => {
                let n = b.cache.num_chunks();
                if keep >= n {
                    return Err(EpisodeError::FailedPrecondition(format!(
                        "prefix anchor {keep} is not in the cache ({n} chunks)"
                    )));
                }
                let first = b.cache.first_record_chunk();
                let cache = if b.cache.truncation_is_exact(keep) && keep >= first {
                    let mut c = b.cache.clone();
                    c.truncate(keep).map_err(internal("truncation"))?;
                    c
                } else {
                    // Tokens of the kept prefix were evicted: rebuild it natively from the
                    // records kept (all of them while the episode is shorter than the record
                    // limit; else from the oldest kept, at its native positions).
                    if keep < first {
                        return Err(EpisodeError::FailedPrecondition(format!(
                            "prefix anchor {keep} is older than the records kept (from chunk \
                             {first} on; fare.history_capacity bounds them)"
                        )));
                    }
                    let records = &b.cache.records()[..=keep - first];
                    let mut c = b.cache.empty_at(first, records[0].frame_start);
                    for r in records {
                        self.model
                            .construct_cache(&mut c, &b.text, &r.latents, &r.executed)
                            .map_err(internal("prefix replay"))?;
                    }
                    c
                };
                let (latent, stream) = self.restart(b)?;
                Ok((cache, Some(latent), stream))
            }
            Revision::Reset => {
                let (latent, stream) = self.restart(b)?;
                let cache = self
                    .model
                    .new_cache()
                    .with_record_limit(b.cache.record_limit());
                Ok((cache, Some(latent), stream))
            }
        }
    }

    /// Generates one hypothesis from the branch under `revision`, with `noise`
    /// (see [`fare_wam::NoiseRng::for_chunk`]).
    pub fn generate(
        &self,
        b: &Branch,
        revision: Revision,
        noise: &mut NoiseRng,
    ) -> Result<Candidate> {
        let model = &self.model;
        let (mut cache, first, stream) = self.revised(b, revision)?;
        let kept_chunks = cache.num_chunks();
        let chunk_noise = model.sample_noise(noise).map_err(internal("noise"))?;
        let out = model
            .generate_chunk(
                &mut cache,
                &b.text,
                ChunkRequest {
                    first_frame: first.as_ref(),
                    noise: &chunk_noise,
                },
            )
            .map_err(internal("generation"))?;
        let pinned = first.is_some();
        let run = model.run_config();
        let pinned_steps = if pinned { run.action_per_frame } else { 0 };
        let robot_steps = out.actions.steps.saturating_sub(pinned_steps);
        let scored_steps = match b.horizon {
            ScoreHorizon::Full => robot_steps,
            ScoreHorizon::Common => {
                let common = run.frame_chunk_size.saturating_sub(1).max(1) * run.action_per_frame;
                robot_steps.min(common)
            }
        };
        Ok(Candidate {
            revision,
            actions: out.actions,
            pinned,
            pinned_steps,
            scored_steps,
            kept_chunks,
            cache,
            stream,
            pred_latents: out.pred_latents,
            decode_context: if pinned {
                None
            } else {
                Some(b.last_real.clone())
            },
            horizon: b.horizon,
            frames_per_chunk: run.frame_chunk_size,
        })
    }

    /// Decodes the candidate's imagined latents: ô_{t,1} and the frame at the scoring
    /// horizon. A pinned candidate decodes on a fresh decoder stream (its latent frame 0 is
    /// o_t as a first frame: one reconstruction frame, then four per generated latent frame);
    /// Continue seeded with the last real latent frame, as the continuation it was generated
    /// as.
    pub fn imagined_frames(&self, c: &Candidate) -> Result<Imagined> {
        let seed = match &c.decode_context {
            Some(ctx) => DecodeSeed::Context(ctx),
            None => DecodeSeed::Fresh,
        };
        let mut frames = self
            .encoder
            .decode(&c.pred_latents, seed)
            .map_err(internal("decoding imagined frames"))?;
        // A pinned candidate's first decoded frame reconstructs o_t itself.
        let first_generated = usize::from(c.pinned && c.decode_context.is_none());
        if frames.len() <= first_generated {
            return Err(EpisodeError::Internal(format!(
                "the decoder gave {} frames for the imagined chunk",
                frames.len()
            )));
        }
        let (first, horizon) = scored_frames(
            frames.len(),
            first_generated,
            c.pinned,
            c.frames_per_chunk,
            c.horizon,
        );
        let horizon = frames[horizon].clone();
        let first = frames.swap_remove(first);
        Ok(Imagined { first, horizon })
    }

    /// Makes the chosen candidate's cache and VAE stream the episode's; its chunk becomes the
    /// one awaiting the robot's report. The other candidates are dropped and leave no trace.
    pub fn commit(&self, ep: &mut Episode, c: Candidate) {
        ep.cache = c.cache;
        ep.stream = c.stream;
        ep.pending = Some(Pending {
            actions: c.actions,
            pinned: c.pinned,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hypotheses_are_scored_at_the_common_horizon() {
        // Decoded frames of a chunk with two latent frames and 4 frames per latent frame.
        // Continue decoded with context: 8 generated frames [g1..g8]; its common horizon is
        // g4 (the end of latent frame 1), its full horizon g8.
        assert_eq!(scored_frames(8, 0, false, 2, ScoreHorizon::Common), (0, 3));
        assert_eq!(scored_frames(8, 0, false, 2, ScoreHorizon::Full), (0, 7));
        // Prefix / Reset: o_t reconstructed, then g1..g4: both horizons are g4 (index 4),
        // e_q's frame is g1 (index 1), never the reconstruction of o_t.
        for h in [ScoreHorizon::Common, ScoreHorizon::Full] {
            assert_eq!(scored_frames(5, 1, true, 2, h), (1, 4));
        }
        // The same generated frame count from o_t for every hypothesis: g4.
        let (_, c) = scored_frames(8, 0, false, 2, ScoreHorizon::Common);
        let (_, p) = scored_frames(5, 1, true, 2, ScoreHorizon::Common);
        assert_eq!(c + 1, p);
        // Three latent frames per chunk: Continue 12 frames, common horizon g8.
        assert_eq!(scored_frames(12, 0, false, 3, ScoreHorizon::Common), (0, 7));
        // One latent frame per chunk: nothing to shorten.
        assert_eq!(scored_frames(4, 0, false, 1, ScoreHorizon::Common), (0, 3));
    }
}
