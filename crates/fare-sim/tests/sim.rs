//! fare-sim end to end: determinism, injected failures, success detection, the expert,
//! the dataset round trip.

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};

use fare_sim::dataset::{read_episode, read_meta, DatasetWriter, VIEW_TENSORS};
use fare_sim::failure::SlipMode;
use fare_sim::{
    run_expert, Cameras, Episode, EpisodeConfig, EventKind, FailureConfig, FailureKind,
    PerturbConfig, Phase, INSTRUCTION,
};

fn state_only(failures: FailureConfig) -> EpisodeConfig {
    EpisodeConfig {
        cameras: None,
        failures,
        ..Default::default()
    }
}

fn bench() -> EpisodeConfig {
    EpisodeConfig {
        cameras: Some(Cameras::bench()),
        ..Default::default()
    }
}

fn digest(ep: &Episode) -> u64 {
    let mut h = DefaultHasher::new();
    for frames in &ep.views {
        for f in frames {
            f.as_raw().hash(&mut h);
        }
    }
    for a in &ep.actions {
        a.to_bits().hash(&mut h);
    }
    for p in &ep.progress {
        p.to_bits().hash(&mut h);
    }
    h.finish()
}

fn failures_of(ep: &Episode) -> Vec<FailureKind> {
    ep.log.iter().filter_map(|e| e.kind.failure()).collect()
}

#[test]
fn episodes_are_deterministic_from_the_seed() {
    let cfg = bench();
    let a = run_expert(3, &cfg).unwrap();
    let b = run_expert(3, &cfg).unwrap();
    let c = run_expert(4, &cfg).unwrap();
    assert!(!a.views[0].is_empty());
    assert_eq!(digest(&a), digest(&b));
    assert_ne!(digest(&a), digest(&c));
    assert_eq!(a.log, b.log);
    // With failures too.
    let mix = EpisodeConfig {
        failures: FailureConfig::mix(),
        ..bench()
    };
    let (x, y) = (run_expert(9, &mix).unwrap(), run_expert(9, &mix).unwrap());
    assert_eq!(digest(&x), digest(&y));
    assert_eq!(x.log, y.log);
}

#[test]
fn the_expert_succeeds_in_nominal_episodes() {
    let cfg = state_only(FailureConfig::none());
    let mut ok = 0;
    let mut steps = Vec::new();
    for seed in 0..50 {
        let ep = run_expert(seed, &cfg).unwrap();
        if ep.success() {
            ok += 1;
            steps.push(ep.steps());
        }
        // Without failures Φ only grows (up to the jitter), through the release too.
        for (k, w) in ep.progress.windows(2).enumerate() {
            assert!(w[1] >= w[0] - 0.01, "seed {seed}, keyframe {k}: {w:?}");
        }
    }
    assert!(ok >= 49, "{ok} of 50 nominal episodes succeeded");
    let mean = steps.iter().sum::<usize>() as f32 / steps.len() as f32;
    assert!((64.0..600.0).contains(&mean), "mean steps {mean}");
}

#[test]
fn no_failure_happens_unless_configured() {
    let cfg = state_only(FailureConfig::none());
    for seed in 0..50 {
        let ep = run_expert(seed, &cfg).unwrap();
        assert!(failures_of(&ep).is_empty(), "seed {seed}: {:?}", ep.log);
    }
}

#[test]
fn each_failure_kind_happens_when_configured_and_only_it() {
    for kind in FailureKind::ALL {
        let cfg = state_only(FailureConfig::only(kind));
        let mut recovered = 0;
        for seed in 0..20 {
            let ep = run_expert(seed, &cfg).unwrap();
            let got = failures_of(&ep);
            assert_eq!(got, [kind], "{kind}, seed {seed}: {:?}", ep.log);
            let failure = ep.log.iter().find(|e| e.kind.failure().is_some()).unwrap();
            assert!(failure.step < ep.steps() as u64);
            // A failure sets the task back: the block is free right after it, and the
            // success (if any) comes later.
            let phase = ep.phase[failure.step as usize];
            assert!(
                matches!(phase, Phase::Reach | Phase::Grasp),
                "{kind}, seed {seed}: {phase:?}"
            );
            if let Some(s) = ep.success_step {
                assert!(s > failure.step);
                recovered += 1;
            }
        }
        // The closed-loop expert recovers from a single failure.
        assert!(
            recovered >= 18,
            "{kind}: the expert recovered {recovered} of 20"
        );
    }
}

