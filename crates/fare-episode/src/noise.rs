//! The noise of one generation: the episode's seed, the chunk index and a stream id per
//! hypothesis kind, through [`fare_wam::chunk_seed`]. Committing the chosen candidate equals
//! regenerating it, and no scheduling (speculation, concurrent sessions, hypothesis order)
//! changes an output.

use fare_controller::settings::HypothesisKind;
use fare_wam::NoiseRng;

/// The noise stream id of a hypothesis kind (pinned: recorded seeds depend on it).
pub fn noise_stream(kind: HypothesisKind) -> u64 {
    match kind {
        HypothesisKind::Continue => 1,
        HypothesisKind::Prefix => 2,
        HypothesisKind::Reset => 3,
    }
}

/// The noise of `kind`'s generation at chunk `chunk_index` of the episode seeded `seed`.
pub fn noise_rng(seed: u64, chunk_index: u64, kind: HypothesisKind) -> NoiseRng {
    NoiseRng::for_chunk(seed, chunk_index, noise_stream(kind))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_pinned_and_distinct() {
        let kinds = [
            HypothesisKind::Continue,
            HypothesisKind::Prefix,
            HypothesisKind::Reset,
        ];
        assert_eq!(kinds.map(noise_stream), [1, 2, 3]);
        let draw = |kind| noise_rng(7, 4, kind).normal(8);
        assert_eq!(draw(HypothesisKind::Prefix), draw(HypothesisKind::Prefix));
        assert_ne!(draw(HypothesisKind::Prefix), draw(HypothesisKind::Reset));
        assert_ne!(
            noise_rng(7, 4, HypothesisKind::Continue).normal(8),
            noise_rng(7, 5, HypothesisKind::Continue).normal(8)
        );
    }
}
