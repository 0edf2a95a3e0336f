//! Episode-level scenarios driven by scripted fakes, on anchor retrieval: the no-anchor
//! path, the `r_min` and `tau_v` boundaries, the bounded history, the maximum over views,
//! `beta_t` at the last chunk and the search after a committed Prefix.

use crate::common::*;
use fare_controller::CandidateStatus::*;
use fare_controller::{Controller, FareConfig, Plan, Revision, TriggerCause};

/// No progress above epsilon_p ever: beta does not exist, so there is no Prefix.
#[test]
fn no_anchor_path() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    d.nominal(0.2, Some(0.0));
    let cfg = d.cfg.clone();
    let plan = d
        .ctl
        .begin_step(input(moving(), obs(&cfg, 0.2), Some(0.01)))
        .unwrap();
    assert_eq!(
        plan.action,
        Plan::Verify(vec![Revision::Continue, Revision::Reset])
    );
    d.ctl
        .submit_hypotheses(results(
            &cfg,
            0.2,
            &[Revision::Continue, Revision::Reset],
            |r| match r {
                Revision::Reset => Outcome::new(0.4, 0.0, 0.05),
                _ => Outcome::new(0.1, 0.0, 0.05),
            },
        ))
        .unwrap();
    let r = d.ctl.commit().unwrap();
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, None);
    assert_eq!(a.anchor, None);
    assert!(a.candidates.iter().all(|c| c.status == NoProgressBoundary));
    assert_eq!(r.choice, Revision::Reset);
    // Reset: history emptied, the new chunk is position 0; P kept by default.
    assert_eq!(r.after.cache_chunks, 1);
    assert_eq!(d.ctl.history_len(), 0);
    let r = d.nominal(0.2, Some(0.5));
    assert_eq!(r.cache_chunks, 1);
    assert_eq!(d.ctl.history_len(), 1);
}

/// Progress only in the last chunk: beta = t - 1 is too recent for r_min = 2.
#[test]
fn anchor_too_recent_gives_no_prefix_and_r_min_boundary() {
    // p: 0.0 then 0.5 at chunk 1, then stall. At step 4: beta = 1, 4 - 1 = 3 >= 2.
    // At step 3 (s = 1 only) nothing triggers; make it trigger with N_s = 1.
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    let mut d = Driver::new(cfg.clone(), 0.1);
    d.nominal(0.2, Some(0.5)); // step 1: chunk 0 p = 0.5
    let r = d.nominal(0.2, Some(0.0)); // step 2: s = 1 -> trigger; beta = 0, 2 - 0 = 2 >= r_min
    assert!(r.triggered);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, Some(0));
    assert_eq!(a.anchor, Some(0), "distance exactly r_min is allowed");
    assert_eq!(a.candidates[1].status, AfterProgressBoundary);

    // r_min = 3: the same situation has no admissible anchor.
    cfg.anchor.r_min = 3;
    let mut d = Driver::new(cfg, 0.1);
    d.nominal(0.2, Some(0.5));
    let r = d.nominal(0.2, Some(0.0));
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.anchor, None);
    assert_eq!(a.candidates[0].status, TooRecent);
    assert_eq!(
        r.hypotheses_requested,
        vec![Revision::Continue, Revision::Reset]
    );
}

/// tau_v is inclusive: d = tau_v keeps the candidate, d just above drops it.
#[test]
fn tau_v_boundary_in_the_controller() {
    let run = |tau_v: f64| {
        let mut cfg = FareConfig::default();
        cfg.trigger.n_s = 1;
        cfg.anchor.tau_v = tau_v;
        cfg.anchor.reference_observations = 1;
        let mut d = Driver::new(cfg, 0.0);
        d.nominal(0.25, Some(0.5)); // o_1 = 0.25
        d.nominal(0.5, Some(0.0)) // o_2 = 0.5: d_0 = 0.0625 exactly
    };
    let r = run(0.0625);
    assert_eq!(r.anchor.as_ref().unwrap().anchor, Some(0));
    assert_eq!(
        r.anchor.as_ref().unwrap().candidates[0].distance,
        Some(0.0625)
    );
    let r = run(0.0624);
    assert_eq!(r.anchor.as_ref().unwrap().anchor, None);
    assert_eq!(
        r.anchor.as_ref().unwrap().candidates[0].status,
        TooDissimilar
    );
}

