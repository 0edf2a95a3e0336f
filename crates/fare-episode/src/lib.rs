//! One LingBot-VA episode: fare-wam's transformer and KV cache with fare-encoders' Wan2.2 VAE
//! (streaming) and instruction encoder, driven chunk by chunk. No I/O, no server: `fare
//! serve` adapts it to its engine boundary; a benchmark or a tool can drive it directly.
//!
//! # State
//! An [`Episode`] holds the committed text conditioning, the KV cache (the constructed chunks
//! plus the predicted entries of the chunk last sent), the committed VAE stream, and the one
//! record of the chunk last sent (its full action chunk, and whether it was pinned).
//!
//! # One step (docs/design/spec.md §4)
//! 1. [`EpisodeModel::ingest`] → [`Branch`]:
//!    - **initial frame** (chunk 0): o_0 is encoded as the first frame of a fresh VAE stream,
//!      to be pinned as latent frame 0 of chunk 0 (action frame 0 pinned to zeros);
//!    - **chunk boundary** (chunk n ≥ 1): the keyframes captured while chunk n−1 ran are
//!      encoded on the episode's stream (on a copy: nothing is committed yet), and cache
//!      construction writes them with the executed actions on a snapshot of the cache.
//! 2. [`EpisodeModel::generate`] → [`Candidate`], once per hypothesis, all from the one branch
//!    ([`fare_controller::Revision`]):
//!    - `Continue`: the full branch cache;
//!    - `Prefix { anchor }`: the branch cache truncated to chunks `0..=anchor` (replayed from
//!      the chunk records where eviction made truncation inexact), then o_t, encoded as the
//!      first frame of a **restarted** VAE stream, pinned as latent frame 0 of the new chunk
//!      at the position right after the kept prefix (native positions are preserved);
//!    - `Reset`: an empty cache with o_t pinned the same way at frame 0 (the chunk-0 path).
//! 3. [`EpisodeModel::imagined_frames`]: ô_{t,1} and the frame at the scoring horizon, for
//!    verification.
//! 4. [`EpisodeModel::commit`]: the chosen candidate's cache and VAE stream become the
//!    episode's; the losers are dropped and leave no trace.
//!
//! # Noise
//! The caller hands each generation its [`fare_wam::NoiseRng`], made by [`noise_rng`] from
//! the episode's seed, the chunk index and the hypothesis kind's stream id
//! ([`noise_stream`]), so committing the chosen candidate equals regenerating it and no
//! scheduling (speculation, concurrent sessions, hypothesis order) changes an output.
//!
//! # Scoring horizon
//! With [`ScoreHorizon::Common`] a candidate's [`Candidate::scored_steps`] and its imagined
//! horizon frame ([`scored_frames`]) cover what every hypothesis generates (F−1 latent frames
//! after o_t), so Continue is not judged further out than Prefix and Reset.
//!
//! # Pinned chunks and the robot
//! A pinned chunk's latent frame 0 is the current observation and its first
//! `action_per_frame` action steps are pinned to zero in the model's normalised space: they
//! are no actions for the robot (their robot-unit values are the quantile mid-range). The
//! robot gets [`Candidate::robot_actions`], executes them and reports them
//! ([`Executed`]); cache construction puts the pinned steps back in front, as the
//! reference's client does (it skips latent frame 0's actions of the first chunk and hands
//! the model's whole chunk to cache construction). The observation after a pinned chunk
//! carries `(frame_chunk_size − 1) · 4` keyframes (RoboTwin: 4).
//!
//! # Verification frames
//! A candidate's imagined latents are decoded for verification: a pinned candidate's on a
//! fresh decoder stream (its latent frame 0 is o_t encoded as a first frame, so it decodes as
//! one reconstruction frame, then four frames per generated latent frame); Continue's
//! seeded with the last real latent frame (`DecodeSeed::Context`), so it decodes as the
//! continuation it was generated as. ô_{t,1} is the first decoded frame that the model
//! generated (for a pinned candidate the one after the o_t reconstruction), ô_{t,H} the last.

pub mod config;
pub mod episode;
pub mod error;
pub mod model;
pub mod noise;

pub use config::{ModelConfig, ModelSource, PRESETS};
pub use episode::{
    check_executed_actions, scored_frames, Branch, CacheStats, Candidate, Episode, Executed,
    Imagined,
};
pub use error::{EpisodeError, Result};
pub use fare_controller::{Revision, ScoreHorizon};
pub use model::{device, EpisodeModel, ModelSpec, Weights, NEGATIVE_PROMPT, TEXT_CACHE_ENTRIES};
pub use noise::{noise_rng, noise_stream};

// The vocabulary a server needs of the model's crates, so that it reaches them through this
// crate only: the number format, the chunk procedure's settings and their errors, the
// transformer's sizes, the cache and the noise stream a generation draws from, and the
// cameras' layout on the latent canvas.
pub use fare_encoders::observation::{CameraLayout, CanvasError, CanvasInput};
pub use fare_wam::{Dtype, KvCache, NoiseRng, Preset, RunConfig, WamError, WanConfig};

/// The cameras' layout `kind` (`robotwin` or `side_by_side`) of the views `cameras` on the
/// latent canvas of `run` (see [`CameraLayout::for_canvas`]; Wan2.2's VAE compresses space by
/// 16).
pub fn canvas_layout(
    kind: &str,
    cameras: Vec<String>,
    run: &RunConfig,
) -> std::result::Result<CameraLayout, CanvasError> {
    CameraLayout::for_canvas(
        kind,
        cameras,
        run.lat_h,
        run.lat_w,
        fare_encoders::observation::WAN22_SPATIAL_FACTOR,
    )
}
