//! The server and the trainer build every history shape by the same rules. For one fare-sim
//! demo, `training/history_fixture.py` wrote what training/train.py trains the committed bench
//! model on for each history form (Continue; Prefix with anchor 0 committed after chunk 2;
//! Reset committed after chunk 1): per chunk the real latents cache construction writes (a
//! pinned chunk's o_t latent, encoded as the first frame of a restarted VAE stream, included),
//! the executed actions (a pinned chunk's pinned steps included), the frame the chunk starts
//! at and whether it is pinned. Here the same demo runs through fare's episode code (ingest,
//! generate under the revision, commit), the robot executing the demo's actions, and the cache
//! fare builds must hold exactly those chunks: its records are what its K/V are written from
//! (and what a replay rebuilds them from), chunk for chunk.

use std::path::{Path, PathBuf};

use candle_core::Device;
use fare_episode::{EpisodeModel, Executed, Revision, ScoreHorizon};
use fare_server::config::{Config, ServeArgs};
use fare_server::wam::WamSettings;
use fare_sim::{run_expert, Cameras, EpisodeConfig, INSTRUCTION};
use fare_wam::NoiseRng;
use image::RgbImage;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn close(what: &str, ours: &[f32], want: &[f32], tol: f32) {
    assert_eq!(ours.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    let worst = ours
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        worst <= tol * scale,
        "{what}: worst difference {worst:e} (scale {scale:e}, tolerance {tol:e})"
    );
}

#[test]
fn every_history_form_builds_the_cache_the_trainer_trains_on() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/history-forms");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("history_forms.json")).unwrap())
            .unwrap();
    let want = candle_core::safetensors::load(dir.join("history_forms.safetensors"), &Device::Cpu)
        .unwrap();
    let model_dir = repo().join(info["model"].as_str().unwrap());
    let args = ServeArgs {
        model_dir: Some(model_dir),
        ..ServeArgs::default()
    };
    let cfg = Config::layered(None, &args).unwrap();
    let spec = WamSettings::from_config(&cfg).unwrap().model;
    let model = EpisodeModel::load(&spec, &|_| {}).unwrap();
    let seed = info["seed"].as_u64().unwrap();
    let demo = run_expert(
        seed,
        &EpisodeConfig {
            cameras: Some(Cameras::bench()),
            ..EpisodeConfig::default()
        },
    )
    .unwrap();
    let ch = demo.channels;
    let keyframe =
        |k: usize| -> Vec<RgbImage> { demo.views.iter().map(|v| v[k].clone()).collect() };
    let a = spec.run.action_per_frame;
    for form in ["continue", "prefix", "reset"] {
        let f = &info["forms"][form];
        let at = f["at_chunk"].as_u64();
        let revision = match form {
            "prefix" => Revision::Prefix {
                anchor: f["anchor"].as_u64().unwrap() as usize,
            },
            "reset" => Revision::Reset,
            _ => Revision::Continue,
        };
        let mut ep = model
            .open(INSTRUCTION, seed, ScoreHorizon::Common, 64)
            .unwrap();
        let mut noise = NoiseRng::new(seed);
        let b = model.ingest(&ep, &[keyframe(0)], None).unwrap();
        let c = model.generate(&b, Revision::Continue, &mut noise).unwrap();
        let mut pinned = c.pinned_steps() > 0;
        model.commit(&mut ep, c);
        let (mut step, mut chunk) = (0usize, 0u64);
        loop {
            // A pinned chunk executes one latent frame's steps, the others two.
            let n = if pinned { a } else { 2 * a };
            if step + n > demo.steps() {
                break;
            }
            let keyframes: Vec<_> = (step / 4 + 1..=(step + n) / 4).map(keyframe).collect();
            let executed = Executed {
                data: &demo.actions[step * ch..(step + n) * ch],
                steps: n,
                channels: ch,
            };
            let b = model.ingest(&ep, &keyframes, Some(executed)).unwrap();
            step += n;
            let rev = if at == Some(chunk) {
                revision
            } else {
                Revision::Continue
            };
            let c = model.generate(&b, rev, &mut noise).unwrap();
            pinned = c.pinned_steps() > 0;
            model.commit(&mut ep, c);
            chunk += 1;
        }
        let records = ep.cache().records();
        let lat = &want[&format!("{form}.latents")];
        let ex = &want[&format!("{form}.executed")];
        let starts: Vec<i64> = want[&format!("{form}.frame_start")].to_vec1().unwrap();
        let n = lat.dim(0).unwrap();
        // The demo's last, partial chunk is padded in training and not executed here.
        assert!(
            records.len() + 1 >= n && records.len() <= n && records.len() >= 3,
            "{form}: {} chunks in the cache, {n} in training",
            records.len()
        );
        for (i, r) in records.iter().enumerate() {
            let what = format!("{form} chunk {i}");
            assert_eq!(r.frame_start as i64, starts[i], "{what}: frame start");
            let ours: Vec<f32> = r.latents.flatten_all().unwrap().to_vec1().unwrap();
            let theirs: Vec<f32> = lat
                .get(i)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            // Two VAE implementations (fare-encoders and diffusers) on the same frames; the
            // trainer keeps its latents in f16 (a relative 5e-4).
            close(&format!("{what}: latents"), &ours, &theirs, 2e-3);
            let theirs: Vec<f32> = ex.get(i).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            close(
                &format!("{what}: executed actions"),
                &r.executed.data,
                &theirs,
                1e-5,
            );
        }
        // Each form has its shape: a Reset restarts the cache at frame 0, a Prefix keeps the
        // anchor's chunks and pins o_t right after them.
        let pinned_at: Vec<u8> = want[&format!("{form}.pinned")].to_vec1().unwrap();
        let expect: &[u8] = match form {
            "continue" => &[1, 0, 0],
            "prefix" => &[1, 1, 0],
            _ => &[1, 0, 0],
        };
        assert_eq!(&pinned_at[..3], expect, "{form}: pinned chunks");
    }
}
