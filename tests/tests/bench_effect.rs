//! `fare bench-effect` on the committed bench checkpoint: a short closed-loop run through the
//! real server (in-process, over gRPC) with injected failures. Checks the JSON's keys, that
//! the same seeds give the same outcomes, that FaRe off never records a recovery, and that
//! the variant without a trigger does recover (so the comparison exercises recovery).

use fare_cli::bench_effect::{self, report, BenchEffectArgs, ProgressSource, Variant};

fn args(out: Option<std::path::PathBuf>) -> BenchEffectArgs {
    BenchEffectArgs {
        episodes: 2,
        variants: vec![Variant::Base, Variant::NoTrigger],
        failures: bench_effect::parse_failures("mix").unwrap(),
        progress: ProgressSource::Oracle,
        json: true,
        out,
        model_dir: None,
        seed: 3,
        max_chunks: 4,
        trace_dir: None,
        fare: Vec::new(),
        without_robot_state: false,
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
        assert!(e.seed >= 3 && e.seed < 5, "seeds from --seed");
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
