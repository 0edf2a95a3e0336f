//! Failed, rejected and repeated steps: a bad request, an engine failure, a non-finite
//! chunk or a panic while the engine only read the session leaves the session as it was (a
//! panic while it was changing the state loses it, and says so); a lost response is sent
//! again without recomputing, which the observation digest decides.

use std::sync::Arc;

use fare_proto::domain::{HypothesisKind, StepOutput};

use super::{chunk, clean_episode, image, observation, rig, run_episode};
use crate::testing::{small_info, PanicAt};

#[tokio::test]
async fn a_bad_request_changes_nothing() {
    let want = clean_episode(5, 3).await;

    let r = rig();
    let id = r.open(5).await;
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 1).await;
    // A wrong view size on chunk 1.
    let mut bad = observation(&info, 1, 7, Some(0.2));
    bad.keyframes[2].views[1] = image(7, 10, 7);
    let e = r.step(&id, bad).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert_eq!(
        e.to_string(),
        "observation.keyframes[2].views[1].height: expected 8, got 7"
    );
    // An initial-frame observation where a chunk is expected.
    let e = r
        .step(&id, observation(&info, 0, 7, None))
        .await
        .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("observation.keyframes: expected 4 keyframes"),
        "{e}"
    );
    // A stale resume guard.
    let mut guarded = observation(&info, 1, 7, Some(0.2));
    guarded.expected_chunk_index = Some(5);
    let e = r.step(&id, guarded).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert_eq!(r.manager.get(&id).unwrap().status().next_chunk_index, 1);
    for k in 1..3u64 {
        let mut obs = observation(&info, k, (k * 7) as u8, Some(0.2));
        obs.expected_chunk_index = Some(k);
        got.push(r.step(&id, obs).await.unwrap());
    }
    for (a, b) in want.iter().zip(&got) {
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.cache_chunks, b.cache_chunks);
    }
}

#[tokio::test]
async fn a_retry_without_expected_chunk_index_never_commits_twice() {
    let want = clean_episode(6, 3).await;
    let r = rig();
    let id = r.open(6).await;
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 2).await;
    // The unary Step of chunk 1's observation, sent again (its response was lost): the
    // same chunk back, marked replayed, and the session still expects chunk 2.
    let again = r.step(&id, chunk(&info, 1)).await.unwrap();
    assert!(again.replayed, "{again:?}");
    assert_eq!(again.chunk_index, got[1].chunk_index);
    assert_eq!(again.actions, got[1].actions);
    assert_eq!(r.manager.get(&id).unwrap().status().next_chunk_index, 2);
    got.push(r.step(&id, chunk(&info, 2)).await.unwrap());
    for (a, b) in want.iter().zip(&got) {
        assert_eq!(a.actions, b.actions);
        assert!(!b.replayed);
    }
}

#[tokio::test]
async fn an_engine_failure_mid_step_leaves_the_session_as_it_was() {
    let want = clean_episode(9, 3).await;

    let r = rig();
    let id = r.open(9).await;
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 2).await;
    let before = r.manager.get(&id).unwrap().status();
    r.engine.fail_generate_once(2, HypothesisKind::Continue);
    let e = r
        .step(&id, observation(&info, 2, 14, Some(0.2)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.to_string().contains("injected failure"), "{e}");
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    got.push(
        r.step(&id, observation(&info, 2, 14, Some(0.2)))
            .await
            .unwrap(),
    );
    assert_eq!(want[2].actions, got[2].actions);
    assert_eq!(want[2].cache_chunks, got[2].cache_chunks);
}

#[tokio::test]
async fn a_failed_first_step_leaves_nothing_behind() {
    let want = clean_episode(9, 3).await;

    let r = rig();
    let id = r.open(9).await;
    let info = r.engine.info_clone();
    let before = r.manager.get(&id).unwrap().status();
    r.engine.fail_generate_once(0, HypothesisKind::Continue);
    let e = r
        .step(&id, observation(&info, 0, 10, None))
        .await
        .unwrap_err();
    assert!(e.to_string().contains("injected failure"), "{e}");
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    // The retry is chunk 0 again, and the episode is the clean one step for step.
    let got = run_episode(&r, &id, 3).await;
    for (w, g) in want.iter().zip(&got) {
        assert_eq!((w.chunk_index, &w.actions), (g.chunk_index, &g.actions));
        assert_eq!(w.decision, g.decision);
    }
}

