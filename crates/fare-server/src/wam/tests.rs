use super::*;
use crate::config::{HypothesisNoise, ServeArgs};

/// `config/tiny.toml` over the embedded default.
fn tiny_config() -> Config {
    Config::from_layers(
        Some(("tiny.toml", include_str!("../../../../config/tiny.toml"))),
        &ServeArgs::default(),
    )
    .unwrap()
}

fn spec(cfg: &Config, seed: u64) -> SessionSpec {
    SessionSpec {
        id: "t".into(),
        instruction: "put the red block on the green pad".into(),
        seed,
        goal: None,
        fare: cfg.fare.clone(),
    }
}

fn keyframe(info: &EngineInfo, v: u8) -> Keyframe {
    Keyframe {
        views: info
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| {
                RgbImage::from_fn(c.width, c.height, |x, y| {
                    image::Rgb([v, (x * 4) as u8, (y * 4 + i as u32 * 40) as u8])
                })
            })
            .collect(),
        capture_time_s: 0.0,
    }
}

/// An observation asking for what `next` says, views shaded `v`.
fn obs(info: &EngineInfo, next: NextObservation, v: u8) -> Observation {
    let channels = info.channels.len();
    Observation {
        keyframes: Arc::new(
            (0..next.keyframes)
                .map(|i| keyframe(info, v + i as u8))
                .collect(),
        ),
        executed_actions: (next.action_steps > 0).then(|| ActionChunk {
            data: vec![0.05; next.action_steps * channels],
            steps: next.action_steps,
            channels,
        }),
        robot_state: None,
        client_progress: None,
        expected_chunk_index: None,
    }
}

fn key(chunk_index: u64, hypothesis: HypothesisKind) -> NoiseKey {
    NoiseKey {
        chunk_index,
        hypothesis,
    }
}

fn warm_tiny() -> (Config, WamEngine) {
    let cfg = tiny_config();
    let e = WamEngine::new(&cfg, None).unwrap();
    e.warm_up().unwrap();
    (cfg, e)
}

/// Runs `n` Continue chunks; returns the session.
fn run_continue(e: &WamEngine, s: &mut WamSession, from: u64, n: u64) {
    for k in from..from + n {
        let next = e.next_observation(s);
        let b = Arc::new(e.ingest(s, &obs(e.info(), next, 10 + k as u8)).unwrap());
        let c = e
            .generate(&b, Revision::Continue, key(k, HypothesisKind::Continue))
            .unwrap();
        e.commit(s, b, c).unwrap();
    }
}

#[test]
fn chunk_zero_is_pinned_and_later_chunks_are_full() {
    let (cfg, e) = warm_tiny();
    let info = e.info().clone();
    let mut s = e.open_session(&spec(&cfg, 1)).unwrap();
    assert_eq!(e.next_observation(&s), NextObservation::INITIAL);
    assert_eq!(e.cache_stats(&s).chunks, 0);
    let b = Arc::new(
        e.ingest(&s, &obs(&info, NextObservation::INITIAL, 0))
            .unwrap(),
    );
    let c = e
        .generate(&b, Revision::Continue, key(0, HypothesisKind::Continue))
        .unwrap();
    // Tiny: 2 latent frames x 4 actions; the pinned frame's 4 steps are left out.
    let sum = e.summary(&c).clone();
    assert_eq!((sum.pinned_steps, sum.actions.steps), (4, 4));
    assert_eq!(sum.actions.channels, 16);
    assert!(sum.actions.data.iter().all(|v| v.is_finite()));
    assert_eq!(sum.kept_chunks, 0);
    let stats = e.commit(&mut s, b, c).unwrap();
    assert_eq!(stats.chunks, 1);
    // After a pinned chunk: one latent frame of keyframes (4) and of actions (4).
    let next = e.next_observation(&s);
    assert_eq!(
        next,
        NextObservation {
            keyframes: 4,
            action_steps: 4
        }
    );
    assert_eq!(info.next_after(true), next);
    let b = Arc::new(e.ingest(&s, &obs(&info, next, 1)).unwrap());
    assert_eq!(b.cache().num_chunks(), 1);
    // Cache construction wrote the pinned frame plus one real latent frame.
    assert_eq!(b.cache().frame_st_id(), 2);
    assert_eq!(b.cache().records()[0].executed.steps, 8);
    // The session itself is untouched by ingest.
    assert_eq!(s.cache().num_chunks(), 0);
    let c = e
        .generate(&b, Revision::Continue, key(1, HypothesisKind::Continue))
        .unwrap();
    let sum = e.summary(&c).clone();
    assert_eq!(
        (sum.pinned_steps, sum.actions.steps, sum.kept_chunks),
        (0, 8, 1)
    );
    e.commit(&mut s, b, c).unwrap();
    assert_eq!(
        e.next_observation(&s),
        NextObservation {
            keyframes: 8,
            action_steps: 8
        }
    );
    assert_eq!(e.cache_stats(&s).chunks, 2);
    assert!(e.cache_stats(&s).bytes > 0);
    // A wrong keyframe count never reaches the VAE unnoticed.
    let bad = obs(
        &info,
        NextObservation {
            keyframes: 4,
            action_steps: 8,
        },
        3,
    );
    assert!(matches!(e.ingest(&s, &bad), Err(EngineError::Internal(_))));
}