/// The history keeps at most `history_capacity` chunks; older ones cannot be anchors.
#[test]
fn history_is_bounded() {
    let mut cfg = small_config();
    cfg.observation.history_capacity = 4;
    cfg.trigger.n_k = 1000; // only the final stall may trigger
    let mut d = Driver::new(cfg, 0.1);
    let first = d.ctl.memory_bytes();
    for i in 0..20 {
        d.nominal(0.2, Some(if i % 2 == 0 { 0.5 } else { 0.1 }));
        assert!(d.ctl.history_len() <= 4);
    }
    assert_eq!(d.ctl.history_len(), 4);
    // 4 history observations + 2 recent ones of 2 * (4x3x3) + (4x3x3) floats.
    let per_obs = 3 * 4 * 3 * 3 * std::mem::size_of::<f32>();
    assert_eq!(d.ctl.memory_bytes(), 6 * per_obs);
    assert!(first < d.ctl.memory_bytes());
    // A trigger now only lists retained chunks as candidates.
    let r = d.nominal(0.2, Some(0.0));
    let r = if r.triggered {
        r
    } else {
        d.nominal(0.2, Some(0.0))
    };
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.candidates.len(), 4);
    assert!(a
        .candidates
        .iter()
        .all(|c| c.position >= a.current_position - 4));
}

/// Views: d_i is the maximum over views, so one mismatching camera drops a candidate.
#[test]
fn anchor_distance_is_max_over_views() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1;
    cfg.anchor.reference_observations = 1;
    let mut ctl = started_at(&cfg, 0.5);
    let s = |c: &mut Controller, o, p| {
        c.step_with(input(moving(), o, Some(p)), |req| {
            results(&cfg, 0.5, req, same(NEUTRAL))
        })
        .unwrap()
    };
    // o_1: wrist camera far off (d = 0.3^2 = 0.09), others equal to the later reference.
    s(&mut ctl, obs_per_view(&cfg, &[0.5, 0.5, 0.8]), 0.5);
    // o_2: all views match within 0.1 (d = 0.01).
    s(&mut ctl, obs_per_view(&cfg, &[0.6, 0.5, 0.5]), 0.5);
    let r = s(&mut ctl, obs(&cfg, 0.5), 0.0);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.beta, Some(1));
    assert_eq!(a.candidates[0].status, TooDissimilar);
    close(a.candidates[0].distance.unwrap(), 0.09);
    assert_eq!(a.candidates[1].status, Chosen);
    close(a.candidates[1].distance.unwrap(), 0.01);
    assert_eq!(a.candidates[2].status, AfterProgressBoundary);
    assert_eq!(a.anchor, Some(1));
}