#[test]
fn per_step_slips_and_the_mix() {
    let mut cfg = FailureConfig::none();
    cfg.slip.mode = SlipMode::PerStep;
    cfg.slip.probability = 0.1;
    let cfg = state_only(cfg);
    let slips = (0..20)
        .filter(|&s| failures_of(&run_expert(s, &cfg).unwrap()) == [FailureKind::Slip])
        .count();
    assert!(slips >= 15, "per-step slips at p = 0.1: {slips} of 20");

    let cfg = state_only(FailureConfig::mix());
    let mut seen = [0; 3];
    for seed in 0..40 {
        for k in failures_of(&run_expert(seed, &cfg).unwrap()) {
            seen[FailureKind::ALL.iter().position(|&x| x == k).unwrap()] += 1;
        }
    }
    for (k, n) in FailureKind::ALL.iter().zip(seen) {
        assert!((3..=30).contains(&n), "{k}: {n} of 40 at p = 1/3");
    }
}

#[test]
fn success_is_detected_and_ends_the_episode_at_a_chunk_boundary() {
    let cfg = bench();
    let ep = run_expert(5, &cfg).unwrap();
    let s = ep.success_step.expect("nominal episode succeeds") as usize;
    let events: Vec<_> = ep.log.iter().map(|e| (e.step, e.kind.clone())).collect();
    assert!(events.contains(&(s as u64, EventKind::Success)));
    assert_eq!(ep.phase[s], Phase::Done);
    assert!(ep.phase[..s].iter().all(|&p| p != Phase::Done));
    let t = ep.steps();
    assert!(cfg.chunk_boundary(t as u64), "{t} steps");
    assert!(t - s <= 2 * cfg.action_per_frame as usize);
    assert_eq!(ep.keyframes(), 1 + t / 4);
    assert_eq!(*ep.progress.last().unwrap(), 1.0);
    assert!(ep.progress[0] < 0.25);
    // The expert's actions are in the RoboTwin layout: grippers in [0, 1], unit quaternions.
    for row in ep.actions.chunks(16) {
        for g in [row[7], row[15]] {
            assert!((0.0..=1.0).contains(&g));
        }
        for q in [&row[3..7], &row[11..15]] {
            let n: f32 = q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-4);
        }
    }
    // The goal image is the solved scene.
    let sim = fare_sim::Sim::robotwin(5);
    let goal = sim.goal().render(&Cameras::bench().sizes());
    assert_eq!(goal[0].dimensions(), (64, 64));
}

#[test]
fn unsuccessful_episodes_end_at_max_steps() {
    let cfg = EpisodeConfig {
        max_steps: 40,
        ..state_only(FailureConfig::none())
    };
    let ep = run_expert(1, &cfg).unwrap();
    assert!(!ep.success());
    assert_eq!(ep.steps(), 40);
    let bad = EpisodeConfig {
        keyframe_every: 3,
        ..bench()
    };
    assert!(run_expert(1, &bad)
        .unwrap_err()
        .starts_with("keyframe_every"));
    let bad = EpisodeConfig {
        cameras: Some(Cameras {
            top: (0, 64),
            wrist: (32, 32),
        }),
        ..bench()
    };
    assert!(run_expert(1, &bad).unwrap_err().starts_with("cameras.top"));
}

