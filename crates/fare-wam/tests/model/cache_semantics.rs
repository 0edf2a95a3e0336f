//! Cache semantics on the `tiny` preset: truncation equals replay, snapshot branches are
//! isolated, and outputs are deterministic.

use candle_core::{Device, Tensor};
use fare_wam::{
    ActionChunk, Backend, ChunkNoise, ChunkOutput, ChunkRequest, Dtype, KvCache, NoiseRng, Preset,
    TextCond, WorldActionModel,
};

/// The `tiny` preset's model (seed 3), its text conditioning and a first frame.
pub(crate) struct Setup {
    pub(crate) model: WorldActionModel,
    pub(crate) text: TextCond,
    first: Tensor,
}

fn setup() -> Setup {
    setup_with(Backend::Kernels)
}

/// The same model and inputs, loaded for `backend`.
fn setup_with(backend: Backend) -> Setup {
    setup_as(backend, Dtype::F32)
}

/// The same model and inputs, loaded for `backend` in `dtype`.
pub(crate) fn setup_as(backend: Backend, dtype: Dtype) -> Setup {
    let dev = Device::Cpu;
    let t = fare_wam::preset::preset_transformer_as(Preset::Tiny, 3, &dev, backend, dtype).unwrap();
    let model = WorldActionModel::new(t, Preset::Tiny.run_config()).unwrap();
    let mut r = NoiseRng::new(11);
    let td = model.config().text_dim;
    let cond = r.tensor(&[1, 8, td], &dev).unwrap();
    let uncond = r.tensor(&[1, 8, td], &dev).unwrap();
    let text = model.prepare_text(&cond, Some(&uncond)).unwrap();
    let run = model.run_config();
    let first = r.tensor(&[1, 48, 1, run.lat_h, run.lat_w], &dev).unwrap();
    Setup { model, text, first }
}

pub(crate) fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

impl Setup {
    pub(crate) fn generate(
        &self,
        cache: &mut KvCache,
        noise: &ChunkNoise,
        pinned: bool,
    ) -> ChunkOutput {
        let first = (pinned || cache.frame_st_id() == 0).then_some(&self.first);
        self.model
            .generate_chunk(
                cache,
                &self.text,
                ChunkRequest {
                    first_frame: first,
                    noise,
                },
            )
            .unwrap()
    }

    /// Runs `n` closed-loop chunks with synthetic observations from `data`.
    pub(crate) fn episode(
        &self,
        n: usize,
        noise: &mut NoiseRng,
        data: &mut NoiseRng,
    ) -> (KvCache, Vec<ChunkOutput>) {
        let run = self.model.run_config().clone();
        let mut cache = self.model.new_cache();
        let mut outs = vec![];
        for _ in 0..n {
            let nz = self.model.sample_noise(noise).unwrap();
            let pinned = cache.frame_st_id() == 0;
            let out = self.generate(&mut cache, &nz, pinned);
            let frames = run.frame_chunk_size - usize::from(pinned);
            let real = data
                .tensor(&[1, 48, frames, run.lat_h, run.lat_w], &Device::Cpu)
                .unwrap();
            let executed = ActionChunk::new(
                out.actions.data.iter().map(|v| v * 0.9 + 0.01).collect(),
                out.actions.steps,
                out.actions.channels,
            )
            .unwrap();
            self.model
                .construct_cache(&mut cache, &self.text, &real, &executed)
                .unwrap();
            outs.push(out);
        }
        (cache, outs)
    }
}

#[test]
fn truncate_equals_replay() {
    let s = setup();
    let (cache, _) = s.episode(4, &mut NoiseRng::new(1), &mut NoiseRng::new(2));
    assert_eq!(cache.num_chunks(), 4);
    for keep in [1usize, 2, 3] {
        assert!(
            cache.truncation_is_exact(keep - 1),
            "no eviction expected at this size"
        );
        let mut truncated = cache.snapshot();
        truncated.keep_chunks(keep).unwrap();
        let mut replayed = s.model.replay(&s.text, &cache.records()[..keep]).unwrap();
        assert_eq!(truncated.frame_st_id(), replayed.frame_st_id());
        assert_eq!(truncated.len(), replayed.len());
        let noise = s.model.sample_noise(&mut NoiseRng::new(99)).unwrap();
        let a = s.generate(&mut truncated, &noise, false);
        let b = s.generate(&mut replayed, &noise, false);
        let d_lat = max_abs_diff(&values(&a.pred_latents), &values(&b.pred_latents));
        let d_act = max_abs_diff(&a.actions.data, &b.actions.data);
        assert!(
            d_lat <= 1e-6 && d_act <= 1e-6,
            "keep {keep}: {d_lat} {d_act}"
        );
    }
}