/// `beta_t = t - 1`: the latest chunk made progress (`p > epsilon_p`) yet `P` stays within
/// `epsilon_p` of the peak, so `k` triggers. The boundary is the last chunk, which is too
/// recent for `r_min = 2`; the anchor comes from the older chunks.
#[test]
fn beta_is_the_last_chunk_when_it_progressed() {
    let mut d = Driver::new(FareConfig::default(), 0.1);
    // p_0 = 0.9: P = 0.9. Then p = 0.05 (> eps) three times: P = 0.905, 0.90975, 0.914263,
    // each within eps of the peak: k = 1, 2, 3, s = 0.
    let steps = [(0.25, 0.9), (0.5, 0.05), (0.625, 0.05), (0.625, 0.05)];
    let mut last = None;
    for (o, p) in steps {
        last = Some(d.nominal(o, Some(p)));
    }
    let r = last.unwrap();
    assert_eq!(r.step, 4);
    assert!(r.triggered);
    assert_eq!(r.trigger_causes, vec![TriggerCause::PeakStall]);
    assert_eq!((r.stagnation_steps, r.peak_stall_steps), (0, 3));
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.current_position, 4);
    assert_eq!(a.beta, Some(3), "beta_t = t - 1");
    // ō = (0.625 + 0.625) / 2; d = 0.140625, 0.015625, 0, (too recent).
    assert_eq!(a.statuses(), [TooDissimilar, Outranked, Chosen, TooRecent]);
    close(a.candidates[0].distance.unwrap(), 0.140625);
    close(a.candidates[1].distance.unwrap(), 0.015625);
    assert_eq!(a.candidates[2].distance, Some(0.0));
    assert_eq!(a.candidates[3].distance, None);
    assert_eq!(a.anchor, Some(2));
}

/// After a committed Prefix the anchor search runs over cache positions: the kept prefix
/// `0..=i*` and the chunks generated since, whose positions restart at `i* + 1`; the
/// discarded suffix is gone, and `r_min` counts retained chunks.
#[test]
fn anchor_search_after_a_committed_prefix() {
    let mut d = Driver::new(FareConfig::default(), 0.5);
    let prefix_wins = |q: &Revision| match q {
        Revision::Prefix { .. } => Outcome::new(0.9, 0.0, 0.05),
        _ => NEUTRAL,
    };
    // (o_{i+1}, p_i) for chunks 0..=2: progress, progress, stall.
    d.nominal(0.5, Some(0.5));
    d.nominal(0.625, Some(0.5));
    d.nominal(0.75, Some(0.0));
    // Step 4: s = 2. ō = (0.75 + 0.625) / 2 = 0.6875: d_0 = 0.03515625, d_1 = 0.00390625.
    let r = d.step(moving(), 0.625, Some(0.0), prefix_wins);
    assert!(r.triggered);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(
        (a.beta, a.anchor, a.current_position),
        (Some(1), Some(1), 4)
    );
    assert_eq!(r.choice, Revision::Prefix { anchor: 1 });
    assert_eq!(r.after.cache_chunks, 3);
    assert_eq!(d.ctl.history_len(), 2);

    // Step 5: the chunk generated at step 4 is cache position 2; s = 3 triggers again.
    let r = d.step(moving(), 0.625, Some(0.0), prefix_wins);
    assert!(r.triggered);
    assert_eq!(r.cache_chunks, 3);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.current_position, 3);
    let seen: Vec<(usize, u64)> = a.candidates.iter().map(|c| (c.position, c.step)).collect();
    assert_eq!(
        seen,
        vec![(0, 0), (1, 1), (2, 4)],
        "positions 2 and 3 of steps 2, 3 are gone"
    );
    assert_eq!(a.beta, Some(1));
    // ō = (0.625 + 0.625) / 2: d_0 = 0.015625, d_1 = 0 (3 - 1 = 2 >= r_min in positions).
    assert_eq!(a.statuses(), [Outranked, Chosen, AfterProgressBoundary]);
    close(a.candidates[0].distance.unwrap(), 0.015625);
    assert_eq!(a.anchor, Some(1));
    assert_eq!(r.after.cache_chunks, 3);

    // Progress in the chunk after the revision moves beta onto its new position.
    let r = d.nominal(0.625, Some(0.5)); // step 6: position 2 (step 5) progressed
    assert!(!r.triggered);
    d.nominal(0.625, Some(0.0));
    let r = d.step(moving(), 0.625, Some(0.0), prefix_wins); // step 8: s = 2
    assert!(r.triggered);
    let a = r.anchor.as_ref().unwrap();
    assert_eq!(a.current_position, 5);
    assert_eq!(a.beta, Some(2));
    assert_eq!(a.anchor, Some(2), "equal distances: the more recent");
}