#[test]
fn the_dataset_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let cfg = bench();
    let mut w = DatasetWriter::create(&out, INSTRUCTION, &cfg, 100).unwrap();
    let eps: Vec<Episode> = (100..102).map(|s| run_expert(s, &cfg).unwrap()).collect();
    for ep in &eps {
        w.add(ep).unwrap();
    }
    // Unsuccessful episodes are refused and change nothing.
    let short = run_expert(
        7,
        &EpisodeConfig {
            max_steps: 32,
            ..bench()
        },
    )
    .unwrap();
    let e = w.add(&short).unwrap_err().to_string();
    assert!(e.contains("successful episodes only"), "{e}");
    // A second dataset in the same place is refused.
    let e = DatasetWriter::create(&out, INSTRUCTION, &cfg, 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not empty"), "{e}");

    // The same episodes write the same bytes.
    let again = dir.path().join("again");
    let mut w2 = DatasetWriter::create(&again, INSTRUCTION, &cfg, 100).unwrap();
    for ep in &eps {
        w2.add(ep).unwrap();
    }
    for f in ["meta.json", "ep_00000.safetensors", "ep_00001.safetensors"] {
        let same = std::fs::read(out.join(f)).unwrap() == std::fs::read(again.join(f)).unwrap();
        assert!(same, "{f} differs between two writes of the same episodes");
    }

    let meta = read_meta(&out).unwrap();
    assert_eq!(meta.episodes.len(), 2);
    assert_eq!(meta.action_channels, 16);
    assert_eq!(meta.action_per_frame, 16);
    assert_eq!(meta.keyframe_every, 4);
    assert_eq!(meta.instruction, INSTRUCTION);
    assert_eq!(
        meta.cameras
            .iter()
            .map(|c| (c.name.as_str(), c.height, c.width))
            .collect::<Vec<_>>(),
        [
            ("cam_high", 64, 64),
            ("cam_left_wrist", 32, 32),
            ("cam_right_wrist", 32, 32)
        ]
    );
    assert_eq!(meta.fare_sim.version, env!("CARGO_PKG_VERSION"));
    assert_eq!(meta.fare_sim.attempted, 2);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta.json")).unwrap()).unwrap();
    for key in [
        "instruction",
        "cameras",
        "action_channels",
        "action_per_frame",
        "keyframe_every",
        "episodes",
        "fare_sim",
    ] {
        assert!(json.get(key).is_some(), "meta.json lacks {key}");
    }
    let e0 = &json["episodes"][0];
    for key in ["file", "steps", "keyframes", "success", "seed"] {
        assert!(e0.get(key).is_some(), "episode entry lacks {key}");
    }

    for (m, ep) in meta.episodes.iter().zip(&eps) {
        assert_eq!(m.seed, ep.seed);
        assert!(m.success);
        let (t, k) = (m.steps as usize, m.keyframes as usize);
        assert_eq!((t, k), (ep.steps(), ep.keyframes()));
        let d = read_episode(&out, m).unwrap();
        let sizes = [(64, 64), (32, 32), (32, 32)];
        for (i, ((shape, bytes), (h, w))) in d.views.iter().zip(sizes).enumerate() {
            assert_eq!(shape, &[k, h, w, 3], "{}", VIEW_TENSORS[i]);
            let want: Vec<u8> = ep.views[i]
                .iter()
                .flat_map(|f| f.as_raw().clone())
                .collect();
            assert!(bytes == &want, "{} bytes differ", VIEW_TENSORS[i]);
        }
        assert_eq!(d.actions_shape, [t, 16]);
        assert_eq!(d.actions, ep.actions);
        assert_eq!(d.phase.len(), t);
        assert_eq!(d.phase.last(), Some(&(Phase::Done as u8)));
        assert_eq!(d.progress, ep.progress);
        assert_eq!(d.info.seed, ep.seed);
        assert_eq!(d.info.success_step, ep.success_step);
        assert_eq!(d.info.events, ep.log);
        assert_eq!(d.info.format, "fare-sim/1");
    }
}

/// Writes one episode's keyframes as a contact sheet (one row per camera, every second
/// keyframe) for a look by eye:
/// `FARE_SIM_DUMP=/tmp/ep cargo test -p fare-sim --test sim -- --ignored dump_episode`.
#[test]
#[ignore = "writes files; run by hand"]
fn dump_episode() {
    let dir = std::path::PathBuf::from(
        std::env::var("FARE_SIM_DUMP").unwrap_or_else(|_| "sim-episode".into()),
    );
    std::fs::create_dir_all(&dir).unwrap();
    for (name, failures) in [
        ("nominal", FailureConfig::none()),
        ("grasp_miss", FailureConfig::only(FailureKind::GraspMiss)),
        ("slip", FailureConfig::only(FailureKind::Slip)),
        (
            "release_nudge",
            FailureConfig::only(FailureKind::ReleaseNudge),
        ),
    ] {
        let ep = run_expert(
            2,
            &EpisodeConfig {
                failures,
                ..bench()
            },
        )
        .unwrap();
        let picks: Vec<usize> = (0..ep.keyframes()).step_by(2).collect();
        let (cw, ch) = (66u32, 66u32);
        let mut sheet = image::RgbImage::from_pixel(
            cw * picks.len() as u32,
            ch * 3,
            image::Rgb([255, 255, 255]),
        );
        for (col, &k) in picks.iter().enumerate() {
            for (row, frames) in ep.views.iter().enumerate() {
                image::imageops::replace(
                    &mut sheet,
                    &frames[k],
                    i64::from(col as u32 * cw),
                    i64::from(row as u32 * ch),
                );
            }
        }
        sheet.save(dir.join(format!("{name}.png"))).unwrap();
        println!("{name}: {} steps, log {:?}", ep.steps(), ep.log);
    }
}