#[test]
fn huge_executed_actions_are_rejected_naming_the_field_and_change_nothing() {
    let (cfg, e) = warm_tiny();
    let info = e.info().clone();
    let mut s = e.open_session(&spec(&cfg, 4)).unwrap();
    run_continue(&e, &mut s, 0, 1);
    let next = e.next_observation(&s);
    let stats = e.cache_stats(&s);
    for (i, bad) in [(5usize, 1e38f32), (17, -1e38), (2, 100.0)] {
        let mut o = obs(&info, next, 30);
        o.executed_actions.as_mut().unwrap().data[i] = bad;
        match e.ingest(&s, &o) {
            Err(EngineError::Invalid(f)) => {
                assert_eq!(f.field, format!("observation.executed_actions.data[{i}]"));
                let (step, ch) = (i / 16, i % 16);
                assert!(
                    f.message
                        .starts_with(&format!("step {step}, channel {ch} (")),
                    "{}",
                    f.message
                );
                assert!(
                    f.message.contains("actions.max_normalized_abs"),
                    "{}",
                    f.message
                );
            }
            Err(other) => panic!("{other:?}"),
            Ok(_) => panic!("{bad} at data[{i}] was accepted"),
        }
    }
    assert_eq!(e.cache_stats(&s), stats);
    // In range (inside 10x the quantile span): accepted, and the session goes on finite.
    let mut o = obs(&info, next, 30);
    o.executed_actions.as_mut().unwrap().data[2] = 0.5;
    let b = Arc::new(e.ingest(&s, &o).unwrap());
    let c = e
        .generate(&b, Revision::Continue, key(1, HypothesisKind::Continue))
        .unwrap();
    assert!(c.summary.actions.data.iter().all(|v| v.is_finite()));
}

#[test]
fn hypotheses_branch_from_one_snapshot_and_are_deterministic() {
    let (cfg, e) = warm_tiny();
    let mut s = e.open_session(&spec(&cfg, 5)).unwrap();
    run_continue(&e, &mut s, 0, 3);
    let next = e.next_observation(&s);
    let b = Arc::new(e.ingest(&s, &obs(e.info(), next, 90)).unwrap());
    assert_eq!(b.cache().num_chunks(), 3);
    let cont = e
        .generate(&b, Revision::Continue, key(3, HypothesisKind::Continue))
        .unwrap();
    let prefix = e
        .generate(
            &b,
            Revision::Prefix { anchor: 0 },
            key(3, HypothesisKind::Prefix),
        )
        .unwrap();
    let reset = e
        .generate(&b, Revision::Reset, key(3, HypothesisKind::Reset))
        .unwrap();
    // The branch is shared and unchanged.
    assert_eq!(b.cache().num_chunks(), 3);
    assert_eq!(
        [
            cont.summary.kept_chunks,
            prefix.summary.kept_chunks,
            reset.summary.kept_chunks
        ],
        [3, 1, 0]
    );
    assert_eq!(
        [
            cont.summary.pinned_steps,
            prefix.summary.pinned_steps,
            reset.summary.pinned_steps
        ],
        [0, 4, 4]
    );
    assert_ne!(cont.summary.actions, reset.summary.actions);
    assert_ne!(prefix.summary.actions, reset.summary.actions);
    // Same branch, same key: the same chunk (commit-without-regeneration is exact).
    let again = e
        .generate(&b, Revision::Reset, key(3, HypothesisKind::Reset))
        .unwrap();
    assert_eq!(again.summary.actions, reset.summary.actions);
    // Imagined frames come at the layout's camera sizes.
    for c in [&cont, &prefix, &reset] {
        let v = e.imagined_views(c).unwrap();
        let sizes: Vec<(u32, u32)> = v.first.iter().map(|i| i.dimensions()).collect();
        assert_eq!(sizes, vec![(64, 64), (32, 32), (32, 32)]);
        assert_eq!(v.horizon.len(), 3);
    }
    // The common scoring horizon: m_q over the steps every hypothesis sends (the
    // pinned ones send one latent frame's steps, Continue two).
    assert_eq!(cont.summary.actions.steps, 8);
    assert_eq!(prefix.summary.actions.steps, 4);
    for c in [&cont, &prefix, &reset] {
        assert_eq!(c.summary.scored_steps, 4);
    }
    let scored = cont.summary.scored_actions();
    assert_eq!(scored.steps, 4);
    assert_eq!(
        scored.data[..],
        cont.summary.actions.data[..4 * scored.channels]
    );
    // Committing the Prefix: chunks 0..=0 kept, then the new pinned chunk.
    let stats = e.commit(&mut s, b, prefix).unwrap();
    assert_eq!(stats.chunks, 2);
    assert_eq!(e.next_observation(&s), e.info().next_after(true));
    // The episode goes on from the revised history, on the restarted VAE stream.
    let next = e.next_observation(&s);
    let b = Arc::new(e.ingest(&s, &obs(e.info(), next, 120)).unwrap());
    assert_eq!(b.cache().num_chunks(), 2);
    let c = e
        .generate(&b, Revision::Continue, key(4, HypothesisKind::Continue))
        .unwrap();
    assert_eq!(e.commit(&mut s, b, c).unwrap().chunks, 3);
    // An anchor beyond the history is a precondition failure, not a panic.
    let next = e.next_observation(&s);
    let b = e.ingest(&s, &obs(e.info(), next, 130)).unwrap();
    assert!(matches!(
        e.generate(
            &b,
            Revision::Prefix { anchor: 9 },
            key(5, HypothesisKind::Prefix)
        ),
        Err(EngineError::FailedPrecondition(_))
    ));
}