/// A log buffer for a thread-local subscriber (the current-thread runtime runs the actor on
/// the test's thread).
#[derive(Clone, Default)]
struct LogBuf(Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for LogBuf {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl LogBuf {
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.0.lock().unwrap()).into_owned()
    }
}

/// The process-wide subscriber of this test binary: it enables nothing itself, but answers
/// "sometimes" for every callsite, so that no callsite's interest is ever cached as "never".
/// Without it, a callsite first hit on a thread with no subscriber while another thread
/// held a capturing one could be cached as "never" and skip that capture: tracing caches
/// interest per callsite across threads, and scoped subscribers come and go per test. That
/// made the log-capturing tests here flake (an empty capture, twice in many runs).
struct AskEveryTime;

impl tracing::Subscriber for AskEveryTime {
    fn register_callsite(
        &self,
        _: &'static tracing::Metadata<'static>,
    ) -> tracing::subscriber::Interest {
        tracing::subscriber::Interest::sometimes()
    }
    fn enabled(&self, _: &tracing::Metadata<'_>) -> bool {
        false
    }
    fn new_span(&self, _: &tracing::span::Attributes<'_>) -> tracing::span::Id {
        tracing::span::Id::from_u64(1)
    }
    fn record(&self, _: &tracing::span::Id, _: &tracing::span::Record<'_>) {}
    fn record_follows_from(&self, _: &tracing::span::Id, _: &tracing::span::Id) {}
    fn event(&self, _: &tracing::Event<'_>) {}
    fn enter(&self, _: &tracing::span::Id) {}
    fn exit(&self, _: &tracing::span::Id) {}
}

fn capture_logs() -> (LogBuf, tracing::subscriber::DefaultGuard) {
    static GLOBAL: std::sync::Once = std::sync::Once::new();
    GLOBAL.call_once(|| {
        // Fails only if something else set one first, which nothing in this binary does.
        let _ = tracing::subscriber::set_global_default(AskEveryTime);
    });
    let buf = LogBuf::default();
    let writer = buf.clone();
    let sub = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .with_max_level(tracing::Level::INFO)
        .finish();
    let guard = tracing::subscriber::set_default(sub);
    // Callsites registered before this subscriber existed get its answer too.
    tracing::callsite::rebuild_interest_cache();
    (buf, guard)
}

#[tokio::test]
async fn a_non_finite_chunk_is_never_sent_or_committed() {
    let want = clean_episode(21, 4).await;

    let (logs, _guard) = capture_logs();
    let r = rig();
    let id = r.open(21).await;
    let info = r.engine.info_clone();
    let mut got = run_episode(&r, &id, 2).await;
    let before = r.manager.get(&id).unwrap().status();
    r.engine.poison_generate_once(2, HypothesisKind::Continue);
    let e = r.step(&id, chunk(&info, 2)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.to_string().contains("non-finite action"), "{e}");
    // Nothing committed: same status, no commit for chunk 2 in the engine's log.
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    assert!(!r.engine.log().iter().any(|l| l.starts_with("commit 2 ")));
    // The failure is logged at ERROR (not debug), with the session and the reason.
    let text = logs.text();
    let line = text
        .lines()
        .find(|l| l.contains("step failed"))
        .unwrap_or_else(|| panic!("no 'step failed' line in {text:?}"));
    assert!(
        line.contains("ERROR") && line.contains("non-finite"),
        "{line}"
    );
    // The next step with good input works and is what a clean run gives.
    for k in 2..4 {
        got.push(r.step(&id, chunk(&info, k)).await.unwrap());
    }
    for (w, g) in want.iter().zip(&got) {
        assert_eq!(w.actions, g.actions);
        assert!(g.actions.data.iter().all(|v| v.is_finite()));
    }
    // A rejected request is logged at WARN.
    let e = r
        .step(&id, observation(&info, 0, 0, None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    let text = logs.text();
    assert!(
        text.lines()
            .any(|l| l.contains("WARN") && l.contains("step failed") && l.contains("keyframes")),
        "{text}"
    );
}

#[tokio::test]
async fn a_lost_response_is_sent_again_without_recomputing() {
    let r = rig();
    let id = r.open(31).await;
    let info = r.engine.info_clone();
    let obs = |k: u64, v: u8| {
        let mut o = observation(&info, k, v, Some(0.2));
        o.expected_chunk_index = Some(k);
        o
    };
    let mut outs = Vec::new();
    for k in 0..2 {
        outs.push(r.step(&id, obs(k, k as u8 * 7)).await.unwrap());
    }
    assert!(outs.iter().all(|o| !o.replayed));
    let log_before = r.engine.log();
    let status_before = r.manager.get(&id).unwrap().status();
    // The client lost chunk 1's response and sends the same observation again.
    let again = r.step(&id, obs(1, 7)).await.unwrap();
    assert!(again.replayed);
    assert_eq!(again.chunk_index, 1);
    assert_eq!(again.actions, outs[1].actions);
    assert_eq!(again.decision, outs[1].decision);
    // Nothing recomputed or committed.
    assert_eq!(r.engine.log(), log_before);
    assert_eq!(r.manager.get(&id).unwrap().status(), status_before);
    // Twice is fine too.
    assert!(r.step(&id, obs(1, 7)).await.unwrap().replayed);
    // The same index with a different observation: FAILED_PRECONDITION, nothing changes.
    let e = r.step(&id, obs(1, 8)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.to_string().contains("differs"), "{e}");
    let mut other_progress = obs(1, 7);
    other_progress.client_progress = Some(0.3);
    assert_eq!(
        r.step(&id, other_progress).await.unwrap_err().code(),
        tonic::Code::FailedPrecondition
    );
    // An older chunk is not kept: FAILED_PRECONDITION.
    assert_eq!(
        r.step(&id, obs(0, 0)).await.unwrap_err().code(),
        tonic::Code::FailedPrecondition
    );
    assert_eq!(r.manager.get(&id).unwrap().status(), status_before);
    // The episode goes on as if nothing happened.
    let next = r.step(&id, obs(2, 14)).await.unwrap();
    assert_eq!((next.chunk_index, next.replayed), (2, false));
    let want = clean_episode(31, 3).await;
    assert_eq!(want[2].actions, next.actions);
}

#[test]
fn the_observation_digest_covers_every_field_but_the_guard() {
    use crate::session::observation_digest;
    let info = small_info();
    let base = observation(&info, 1, 5, Some(0.1));
    let d = observation_digest(&base);
    let mut guarded = base.clone();
    guarded.expected_chunk_index = Some(3);
    assert_eq!(observation_digest(&guarded), d);
    let mut variants = Vec::new();
    let mut o = base.clone();
    o.keyframes[1].views[0].data[3] ^= 1;
    variants.push(o);
    let mut o = base.clone();
    o.keyframes[0].capture_time_s += 1.0;
    variants.push(o);
    let mut o = base.clone();
    o.executed_actions.as_mut().unwrap().data[0] = 0.5;
    variants.push(o);
    let mut o = base.clone();
    o.client_progress = None;
    variants.push(o);
    let mut o = base.clone();
    o.keyframes.pop();
    variants.push(o);
    let mut o = base.clone();
    o.robot_state = o.executed_actions.clone();
    variants.push(o.clone());
    o.robot_state.as_mut().unwrap().data[1] = 0.25;
    variants.push(o);
    for (i, v) in variants.iter().enumerate() {
        assert_ne!(observation_digest(v), d);
        for w in &variants[i + 1..] {
            assert_ne!(observation_digest(v), observation_digest(w));
        }
    }
}

/// A session of seed `seed` two chunks in, whose engine then panics in `stage` of chunk 2:
/// that step must fail as INTERNAL, naming the panic, and change nothing the session reports.
/// The rig, the session and the two chunks it got.
async fn a_step_that_panics(stage: PanicAt, seed: u64) -> (super::Rig, String, Vec<StepOutput>) {
    let r = rig();
    let id = r.open(seed).await;
    let info = r.engine.info_clone();
    let got = run_episode(&r, &id, 2).await;
    let before = r.manager.get(&id).unwrap().status();
    r.engine.panic_once(stage, 2);
    let e = r.step(&id, chunk(&info, 2)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.to_string().contains("an engine job panicked"), "{e}");
    assert_eq!(r.manager.get(&id).unwrap().status(), before);
    (r, id, got)
}

/// A panic in `Engine::ingest`, which only reads the session's engine state: the step fails
/// (INTERNAL), the state comes back from the pool job untouched, and the episode goes on as a
/// clean run does.
#[tokio::test]
async fn a_panic_in_ingest_fails_the_step_and_keeps_the_session() {
    let want = clean_episode(13, 4).await;
    let (r, id, mut got) = a_step_that_panics(PanicAt::Ingest, 13).await;
    let info = r.engine.info_clone();
    for k in 2..4 {
        got.push(r.step(&id, chunk(&info, k)).await.unwrap());
    }
    for (w, g) in want.iter().zip(&got) {
        assert_eq!(w.actions, g.actions);
    }
}

/// A panic in `Engine::commit`, after it began changing the state: that state cannot be
/// trusted and is not kept. The step fails, every later step says the state was lost, and
/// the session can still be closed.
#[tokio::test]
async fn a_panic_in_commit_loses_the_state_and_every_later_step_says_so() {
    let (r, id, _) = a_step_that_panics(PanicAt::Commit, 14).await;
    let info = r.engine.info_clone();
    for _ in 0..2 {
        let e = r.step(&id, chunk(&info, 2)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
        assert!(e.to_string().contains("engine state was lost"), "{e}");
    }
    assert!(!r.engine.log().iter().any(|l| l.starts_with("commit 2 ")));
    r.manager.close(&id, "test").unwrap();
    assert!(r.manager.get(&id).is_err());
}

/// A panic in the session's actor itself (here in its progress source, which the actor
/// polls on its own task, where the engine pool's guard does not reach): the step fails as
/// INTERNAL, the session is closed at once and its slot freed, and the server goes on
/// serving the other sessions.
#[tokio::test]
async fn a_panic_in_the_actor_closes_the_session_and_frees_its_slot() {
    let mut s = super::settings();
    s.max_sessions = 2;
    let progress = crate::testing::ScriptedProgressFactory {
        panic_on: Some(0.75),
        ..Default::default()
    };
    let r = super::rig_with(s, progress, None);
    let other = r.open(31).await;
    let id = r.open(32).await;
    let info = r.engine.info_clone();
    run_episode(&r, &id, 2).await;
    run_episode(&r, &other, 2).await;
    let full = r.manager.create(super::request(33)).await.unwrap_err();
    assert_eq!(full.code(), tonic::Code::ResourceExhausted);

    let e = r
        .step(&id, observation(&info, 2, 14, Some(0.75)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.to_string().contains("the step panicked"), "{e}");
    assert!(e.to_string().contains("the session is closed"), "{e}");
    assert_eq!(
        r.manager.get(&id).unwrap_err().code(),
        tonic::Code::NotFound
    );
    let again = r.step(&id, chunk(&info, 2)).await.unwrap_err();
    assert_eq!(again.code(), tonic::Code::NotFound);
    // Its slot is free, and the other session steps on.
    assert_eq!(r.manager.len(), 1);
    let third = r.open(33).await;
    r.step(&other, chunk(&info, 2)).await.unwrap();
    r.step(&third, chunk(&info, 0)).await.unwrap();
}
