//! FaRe steps through the actor: the speculative Continue runs before progress returns, and
//! the recovery path generates, verifies and commits the chosen hypothesis.

use std::collections::HashMap;
use std::sync::Arc;

use fare_controller::Revision;
use fare_proto::domain::{HypothesisKind, StepOutput};
use tokio::time::Instant;

use super::{gated_session, observation, rig_with, settings, Rig};
use crate::engine::EngineInfo;
use crate::testing::ScriptedProgressFactory;

#[tokio::test]
async fn continue_is_generated_before_progress_returns() {
    let gate = Arc::new(tokio::sync::Semaphore::new(0));
    let (r, id, info) = gated_session(settings(), gate.clone()).await;
    let m = r.manager.clone();
    let (id2, info2) = (id.clone(), info.clone());
    let step = tokio::spawn(async move {
        m.step(&id2, observation(&info2, 1, 2, Some(0.5)), Instant::now())
            .await
    });
    // Generation 1 was chunk 0; generation 2 (chunk 1's Continue) starts while the
    // progress estimate is still held by the gate.
    r.engine.wait_generations(2).await;
    assert!(!step.is_finished());
    assert_eq!(r.manager.get(&id).unwrap().status().next_chunk_index, 1);
    gate.add_permits(1);
    let out = step.await.unwrap().unwrap();
    assert_eq!(out.chunk_index, 1);
    assert_eq!(out.decision.progress, Some(0.5));
    let log = r.engine.log();
    let g = log.iter().position(|l| l == "generate 1 continue").unwrap();
    let c = log.iter().position(|l| l == "commit 1 continue").unwrap();
    assert!(g < c);
    // Exactly one generation for chunk 1: the speculative one was used.
    assert_eq!(
        log.iter().filter(|l| l.starts_with("generate 1 ")).count(),
        1
    );
}

/// A rig whose scripted p^ makes Prefix win a recovery, with session `seed` stepped
/// through `progress` (chunk k's observation has pixel value 10 + k): the outputs.
async fn recovering_session(
    seed: u64,
    progress: &[Option<f32>],
) -> (Rig, String, EngineInfo, Vec<StepOutput>) {
    let imagined = HashMap::from([
        (HypothesisKind::Continue, 0.0),
        (HypothesisKind::Prefix, 0.6),
        (HypothesisKind::Reset, 0.3),
    ]);
    let r = rig_with(
        settings(),
        ScriptedProgressFactory {
            imagined,
            ..Default::default()
        },
        None,
    );
    let id = r.open(seed).await;
    let info = r.engine.info_clone();
    let mut outs = Vec::new();
    for (k, p) in progress.iter().enumerate() {
        let obs = observation(&info, k as u64, 10 + k as u8, *p);
        outs.push(r.step(&id, obs).await.unwrap());
    }
    (r, id, info, outs)
}

#[tokio::test]
async fn the_recovery_path_commits_the_chosen_hypothesis() {
    // Progress: good, good, then stagnating (<= epsilon_p = 0.03) twice (N_s = 2).
    let progress = [None, Some(0.3), Some(0.2), Some(0.0), Some(0.01)];
    let (r, id, info, outs) = recovering_session(4, &progress).await;
    for o in &outs[..4] {
        assert!(!o.decision.triggered());
        assert_eq!(o.decision.choice(), Revision::Continue);
    }
    let last = &outs[4];
    assert!(last.decision.triggered());
    let w = fare_proto::v1::DecisionRecord::from(&last.decision);
    let kinds: Vec<_> = w.hypotheses.iter().map(|h| h.hypothesis()).collect();
    use fare_proto::v1::Hypothesis as H;
    assert_eq!(kinds, [H::Continue, H::Prefix, H::Reset]);
    // Anchor = 4 - 1 - r_min(2) = 1: chunks 0..=1 kept, plus this chunk.
    assert_eq!(last.decision.choice(), Revision::Prefix { anchor: 1 });
    assert_eq!(w.anchor, Some(1));
    assert_eq!(w.hypotheses[1].kept_chunks, 2);
    assert_eq!(last.cache_chunks, 3);
    assert_eq!(r.manager.get(&id).unwrap().status().cache.chunks, 3);
    assert_eq!(r.manager.get(&id).unwrap().status().interventions, 1);
    let log = r.engine.log();
    for h in ["continue", "prefix", "reset"] {
        assert!(log.contains(&format!("generate 4 {h}")), "{log:?}");
        assert!(log.contains(&format!("decode {h}")), "{log:?}");
    }
    assert!(log.contains(&"commit 4 prefix".to_owned()));
    assert!(!log.contains(&"commit 4 continue".to_owned()));
    // The committed Prefix is what the next step builds on.
    let next = r
        .step(&id, observation(&info, 5, 20, Some(0.5)))
        .await
        .unwrap();
    assert_eq!(next.cache_chunks, 4);
}

/// A step that fails while a generation it started still runs (at the recovery of chunk 4
/// the Prefix fails and the Reset is held): the failure is answered at once, but the step
/// stays admitted until the held Reset is done, and the session then steps on.
#[tokio::test]
async fn no_generation_outlives_its_step() {
    // Stagnating at chunk 3, so chunk 4 recovers (as above).
    let (r, id, info, _) = recovering_session(6, &[None, Some(0.3), Some(0.2), Some(0.0)]).await;
    assert_eq!(r.pool.admitted(), 0);
    let release = r.engine.hold_generate_once(4, HypothesisKind::Reset);
    r.engine.fail_generate_once(4, HypothesisKind::Prefix);
    let e = r
        .step(&id, observation(&info, 4, 14, Some(0.01)))
        .await
        .unwrap_err();
    assert!(e.to_string().contains("injected failure"), "{e}");
    // Answered, and still admitted: the held Reset belongs to the failed step.
    assert_eq!(r.pool.admitted(), 1);
    assert!(!r.engine.log().contains(&"generated 4 reset".to_owned()));
    release.send(()).unwrap();
    // The step after it starts only once the held generation is done.
    let out = r
        .step(&id, observation(&info, 4, 14, Some(0.01)))
        .await
        .unwrap();
    assert_eq!(out.chunk_index, 4);
    let log = r.engine.log();
    let held = log.iter().position(|l| l == "generated 4 reset").unwrap();
    let ingests: Vec<usize> = (0..log.len()).filter(|&i| log[i] == "ingest 4").collect();
    assert_eq!(ingests.len(), 2, "{log:?}");
    assert!(held < ingests[1], "{log:?}");
}
