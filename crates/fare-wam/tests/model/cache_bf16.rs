//! The KV cache of a bf16 model on both backends: its K/V are stored in bf16 (half the bytes
//! of the f32 model's cache for the same chunks), and snapshots, truncation and replay work
//! on it as in f32.

use std::sync::Arc;

use fare_wam::{Backend, Dtype, KvCache, KvStore, NoiseRng};

use crate::cache_semantics::{setup_as, values, Setup};

const BACKENDS: [Backend; 2] = [Backend::Kernels, Backend::Candle];

/// Packed segments of `cache` (one per layer, segment and row); 0 for tensor segments.
fn packings(cache: &KvCache) -> usize {
    cache
        .segments()
        .iter()
        .map(|s| match &s.data.kv {
            KvStore::Packed(layers) => layers.iter().map(Vec::len).sum(),
            KvStore::Tensors { .. } => 0,
        })
        .sum()
}

fn episode(s: &Setup, chunks: usize) -> KvCache {
    s.episode(chunks, &mut NoiseRng::new(1), &mut NoiseRng::new(2))
        .0
}

#[test]
fn a_bf16_cache_holds_half_the_kv_bytes_of_f32_on_both_backends() {
    for backend in BACKENDS {
        let (full, half) = (
            setup_as(backend, Dtype::F32),
            setup_as(backend, Dtype::Bf16),
        );
        let (cf, ch) = (episode(&full, 2), episode(&half, 2));
        assert_eq!(
            (ch.len(), ch.num_chunks(), ch.segments().len()),
            (cf.len(), cf.num_chunks(), cf.segments().len()),
            "{backend:?}: the same chunks"
        );
        assert!(ch.segments().iter().all(|s| s.data.dtype() == Dtype::Bf16));
        assert!(cf.segments().iter().all(|s| s.data.dtype() == Dtype::F32));
        let (per_f, per_h) = (
            full.model.kv_bytes_per_chunk(),
            half.model.kv_bytes_per_chunk(),
        );
        assert_eq!(
            2 * per_h,
            per_f,
            "{backend:?}: the formula follows the dtype"
        );
        println!(
            "{backend:?}: 2 chunks hold {} B in f32, {} B in bf16 ({:.4}x); formula {per_f} \
             and {per_h} B per chunk",
            cf.bytes(),
            ch.bytes(),
            ch.bytes() as f64 / cf.bytes() as f64
        );
        match backend {
            // Tensors hold exactly the formula's bytes.
            Backend::Candle => {
                assert_eq!(cf.bytes(), 2 * per_f);
                assert_eq!(ch.bytes(), 2 * per_h);
            }
            // Packings pad key groups and keep a cache line of alignment slack per buffer
            // (the same number of bytes in either dtype): at most 4 lines per packing.
            Backend::Kernels => {
                let n = packings(&ch);
                assert_eq!(n, packings(&cf));
                assert!(n > 0 && 2 * ch.bytes() >= cf.bytes());
                assert!(2 * ch.bytes() - cf.bytes() <= 4 * 64 * n, "{backend:?}");
                assert!(ch.bytes() >= 2 * per_h && cf.bytes() >= 2 * per_f);
            }
        }
    }
}

#[test]
fn bf16_snapshots_truncation_and_replay_round_trip_on_both_backends() {
    for backend in BACKENDS {
        let s = setup_as(backend, Dtype::Bf16);
        let parent = episode(&s, 3);
        let (len, bytes) = (parent.len(), parent.bytes());
        let noise = s.model.sample_noise(&mut NoiseRng::new(5)).unwrap();
        let alone = s.generate(&mut parent.snapshot(), &noise, false);

        // A branch writes on its own copy of the segment list; the parent is untouched.
        let mut branch = parent.snapshot();
        let out = s.generate(&mut branch, &noise, false);
        assert_eq!(values(&out.pred_latents), values(&alone.pred_latents));
        assert_eq!(out.actions, alone.actions);
        assert_eq!((parent.len(), parent.bytes()), (len, bytes), "{backend:?}");
        assert!(branch.bytes() > bytes);
        for (p, b) in parent.segments().iter().zip(branch.segments()) {
            assert!(Arc::ptr_eq(&p.data, &b.data), "shared, not copied");
        }
        assert!(branch
            .segments()
            .iter()
            .all(|s| s.data.dtype() == Dtype::Bf16));

        // Truncation keeps the bf16 segments it had; replay rebuilds the same ones.
        for keep in [1usize, 2] {
            let mut cut = parent.snapshot();
            cut.keep_chunks(keep).unwrap();
            let mut replayed = s.model.replay(&s.text, &parent.records()[..keep]).unwrap();
            assert_eq!(
                (cut.len(), cut.bytes(), cut.frame_st_id()),
                (replayed.len(), replayed.bytes(), replayed.frame_st_id()),
                "{backend:?} keep {keep}"
            );
            assert!(replayed
                .segments()
                .iter()
                .all(|s| s.data.dtype() == Dtype::Bf16));
            let a = s.generate(&mut cut, &noise, false);
            let b = s.generate(&mut replayed, &noise, false);
            assert_eq!(
                values(&a.pred_latents),
                values(&b.pred_latents),
                "{backend:?} keep {keep}"
            );
            assert_eq!(a.actions, b.actions, "{backend:?} keep {keep}");
        }
    }
}

