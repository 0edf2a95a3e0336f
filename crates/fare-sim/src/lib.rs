//! fare-sim: the smallest honest stand-in for RoboTwin. A deterministic two-arm
//! pick-and-place simulator (pure: no async, no tensors) with
//!
//! - [`world`]: the scene (a red block, a green pad, one or two end effectors), the
//!   16-channel RoboTwin action layout, kinematics and grasping, the task's ground truth
//!   (phase, progress Φ, success) and the goal scene;
//! - [`render`]: the three views (top camera over the workspace, one wrist camera per
//!   arm) at configurable sizes;
//! - [`failure`]: execution failures injected by seeded configuration (missed grasps,
//!   slips, nudges on release) and the episode log;
//! - [`expert`]: a scripted, noisy expert;
//! - [`episode`]: expert episodes at LingBot-VA's keyframe cadence;
//! - [`dataset`]: the on-disk training dataset of successful episodes.
//!
//! Everything is deterministic from the episode seed.

pub mod dataset;
pub mod episode;
pub mod expert;
pub mod failure;
pub mod render;
pub mod world;

pub use episode::{
    run_expert, Episode, EpisodeConfig, PerturbConfig, Push, DISPLACED_START, INSTRUCTION,
};
pub use expert::{Expert, ExpertConfig};
pub use failure::{Event, EventKind, FailureConfig, FailureKind};
pub use render::Cameras;
pub use world::{hop, integrate, robotwin_arms, ArmChannels, Phase, Sim};
