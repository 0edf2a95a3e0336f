//! The JSONL lines a trace is made of (`session`, `chunk`, `closed`) and the view references
//! they carry instead of pixels: camera, size, the SHA-256 of the raw RGB8 bytes, and the PNG
//! file when images are stored.

use fare_proto::domain::{ActionChunk, StepDecision, Timing};
use image::RgbImage;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::config::FareSettings;
use crate::engine::ProgressEstimate;

#[derive(Serialize)]
pub(super) struct ViewRef<'a> {
    pub(super) camera: &'a str,
    pub(super) height: u32,
    pub(super) width: u32,
    pub(super) sha256: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) file: Option<String>,
}

#[derive(Serialize)]
pub(super) struct KeyframeRef<'a> {
    pub(super) capture_time_s: f64,
    pub(super) views: Vec<ViewRef<'a>>,
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub(super) enum Line<'a> {
    Session {
        session_id: &'a str,
        unix_ms: u128,
        instruction: &'a str,
        seed: u64,
        cameras: &'a [String],
        fare: &'a FareSettings,
        goal: Option<KeyframeRef<'a>>,
    },
    Chunk {
        session_id: &'a str,
        unix_ms: u128,
        chunk_index: u64,
        keyframes: Vec<KeyframeRef<'a>>,
        executed_actions: &'a Option<ActionChunk>,
        #[serde(skip_serializing_if = "Option::is_none")]
        robot_state: &'a Option<ActionChunk>,
        client_progress: Option<f32>,
        progress: &'a ProgressEstimate,
        decision: &'a StepDecision,
        actions: &'a ActionChunk,
        timing: &'a Timing,
        cache_chunks: u64,
        cache_bytes: u64,
        #[serde(skip_serializing_if = "Option::is_none")]
        replay: Option<&'a serde_json::Value>,
    },
    Closed {
        session_id: &'a str,
        unix_ms: u128,
        reason: &'a str,
    },
}

pub(super) fn unix_ms() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis())
}

/// Hex SHA-256 of an image's raw RGB8 bytes (its identity in traces).
pub fn image_sha256(img: &RgbImage) -> String {
    let digest = Sha256::digest(img.as_raw());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}