#[test]
fn displaced_starts_happen_at_the_configured_fraction_and_the_expert_still_succeeds() {
    let home = state_only(FailureConfig::none());
    let half = EpisodeConfig {
        displaced_start: 0.5,
        ..state_only(FailureConfig::none())
    };
    let all = EpisodeConfig {
        displaced_start: 1.0,
        ..state_only(FailureConfig::none())
    };
    let mut displaced = 0;
    for seed in 0..40 {
        let h = run_expert(seed, &home).unwrap();
        assert!(!h.displaced_start, "seed {seed}: displaced with fraction 0");
        let a = run_expert(seed, &all).unwrap();
        assert!(
            a.displaced_start,
            "seed {seed}: not displaced with fraction 1"
        );
        assert!(
            a.success(),
            "seed {seed}: the expert fails from a displaced start"
        );
        // The first executed pose is not the home start's; the scene is the same seed's
        // (checked below: at 0.5 an undisplaced episode is the home one, step for step).
        assert_ne!(a.actions[..16], h.actions[..16], "seed {seed}");
        let b = run_expert(seed, &half).unwrap();
        if b.displaced_start {
            displaced += 1;
            assert_eq!(b.actions, a.actions, "seed {seed}: same draw, same episode");
        } else {
            assert_eq!(b.actions, h.actions, "seed {seed}: home start changed");
        }
    }
    assert!(
        (10..=30).contains(&displaced),
        "{displaced} of 40 displaced at 0.5"
    );
    let bad = EpisodeConfig {
        displaced_start: 1.5,
        ..state_only(FailureConfig::none())
    };
    let err = run_expert(0, &bad).unwrap_err();
    assert!(err.contains("displaced_start"), "{err}");
}

#[test]
fn pushes_move_the_arm_off_course_and_the_expert_corrects() {
    let home = state_only(FailureConfig::none());
    let pushed = |fraction| EpisodeConfig {
        perturb: PerturbConfig {
            fraction,
            ..Default::default()
        },
        ..state_only(FailureConfig::none())
    };
    let (half, all) = (pushed(0.5), pushed(1.0));
    let mut n_half = 0;
    for seed in 0..30 {
        let h = run_expert(seed, &home).unwrap();
        assert!(h.pushes.is_empty(), "seed {seed}: pushed with fraction 0");
        let a = run_expert(seed, &all).unwrap();
        assert!(a.success(), "seed {seed}: the expert fails after a push");
        let (lo, hi) = (
            PerturbConfig::default().pushes[0],
            PerturbConfig::default().pushes[1],
        );
        assert!(
            a.pushes.len() <= hi as usize,
            "seed {seed}: {} pushes",
            a.pushes.len()
        );
        if a.pushes.len() >= lo as usize {
            // Until the first push the episode is the unpushed one, step for step; the
            // pushed step moves the arm by the push's velocity on top of the expert.
            let p = a.pushes[0];
            let t0 = p.step as usize * 16;
            assert_eq!(a.actions[..t0], h.actions[..t0], "seed {seed}");
            assert_ne!(
                a.actions[t0..t0 + 16],
                h.actions[t0..t0 + 16],
                "seed {seed}"
            );
            let speed = p.velocity_m[0].hypot(p.velocity_m[1]);
            let cfg = PerturbConfig::default();
            assert!(
                (cfg.speed_m[0] - 1e-6..=cfg.speed_m[1] + 1e-6).contains(&speed),
                "seed {seed}: speed {speed}"
            );
            assert!((cfg.steps[0]..=cfg.steps[1]).contains(&(p.steps as u32)));
            for w in a.pushes.windows(2) {
                assert!(w[1].step >= w[0].step + w[0].steps, "overlapping pushes");
            }
        }
        let b = run_expert(seed, &half).unwrap();
        if b.pushes.is_empty() {
            assert_eq!(
                b.actions, h.actions,
                "seed {seed}: an unpushed episode changed"
            );
        } else {
            n_half += 1;
            assert_eq!(b.actions, a.actions, "seed {seed}: same draw, same episode");
        }
    }
    assert!((6..=24).contains(&n_half), "{n_half} of 30 pushed at 0.5");
    for (bad, field) in [
        (
            PerturbConfig {
                fraction: 2.0,
                ..Default::default()
            },
            "perturb.fraction",
        ),
        (
            PerturbConfig {
                steps: [5, 2],
                ..Default::default()
            },
            "perturb.steps",
        ),
        (
            PerturbConfig {
                speed_m: [0.0, 0.02],
                ..Default::default()
            },
            "perturb.speed_m",
        ),
    ] {
        let cfg = EpisodeConfig {
            perturb: bad,
            ..state_only(FailureConfig::none())
        };
        let err = run_expert(0, &cfg).unwrap_err();
        assert!(err.starts_with(field), "{err}");
    }
}

#[test]
fn pushes_are_recorded_in_the_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let cfg = EpisodeConfig {
        perturb: PerturbConfig {
            fraction: 1.0,
            ..Default::default()
        },
        ..bench()
    };
    let mut w = DatasetWriter::create(&out, INSTRUCTION, &cfg, 3).unwrap();
    let ep = (3..40)
        .map(|s| run_expert(s, &cfg).unwrap())
        .find(|e| e.success() && !e.pushes.is_empty())
        .expect("a pushed, successful episode");
    w.add(&ep).unwrap();
    let meta = read_meta(&out).unwrap();
    let d = read_episode(&out, &meta.episodes[0]).unwrap();
    assert_eq!(d.info.pushes, ep.pushes);
}