#[test]
fn snapshot_branches_are_isolated_and_commit_makes_only_their_writes_visible() {
    let s = setup();
    let (parent, _) = s.episode(3, &mut NoiseRng::new(1), &mut NoiseRng::new(2));
    let parent_len = parent.len();
    let parent_bytes = parent.bytes();
    let noise = s.model.sample_noise(&mut NoiseRng::new(5)).unwrap();

    // the Continue result before any branch exists
    let continue_alone = s.generate(&mut parent.snapshot(), &noise, false);

    let mut cont = parent.snapshot();
    let mut prefix = parent.snapshot();
    prefix.truncate(0).unwrap();
    let mut reset = s.model.new_cache();
    let out_c = s.generate(&mut cont, &noise, false);
    let out_p = s.generate(&mut prefix, &noise, true);
    let out_r = s.generate(&mut reset, &noise, true);

    // the parent is untouched
    assert_eq!(parent.len(), parent_len);
    assert_eq!(parent.bytes(), parent_bytes);
    assert_eq!(parent.num_chunks(), 3);
    // siblings do not see each other: Continue is bitwise what it was alone
    assert_eq!(
        values(&out_c.pred_latents),
        values(&continue_alone.pred_latents)
    );
    assert_eq!(out_c.actions, continue_alone.actions);
    // the three hypotheses really differ
    assert_ne!(out_c.actions, out_p.actions);
    assert_ne!(out_p.actions, out_r.actions);
    // each branch holds its own predicted write on top of its own prefix
    let video_tokens = s
        .model
        .run_config()
        .video_tokens_per_chunk(s.model.config());
    assert_eq!(cont.len(), parent_len + video_tokens);
    assert_eq!(reset.len(), video_tokens);

    // commit Prefix: the session's cache becomes that branch, with exactly its entries
    let committed = prefix;
    let shared = committed
        .segments()
        .iter()
        .filter(|seg| {
            parent
                .segments()
                .iter()
                .any(|p| std::sync::Arc::ptr_eq(&p.data, &seg.data))
        })
        .count();
    assert_eq!(
        shared, 2,
        "the kept chunk 0 (video + action) is shared, not copied"
    );
    assert!(committed.segments().iter().all(|seg| !cont
        .segments()
        .iter()
        .skip(parent.segments().len())
        .any(|c| std::sync::Arc::ptr_eq(&c.data, &seg.data))));
    assert_eq!(committed.frame_st_id(), parent.records()[0].frames());
    assert!(committed.pending_first_frame().is_some());
}

#[test]
fn same_seed_same_outputs() {
    let s = setup();
    let (_, a) = s.episode(2, &mut NoiseRng::new(7), &mut NoiseRng::new(8));
    let (_, b) = s.episode(2, &mut NoiseRng::new(7), &mut NoiseRng::new(8));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.actions, y.actions);
        assert_eq!(values(&x.pred_latents), values(&y.pred_latents));
    }
    let (_, c) = s.episode(1, &mut NoiseRng::new(70), &mut NoiseRng::new(8));
    assert_ne!(a[0].actions, c[0].actions);
}

/// Runs in a child process with a given thread count (see the test below); prints a digest.
#[test]
fn determinism_child() {
    if std::env::var_os("FARE_DETERMINISM_CHILD").is_none() {
        return;
    }
    let s = setup();
    let (_, outs) = s.episode(2, &mut NoiseRng::new(7), &mut NoiseRng::new(8));
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for o in &outs {
        for v in o.actions.data.iter().chain(values(&o.pred_latents).iter()) {
            h = (h ^ v.to_bits() as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    println!("DIGEST {h:016x}");
}

#[test]
fn bitwise_identical_for_any_thread_count() {
    let exe = std::env::current_exe().unwrap();
    let digest = |threads: &str| -> String {
        let out = std::process::Command::new(&exe)
            .args([
                "--exact",
                "cache_semantics::determinism_child",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env("FARE_DETERMINISM_CHILD", "1")
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(out.status.success(), "child failed: {text}");
        text.lines()
            .find_map(|l| l.split("DIGEST ").nth(1).map(|d| d.trim().to_string()))
            .unwrap_or_else(|| panic!("no digest in {text}"))
    };
    let one = digest("1");
    assert_eq!(one, digest("2"));
    assert_eq!(one, digest("3"));
}

/// The CPU kernels read a cache the generic ops wrote (tensor segments, read in place) and
/// compute the same chunk; the generic ops refuse, by name, a cache the CPU kernels packed.
#[test]
fn caches_move_between_backends_one_way_with_a_clear_error_the_other() {
    // the same weights and inputs, loaded once per backend
    let generic = setup_with(Backend::Candle);
    let s = setup_with(Backend::Kernels);
    assert_eq!(generic.model.backend(), Backend::Candle);
    assert_eq!(s.model.backend(), Backend::Kernels);
    let (generic_cache, _) = generic.episode(2, &mut NoiseRng::new(1), &mut NoiseRng::new(2));
    let noise = generic.model.sample_noise(&mut NoiseRng::new(3)).unwrap();
    let reference = generic.generate(&mut generic_cache.snapshot(), &noise, false);

    let mixed = s.generate(&mut generic_cache.snapshot(), &noise, false);
    let d_lat = max_abs_diff(
        &values(&reference.pred_latents),
        &values(&mixed.pred_latents),
    );
    let d_act = max_abs_diff(&reference.actions.data, &mixed.actions.data);
    assert!(d_lat <= 1e-4 && d_act <= 1e-4, "{d_lat} {d_act}");

    let (cpu_cache, _) = s.episode(1, &mut NoiseRng::new(1), &mut NoiseRng::new(2));
    let err = generic
        .model
        .generate_chunk(
            &mut cpu_cache.snapshot(),
            &generic.text,
            ChunkRequest {
                first_frame: None,
                noise: &noise,
            },
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("packed"), "{err}");
}

/// The candle backend refuses, by name, text conditioning the kernels backend packed; both
/// hold the same parameters, the candle backend as plain f32 tensors.
#[test]
fn backends_are_chosen_at_load() {
    let generic = setup_with(Backend::Candle);
    let s = setup_with(Backend::Kernels);
    let noise = s.model.sample_noise(&mut NoiseRng::new(3)).unwrap();
    let err = generic
        .model
        .generate_chunk(
            &mut generic.model.new_cache(),
            &s.text,
            ChunkRequest {
                first_frame: Some(&generic.first),
                noise: &noise,
            },
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("kernels backend"), "{err}");
    let t = s.model.transformer();
    let g = generic.model.transformer();
    assert_eq!(t.parameter_count(), g.parameter_count());
    assert_eq!(g.weight_bytes(), 4 * g.parameter_count());
}
