//! The plot of a real recorded episode (the tiny model served in-process, driven by the
//! demo robot), checked against the trace it came from, and the errors on bad inputs.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use fare_proto::domain::HypothesisKind;
use image::RgbImage;
use plotters::style::RGBColor;

use super::style::hyp_color;
use super::*;

use fare_server::auth::ApiKeyAuth;
use fare_server::config::{Config, ServeArgs, TraceImages};
use fare_server::progress::ModelProgressFactory;
use fare_server::server::{self, ServerParts};
use fare_server::trace::{read_trace, JsonlTraceSink};
use fare_server::wam::WamEngine;

/// Records a real episode: the tiny random-weight model served in-process with a PNG
/// trace, driven by the demo robot (which stalls: its oracle progress stays ~0, and a
/// large tau_g lifts the grasp gate, so FaRe recovers). Returns the trace file.
async fn record_episode(dir: &Path, chunks: u32) -> PathBuf {
    let mut cfg = Config::from_layers(
        Some(("tiny.toml", include_str!("../../../../config/tiny.toml"))),
        &ServeArgs::default(),
    )
    .unwrap();
    cfg.server.bind = "127.0.0.1:0".parse().unwrap();
    cfg.server.shutdown_grace_s = 1;
    let engine = Arc::new(WamEngine::new(&cfg, None).unwrap());
    let progress = Arc::new(ModelProgressFactory::from_config(&cfg).unwrap());
    let sink = Arc::new(JsonlTraceSink::new(dir, TraceImages::Png).unwrap());
    let running = server::start(
        engine,
        ServerParts {
            config: cfg,
            progress,
            controllers: None,
            auth: ApiKeyAuth::new(None),
            trace: Some(sink),
            activity: None,
        },
    )
    .await
    .unwrap();
    running.manager.wait_ready().await;
    let opts = crate::demo::DemoOptions {
        session: crate::demo::SessionOptions {
            seed: 3,
            fare: crate::demo::fare_overrides(&["tau_g=10".into()]).unwrap(),
            ..crate::demo::SessionOptions::new(
                running.addr.to_string(),
                chunks,
                "put the red block on the green pad",
            )
        },
        failures: fare_sim::FailureConfig::none(),
        trace_dir: None,
        progress_bar: false,
    };
    let mut out = Vec::new();
    crate::demo::run(&opts, &mut out).await.unwrap();
    running.shutdown().await.unwrap();
    let sessions: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(sessions.len(), 1, "{sessions:?}");
    let trace = sessions[0].join("trace.jsonl");
    // The trace writer is a thread of its own: wait for its closing line.
    for _ in 0..200 {
        let closed = read_trace(&trace)
            .map(|l| l.iter().any(|l| l["kind"] == "closed"))
            .unwrap_or(false);
        if closed {
            return trace;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("{} has no closed line after 10 s", trace.display());
}

/// Vertical runs (columns, merged when adjacent) in rows `y0..y1` holding at least
/// `min` pixels of one of `colors`.
fn vertical_markers(img: &RgbImage, y0: u32, y1: u32, colors: &[RGBColor], min: u32) -> usize {
    let mut runs = 0;
    let mut inside = false;
    for x in 0..img.width() {
        let count = (y0..y1)
            .filter(|&y| {
                let p = img.get_pixel(x, y).0;
                colors.iter().any(|c| p == [c.0, c.1, c.2])
            })
            .count() as u32;
        let hit = count >= min;
        if hit && !inside {
            runs += 1;
        }
        inside = hit;
    }
    runs
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorded_trace_renders_as_fig4() {
    let dir = tempfile::tempdir().unwrap();
    let trace = record_episode(&dir.path().join("traces"), 8).await;

    // What the trace holds, read independently of the plot's loader.
    let lines = read_trace(&trace).unwrap();
    let chunks: Vec<&serde_json::Value> = lines.iter().filter(|l| l["kind"] == "chunk").collect();
    assert_eq!(chunks.len(), 8);
    // fare-controller's record of each step, under the decision's `record`.
    let record = |l: &serde_json::Value| l["decision"]["record"].clone();
    let triggered: Vec<u64> = chunks
        .iter()
        .filter(|l| record(l)["triggered"] == true)
        .map(|l| l["chunk_index"].as_u64().unwrap())
        .collect();
    assert!(!triggered.is_empty(), "the stalled demo episode recovers");
    let deferred: Vec<u64> = chunks
        .iter()
        .filter(|l| {
            let r = record(l);
            r["triggered"] == false
                && r["trigger_causes"]
                    .as_array()
                    .is_some_and(|c| !c.is_empty())
        })
        .map(|l| l["chunk_index"].as_u64().unwrap())
        .collect();
    let scored: usize = chunks
        .iter()
        .map(|l| {
            record(l)["verification"]["hypotheses"]
                .as_array()
                .map_or(0, Vec::len)
        })
        .sum();

    let png = dir.path().join("fig4.png");
    let mut out = Vec::new();
    let args = PlotArgs {
        trace: trace.clone(),
        out: png.clone(),
        width: 1000,
    };
    let s = run(&args, &mut out).unwrap();
    assert_eq!(s.steps, 8);
    assert_eq!(s.recoveries, triggered);
    assert_eq!(
        s.deferrals.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
        deferred
    );
    assert_eq!(s.hypothesis_bars, scored);
    // Per recovery: the real o_t and the imagined first frame of every hypothesis.
    assert_eq!(s.thumbnails, triggered.len() + scored);
    let text = String::from_utf8(out).unwrap();
    assert!(
        text.contains(&format!("{} recoveries", triggered.len())),
        "{text}"
    );

    // The PNG decodes at the expected size and is not blank.
    let img = image::open(&png).unwrap().into_rgb8();
    assert_eq!((img.width(), img.height()), (1000, s.height));
    assert_eq!(
        s.height,
        MARGIN
            + TITLE_H
            + P_PANEL_H
            + ACC_PANEL_H
            + LEGEND_H
            + ROW_H * triggered.len() as u32
            + MARGIN
    );
    let white = img.pixels().filter(|p| p.0 == [255, 255, 255]).count();
    let total = (img.width() * img.height()) as usize;
    assert!(white < total * 95 / 100, "{white} of {total} pixels white");
    let mut colors: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    colors.sort_unstable();
    colors.dedup();
    assert!(colors.len() > 50, "{} colours", colors.len());
    // One tall vertical line per recovery in the P_t panel, in its hypothesis' colour.
    let top2 = MARGIN + TITLE_H + P_PANEL_H;
    let hyp = [
        hyp_color(HypothesisKind::Continue),
        hyp_color(HypothesisKind::Prefix),
        hyp_color(HypothesisKind::Reset),
    ];
    assert_eq!(
        vertical_markers(&img, top2, top2 + ACC_PANEL_H, &hyp, ACC_PANEL_H / 2),
        triggered.len()
    );

    // SVG: the same drawing, the camera views embedded as PNGs.
    let svg = dir.path().join("fig4.svg");
    let s2 = render(&load(&trace).unwrap(), &svg, 1000).unwrap();
    assert_eq!(s2, s);
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg"), "{}", &text[..text.len().min(80)]);
    assert_eq!(
        text.matches("<image ").count(),
        s.thumbnails,
        "one embedded image per thumbnail"
    );
}

#[test]
fn bad_inputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.jsonl");
    std::fs::write(&p, "{\"kind\":\"closed\"}\n").unwrap();
    let e = load(&p).unwrap_err().to_string();
    assert!(e.contains("no session line"), "{e}");
    std::fs::write(
        &p,
        "{\"kind\":\"session\",\"session_id\":\"s\"}\nnot json\n",
    )
    .unwrap();
    let e = format!("{:#}", load(&p).unwrap_err());
    assert!(e.contains("line 2"), "{e}");
    std::fs::write(
        &p,
        "{\"kind\":\"session\",\"session_id\":\"s\"}\n{\"kind\":\"chunk\",\"chunk_index\":0,\"decision\":{}}\n",
    )
    .unwrap();
    let e = format!("{:#}", load(&p).unwrap_err());
    assert!(e.contains("line 2: decision"), "{e}");
    let ep = TracedEpisode {
        session_id: "s".into(),
        instruction: String::new(),
        epsilon_p: 0.03,
        steps: Vec::new(),
    };
    let e = render(&ep, &dir.path().join("x.jpg"), 1000)
        .unwrap_err()
        .to_string();
    assert!(e.contains("must end in .png or .svg"), "{e}");
    let e = render(&ep, &dir.path().join("x.png"), 100)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--width"), "{e}");
}
