//! `fare-lab bench-effect` on the committed bench checkpoint: a short closed-loop run through the
//! real server (in-process, over gRPC) with injected failures. Checks the JSON's keys, that
//! the same seeds give the same outcomes, that FaRe off never records a recovery, and that
//! the variant without a trigger does recover (so the comparison exercises recovery).

use fare_lab::bench_effect::{self, report, BenchEffectArgs, ProgressSource, Variant};

fn args(out: Option<std::path::PathBuf>) -> BenchEffectArgs {
    BenchEffectArgs {
        episodes: 2,
        variants: vec![Variant::Base, Variant::NoTrigger],
        failures: bench_effect::parse_failures("mix").unwrap(),
        progress: ProgressSource::Oracle,
        grm_model: None,
        progress_url: None,
        json: true,
        out,
        model_dir: None,
        seed: 1003,
        max_steps: bench_effect::DEFAULT_MAX_STEPS,
        max_chunks: Some(4),
        trace_dir: None,
        fare: Vec::new(),
        without_robot_state: false,
        label_hypotheses: false,
        jobs: 2,
        progress_bars: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_run_is_deterministic_and_base_never_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let a = args(Some(dir.path().to_owned()));
    let first = bench_effect::run_episodes(&a).await.unwrap();
    let second = bench_effect::run_episodes(&a).await.unwrap();
    assert_eq!(first.episodes.len(), 4);
    let outcomes = |r: &bench_effect::Run| -> Vec<_> {
        r.episodes
            .iter()
            .map(bench_effect::EpisodeRecord::outcome)
            .collect()
    };
    assert_eq!(
        outcomes(&first),
        outcomes(&second),
        "same seeds, same outcomes"
    );
    for e in &first.episodes {
        assert!(e.seed >= 1003 && e.seed < 1005, "seeds from --seed");
        assert!(e.chunks >= 1 && e.chunks <= 4, "{e:?}");
        if e.variant == "base" {
            assert_eq!(e.recoveries, 0, "FaRe off recovered: {e:?}");
            assert!(e.recovery_steps.is_empty());
        } else {
            // Without the trigger every decision step after the first recovers.
            assert_eq!(
                e.recovery_steps.len(),
                e.chunks - 1,
                "no_trigger recovers at every step: {e:?}"
            );
            assert!(e.recovery_steps.iter().all(|r| r.1 == "always"));
        }
    }
    let rep = report::Report::new(&a, &first);
    report::write_all(dir.path(), &rep, &first.episodes).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("results.json")).unwrap())
            .unwrap();
    assert_eq!(json["episodes"], 2);
    assert_eq!(json["progress"], "oracle");
    for v in ["base", "no_trigger"] {
        let s = &json["variants"][v];
        for k in [
            "success_rate",
            "ci95",
            "recoveries_per_episode",
            "chosen",
            "triggers",
            "deferrals",
            "chunk_ms_p50",
            "chunk_ms_p95",
            "model_ms_per_episode",
        ] {
            assert!(!s[k].is_null(), "variants.{v}.{k} missing: {s}");
        }
        let ci = s["ci95"].as_array().unwrap();
        let r = s["success_rate"].as_f64().unwrap();
        assert!(ci[0].as_f64().unwrap() <= r && r <= ci[1].as_f64().unwrap());
    }
    assert_eq!(json["variants"]["base"]["recoveries_per_episode"], 0.0);
    assert!(json["paired"]["no_trigger"]["diff"].is_number());
    assert!(json["paired"]["no_trigger"]["ci95"].is_array());
    assert!(json["paired"].get("base").is_none());
    let md = std::fs::read_to_string(dir.path().join("results.md")).unwrap();
    assert!(
        md.contains("| base |") && md.contains("| no_trigger |"),
        "{md}"
    );
    let png = image::open(dir.path().join("success.png")).unwrap();
    assert!(png.width() >= 480 && png.height() == 360);
    let lines = std::fs::read_to_string(dir.path().join("episodes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forcing_the_chosen_hypothesis_reproduces_the_episode() {
    // Without a trigger the first recovery is at chunk 1; with two chunks the episode ends
    // right after it, so the forced run of the hypothesis the variant chose is that episode.
    let a = BenchEffectArgs {
        variants: vec![Variant::Base, Variant::NoTrigger],
        max_chunks: Some(2),
        label_hypotheses: true,
        // p_t and p̂ from the learned progress model, served in-process over HTTP
        progress: ProgressSource::Grm,
        ..args(None)
    };
    let run = bench_effect::run_episodes(&a).await.unwrap();
    assert_eq!(run.episodes.len(), 4);
    for e in &run.episodes {
        if e.variant == "base" {
            assert!(e.label.is_none(), "FaRe off has nothing to label: {e:?}");
            continue;
        }
        let l = e.label.as_ref().expect("a recovered episode is labelled");
        assert_eq!(l.chunk, 1, "{l:?}");
        assert!(
            l.consistent(),
            "every forced run recovered at chunk 1: {l:?}"
        );
        assert_eq!(l.forced.len(), 3);
        assert_eq!(l.forced["continue"].committed, "continue");
        assert_eq!(l.forced["reset"].committed, "reset");
        assert!(["prefix", "continue"].contains(&l.forced["prefix"].committed.as_str()));
        let same = &l.forced[&l.chosen];
        assert_eq!(same.committed, l.chosen);
        assert_eq!(
            (same.success, same.final_phi),
            (e.success, e.final_phi),
            "the forced run of the chosen hypothesis is the variant's episode: {l:?} vs {e:?}"
        );
    }
    let rep = report::Report::new(&a, &run);
    let labels = rep.variants["no_trigger"].labels.as_ref().unwrap();
    assert_eq!((labels.episodes, labels.inconsistent), (2, 0));
    assert!(rep.variants["base"].labels.is_none());
    assert!(report::markdown(&rep).contains("Counterfactual labels"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_horizon_is_a_step_budget_and_training_seeds_are_refused() {
    // A budget that ends the episode in the middle of a chunk: every variant stops at
    // exactly that many executed steps (or at success before it).
    let a = BenchEffectArgs {
        episodes: 1,
        max_steps: 40,
        max_chunks: None,
        ..args(None)
    };
    let run = bench_effect::run_episodes(&a).await.unwrap();
    assert_eq!(run.episodes.len(), 2);
    for e in &run.episodes {
        assert!(e.steps <= 40, "{e:?}");
        if !e.success {
            assert_eq!(e.steps, 40, "the budget ends the episode: {e:?}");
        }
    }
    let rep = report::Report::new(&a, &run);
    assert_eq!((rep.max_steps, rep.seed_role.as_str()), (40, "evaluation"));
    // The committed model records its training seeds: a run on them is refused before any
    // episode runs, and so is one that mixes evaluation and calibration seeds.
    let trained = bench_effect::training_seeds(&bench_effect::default_model_dir())
        .unwrap()
        .expect("the committed bench model records its training seeds");
    assert!(trained
        .iter()
        .all(|[_, b]| *b < bench_effect::EVALUATION_SEEDS.start));
    for (seed, episodes, want) in [
        (trained[0][0], 2, "were training seeds"),
        (1990, 20, "span the evaluation and calibration"),
    ] {
        let bad = BenchEffectArgs {
            seed,
            episodes,
            ..args(None)
        };
        let e = format!("{:#}", bench_effect::run_episodes(&bad).await.unwrap_err());
        assert!(e.contains(want), "{e}");
    }
}

#[test]
fn progress_data_labels_every_frame_and_progress_eval_reads_it() {
    use fare_lab::grm::{self, ProgressEvalArgs};
    use fare_lab::progress_data::{self, ProgressDataArgs};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("data");
    let a = ProgressDataArgs {
        out: out.clone(),
        model_dir: None,
        seed: 1010,
        expert_episodes: 1,
        policy_episodes: 1,
        failure_share: 1.0,
        revise_chance: 1.0,
        max_steps: 96,
    };
    progress_data::run(&a).unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta.json")).unwrap()).unwrap();
    let frames: Vec<serde_json::Value> = std::fs::read_to_string(out.join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let bytes = std::fs::metadata(out.join("frames.bin")).unwrap().len();
    assert_eq!(meta["frame_bytes"], 64 * 64 * 3 + 2 * 32 * 32 * 3);
    assert_eq!(bytes, frames.len() as u64 * 18432, "one record per frame");
    assert_eq!(meta["frames"], frames.len());
    // Both sources, and imagined frames of forced revisions (revise_chance 1: every chunk
    // after the first commits a Prefix or a Reset), each labelled with a Φ in [0, 1].
    for f in &frames {
        let phi = f["phi"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&phi), "{f}");
        let r = f["reference"].as_u64().unwrap() as usize;
        assert_eq!(
            frames[r]["step"], 0,
            "the reference is the episode's first frame"
        );
        assert_eq!(frames[r]["episode"], f["episode"]);
    }
    assert!(frames.iter().any(|f| f["source"] == "expert"));
    let imagined: Vec<_> = frames.iter().filter(|f| f["kind"] == "imagined").collect();
    assert!(imagined.len() >= 2, "{}", imagined.len());
    assert!(imagined
        .iter()
        .skip(1)
        .all(|f| f["revision"] == "prefix" || f["revision"] == "reset"));
    let hops: Vec<serde_json::Value> = std::fs::read_to_string(out.join("hops.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for h in &hops {
        let (b, af) = (
            h["before"].as_u64().unwrap() as usize,
            h["after"].as_u64().unwrap() as usize,
        );
        assert!(b < af && af < frames.len(), "{h}");
        let want = fare_sim::hop(
            frames[b]["phi"].as_f64().unwrap() as f32,
            frames[af]["phi"].as_f64().unwrap() as f32,
        );
        assert!(
            (h["true_hop"].as_f64().unwrap() as f32 - want).abs() < 1e-6,
            "{h}"
        );
        assert_eq!(frames[af]["kind"], h["kind"]);
    }
    // The committed progress model scores it: both kinds, finite numbers.
    let rep = grm::eval(&ProgressEvalArgs {
        data: out.clone(),
        model: None,
        json: false,
    })
    .unwrap();
    for k in ["real", "imagined"] {
        let g = &rep.groups[k];
        assert!(
            g.hops > 0 && g.pearson_r.is_finite() && g.mae.is_finite(),
            "{k}: {g:?}"
        );
    }
    assert!(grm::table(&rep).contains("| imagined |"));
    // Training seeds are refused.
    let train = dir.path().join("train");
    progress_data::run(&ProgressDataArgs {
        out: train.clone(),
        seed: 0,
        policy_episodes: 0,
        ..a
    })
    .unwrap();
    let e = grm::eval(&ProgressEvalArgs {
        data: train,
        model: None,
        json: false,
    })
    .unwrap_err();
    assert!(format!("{e:#}").contains("training seeds"), "{e:#}");
}