/// The CPU kernels read a bf16 cache candle's ops wrote (tensor segments, widened to f32 as
/// they are read) and continue it with bf16 packings.
#[test]
fn the_kernels_continue_a_bf16_cache_written_by_candle_ops() {
    let generic = setup_as(Backend::Candle, Dtype::Bf16);
    let kernels = setup_as(Backend::Kernels, Dtype::Bf16);
    let cache = episode(&generic, 2);
    let noise = generic.model.sample_noise(&mut NoiseRng::new(3)).unwrap();
    let reference = generic.generate(&mut cache.snapshot(), &noise, false);
    let mut mixed = cache.snapshot();
    let out = kernels.generate(&mut mixed, &noise, false);
    let (a, b) = (values(&reference.pred_latents), values(&out.pred_latents));
    let scale = a.iter().fold(0f32, |m, x| m.max(x.abs()));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    println!("kernels over candle's bf16 cache: max diff {diff:.3e} of max {scale:.3e}");
    // The backends differ in bf16 by their arithmetic (candle multiplies in bf16, the kernels
    // in f32 over bf16 weights), by about 1e-2 of the scale; a misread cache is O(1).
    assert!(diff <= 0.05 * scale, "{diff} of {scale}");
    let last = mixed.segments().last().unwrap();
    assert!(matches!(last.data.kv, KvStore::Packed(_)));
    assert_eq!(last.data.dtype(), Dtype::Bf16);
}

/// Measured K/V bytes per chunk of the `small` preset's cache in f32 and bf16 (cache
/// construction of two chunks of real latents and actions, no generation), against
/// [`fare_wam::WorldActionModel::kv_bytes_per_chunk`].
#[test]
fn small_preset_kv_bytes_per_chunk_halve_in_bf16() {
    let dev = candle_core::Device::Cpu;
    for backend in BACKENDS {
        let mut per_chunk = Vec::new();
        for dtype in [Dtype::F32, Dtype::Bf16] {
            let preset = fare_wam::Preset::Small;
            let t =
                fare_wam::preset::preset_transformer_as(preset, 3, &dev, backend, dtype).unwrap();
            let model = fare_wam::WorldActionModel::new(t, preset.run_config()).unwrap();
            let run = model.run_config().clone();
            let cfg = model.config().clone();
            let mut r = NoiseRng::new(4);
            let cond = r.tensor(&[1, 8, cfg.text_dim], &dev).unwrap();
            let uncond = r.tensor(&[1, 8, cfg.text_dim], &dev).unwrap();
            let text = model.prepare_text(&cond, Some(&uncond)).unwrap();
            let mut cache = model.new_cache();
            let frames = run.frame_chunk_size;
            let channels = run.used_action_channel_ids.len();
            let steps = frames * run.action_per_frame;
            for _ in 0..2 {
                let shape = [1, cfg.in_channels, frames, run.lat_h, run.lat_w];
                let real = r.tensor(&shape, &dev).unwrap();
                let executed =
                    fare_wam::ActionChunk::new(vec![0.1; steps * channels], steps, channels)
                        .unwrap();
                model
                    .construct_cache(&mut cache, &text, &real, &executed)
                    .unwrap();
            }
            assert!(cache.segments().iter().all(|s| s.data.dtype() == dtype));
            let formula = model.kv_bytes_per_chunk();
            println!(
                "small {backend:?} {dtype}: {} B per chunk held, formula {formula} B",
                cache.bytes() / 2
            );
            per_chunk.push((cache.bytes() / 2, formula, packings(&cache) / 2));
        }
        let [(f, f_formula, n), (h, h_formula, _)] = per_chunk[..] else {
            unreachable!()
        };
        assert_eq!(2 * h_formula, f_formula);
        assert!(f >= f_formula && h >= h_formula);
        // Tensors hold the formula's bytes; packings a few cache lines more per buffer, the
        // same in either dtype.
        assert!(
            2 * h >= f && 2 * h - f <= 4 * 64 * n,
            "{backend:?}: {f} {h}"
        );
        if backend == Backend::Candle {
            assert_eq!((f, h), (f_formula, h_formula));
        }
    }
}