#[test]
fn same_seed_same_session_outputs() {
    let (cfg, e) = warm_tiny();
    let run = |seed| {
        let mut s = e.open_session(&spec(&cfg, seed)).unwrap();
        run_continue(&e, &mut s, 0, 2);
        let next = e.next_observation(&s);
        let b = e.ingest(&s, &obs(e.info(), next, 50)).unwrap();
        e.generate(&b, Revision::Continue, key(2, HypothesisKind::Continue))
            .unwrap()
            .summary
            .actions
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
}

#[test]
fn prefix_after_eviction_rebuilds_the_prefix_by_replay() {
    let (cfg, e) = warm_tiny();
    let mut s = e.open_session(&spec(&cfg, 2)).unwrap();
    // Tiny's cache holds 10 chunks' worth of tokens: 12 chunks evict the oldest.
    run_continue(&e, &mut s, 0, 12);
    let next = e.next_observation(&s);
    let b = e.ingest(&s, &obs(e.info(), next, 200)).unwrap();
    assert!(!b.cache().truncation_is_exact(1));
    let c = e
        .generate(
            &b,
            Revision::Prefix { anchor: 1 },
            key(12, HypothesisKind::Prefix),
        )
        .unwrap();
    assert_eq!(c.summary.kept_chunks, 2);
    assert_eq!(c.cache().num_chunks(), 2);
    assert!(c.summary.actions.data.iter().all(|v| v.is_finite()));
}

#[test]
fn chunk_records_are_bounded_by_what_prefix_can_use() {
    let (cfg, e) = warm_tiny();
    let mut sp = spec(&cfg, 6);
    sp.fare.history_capacity = 2;
    // Tiny's cache holds 10 chunks' worth of tokens: 2 + 10 records are kept.
    let limit = e.episode_model().unwrap().record_limit(2);
    assert_eq!(limit, 12);
    let mut s = e.open_session(&sp).unwrap();
    run_continue(&e, &mut s, 0, 15);
    // 15 chunks sent, 14 constructed (the last one awaits its observation).
    let c = s.cache();
    assert_eq!(c.num_chunks(), 14);
    assert_eq!(c.records().len(), limit);
    assert_eq!(c.first_record_chunk(), 14 - limit);
    // cache_chunks is what the cache holds (at most its window plus the chunk sent), not
    // the 15 chunks of the episode.
    let held = e.cache_stats(&s).chunks;
    assert_eq!(held, c.held_chunks() as u64);
    assert!((1..=11).contains(&held), "{held}");
    let next = e.next_observation(&s);
    let b = e.ingest(&s, &obs(e.info(), next, 77)).unwrap();
    assert_eq!(b.cache().records().len(), limit);
    // The oldest anchor the controller can still choose (history_capacity chunks back)
    // replays from the records kept, with finite actions.
    assert_eq!(b.cache().num_chunks(), 15);
    let anchor = 15 - 2;
    assert!(!b.cache().truncation_is_exact(anchor));
    let p = e
        .generate(
            &b,
            Revision::Prefix { anchor },
            key(15, HypothesisKind::Prefix),
        )
        .unwrap();
    assert_eq!(p.summary.kept_chunks, anchor as u64 + 1);
    assert!(p.summary.actions.data.iter().all(|v| v.is_finite()));
    // An anchor older than the records kept is a precondition failure.
    let first = b.cache().first_record_chunk();
    assert!(matches!(
        e.generate(
            &b,
            Revision::Prefix { anchor: first - 1 },
            key(15, HypothesisKind::Prefix)
        ),
        Err(EngineError::FailedPrecondition(_))
    ));
    // Committing the replayed prefix keeps the bound.
    e.commit(&mut s, Arc::new(b), p).unwrap();
    run_continue(&e, &mut s, 16, 3);
    assert!(s.cache().records().len() <= limit);
}

#[test]
fn shared_noise_keys_every_hypothesis_alike() {
    for h in [
        HypothesisKind::Continue,
        HypothesisKind::Prefix,
        HypothesisKind::Reset,
    ] {
        assert_eq!(
            NoiseKey::new(HypothesisNoise::Shared, 5, h),
            NoiseKey::new(HypothesisNoise::Shared, 5, HypothesisKind::Continue)
        );
        assert_eq!(
            NoiseKey::new(HypothesisNoise::PerHypothesis, 5, h).hypothesis,
            h
        );
    }
    // Continue's noise is the same under both policies (steps without recovery are
    // unchanged by the choice).
    assert_eq!(
        NoiseKey::new(HypothesisNoise::Shared, 5, HypothesisKind::Continue),
        NoiseKey::new(HypothesisNoise::PerHypothesis, 5, HypothesisKind::Continue)
    );
    assert_ne!(
        NoiseKey::new(HypothesisNoise::Shared, 5, HypothesisKind::Prefix),
        NoiseKey::new(HypothesisNoise::Shared, 6, HypothesisKind::Prefix)
    );
}

#[test]
fn a_missing_checkpoint_fails_at_construction_naming_the_key() {
    let text = include_str!("../../../../config/lingbot-va-robotwin.toml");
    let mut cfg = Config::from_layers(Some(("robotwin", text)), &ServeArgs::default()).unwrap();
    cfg.model.dir = "/nonexistent/lingbot-va".into();
    let e = WamEngine::new(&cfg, None).unwrap_err().to_string();
    assert!(e.starts_with("config key model.dir:"), "{e}");
    assert!(e.contains("/nonexistent/lingbot-va"), "{e}");
    // A run config the preset cannot take is named too.
    let mut cfg = tiny_config();
    cfg.model.run.attn_window = 1;
    let e = WamEngine::new(&cfg, None).unwrap_err().to_string();
    assert!(
        e.starts_with("config key model.run:") && e.contains("attn_window"),
        "{e}"
    );
}

#[test]
fn small_preset_engine_describes_the_model_before_loading() {
    let cfg = Config::embedded().unwrap();
    let e = WamEngine::new(&cfg, None).unwrap();
    let m = &e.info().model;
    assert_eq!((m.layers, m.width, m.heads), (4, 256, 2));
    assert_eq!(m.source, "preset:small");
    // 4 layers x K,V x (240 video + 32 action tokens) x 256 x 4 B x 2 rows (guidance 5).
    assert_eq!(m.kv_bytes_per_chunk, 4 * 2 * 272 * 256 * 4 * 2);
    // In bf16 the cache stores K/V in bf16: 2 B a value.
    let mut bf16 = Config::embedded().unwrap();
    bf16.model.dtype = fare_episode::Dtype::Bf16;
    let e16 = WamEngine::new(&bf16, None).unwrap();
    assert_eq!(
        e16.info().model.kv_bytes_per_chunk,
        4 * 2 * 272 * 256 * 2 * 2
    );
    assert!(matches!(
        e.open_session(&SessionSpec {
            id: "x".into(),
            instruction: "x".into(),
            seed: 0,
            goal: None,
            fare: cfg.fare.clone(),
        }),
        Err(EngineError::Unavailable(_))
    ));
}
