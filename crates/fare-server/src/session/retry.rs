//! Retries of a lost response: the digest of the observation that produced the chunk just
//! committed, and the answer to the same observation sent again (the stored response,
//! marked `replayed`) or to a different one (FAILED_PRECONDITION).

use fare_proto::domain::StepOutput;
use fare_proto::v1;

use crate::error::ServerError;
use crate::trace::ChunkTrace;

/// A session's last response, kept so that a lost response can be fetched again.
#[derive(Debug, Clone)]
pub(crate) struct LastResponse {
    /// SHA-256 of the observation ([`observation_digest`]).
    pub digest: [u8; 32],
    /// The response as sent.
    pub out: StepOutput,
}

/// SHA-256 over every field of a wire observation except `expected_chunk_index`, each
/// length-prefixed, so two observations have the same digest exactly when they carry the
/// same keyframes (views, encodings, bytes, capture times), executed actions, client
/// progress and robot state.
pub fn observation_digest(o: &v1::Observation) -> [u8; 32] {
    use sha2::{Digest, Sha256};
    fn chunk(h: &mut Sha256, a: &v1::ActionChunk) {
        h.update([1u8]);
        h.update(a.steps.to_le_bytes());
        h.update(a.channels.to_le_bytes());
        h.update((a.data.len() as u64).to_le_bytes());
        for x in &a.data {
            h.update(x.to_bits().to_le_bytes());
        }
    }
    let mut h = Sha256::new();
    h.update((o.keyframes.len() as u64).to_le_bytes());
    for k in &o.keyframes {
        h.update(k.capture_time_s.to_bits().to_le_bytes());
        h.update((k.views.len() as u64).to_le_bytes());
        for v in &k.views {
            h.update(v.width.to_le_bytes());
            h.update(v.height.to_le_bytes());
            h.update(v.encoding.to_le_bytes());
            h.update((v.data.len() as u64).to_le_bytes());
            h.update(&v.data);
        }
    }
    match &o.executed_actions {
        None => h.update([0u8]),
        Some(a) => chunk(&mut h, a),
    }
    match o.client_progress {
        None => h.update([0u8]),
        Some(p) => {
            h.update([1u8]);
            h.update(p.to_bits().to_le_bytes());
        }
    }
    // Appended last, and only when present, so digests of observations without it are as
    // before.
    if let Some(s) = &o.robot_state {
        chunk(&mut h, s);
    }
    h.finalize().into()
}

/// An observation whose `expected_chunk_index` names the chunk just committed (`last`):
/// with the same observation (same digest), that chunk's response again, marked `replayed`
/// (nothing is recomputed or committed); with a different one FAILED_PRECONDITION.
pub(super) async fn replay_last(
    raw: v1::Observation,
    last: LastResponse,
    id: &str,
    chunk_index: u64,
) -> Result<(StepOutput, Option<ChunkTrace>), ServerError> {
    let expected = last.out.chunk_index;
    let digest = tokio::task::spawn_blocking(move || observation_digest(&raw))
        .await
        .map_err(|e| ServerError::Internal(format!("digest task failed: {e}")))?;
    if digest != last.digest {
        return Err(ServerError::FailedPrecondition(format!(
            "observation.expected_chunk_index is {expected}, the chunk session {id} just \
             committed, but this observation differs from the one that produced it: a retry \
             must resend the same observation; the next one expects chunk {chunk_index}"
        )));
    }
    tracing::info!(session = %id, chunk = expected, "lost response sent again (replay)");
    let mut out = last.out;
    out.replayed = true;
    Ok((out, None))
}
