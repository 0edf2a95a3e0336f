//! umT5 parity with transformers' `UMT5EncoderModel` (fixture: `tests/fixtures/gen_umt5.py`),
//! the generated tokenizer, the precomputed backend and the LRU cache.

use std::collections::HashMap;

use crate::common::{fixtures_dir, load_cases, rel_err, REL_TOL};
use candle_core::{DType, Device, Tensor};
use fare_encoders::text::tokenizer::{preset_tokenizer_json, Umt5Tokenizer};
use fare_encoders::text::umt5::relative_position_bucket;
use fare_encoders::text::{prompt_clean, CachedTextEncoder, PrecomputedTextEncoder, Umt5Encoder};
use fare_encoders::{EncoderError, TextEncoder, Umt5TextEncoder};

/// Text length of the fixture (padding is exercised: every instruction is shorter).
const FIXTURE_TEXT_LEN: usize = 24;

fn fixture_instructions() -> Vec<String> {
    let text = std::fs::read_to_string(fixtures_dir().join("umt5_instructions.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn fixture_tokenizer_is_the_generated_one() {
    let path = fixtures_dir().join("tokenizer").join("tokenizer.json");
    let generated = serde_json::to_string_pretty(&preset_tokenizer_json()).unwrap() + "\n";
    if std::env::var_os("FARE_WRITE_FIXTURES").is_some() {
        fare_encoders::presets::write_tokenizer(path.parent().unwrap(), FIXTURE_TEXT_LEN).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap();
    assert_eq!(
        committed, generated,
        "regenerate with FARE_WRITE_FIXTURES=1"
    );
}

#[test]
fn tokenizer_ids_match_reference() {
    let tok =
        Umt5Tokenizer::from_file(&fixtures_dir().join("tokenizer").join("tokenizer.json")).unwrap();
    let cases = load_cases("umt5_cases.safetensors");
    for (i, text) in fixture_instructions().iter().enumerate() {
        let ids = tok.encode(&prompt_clean(text), FIXTURE_TEXT_LEN).unwrap();
        let reference: Vec<i64> = cases[&format!("ids.{i}")].to_vec1().unwrap();
        let reference: Vec<u32> = reference.iter().map(|&v| v as u32).collect();
        assert_eq!(ids, reference, "instruction {i}: {text:?}");
    }
}

#[test]
fn relative_buckets_match_reference() {
    let cases = load_cases("umt5_cases.safetensors");
    let table: Vec<i64> = cases["buckets"].to_vec1().unwrap();
    let span = (table.len() as i64 - 1) / 2;
    for (j, &b) in table.iter().enumerate() {
        let rel = j as i64 - span;
        assert_eq!(
            relative_position_bucket(rel, 32, 128) as i64,
            b,
            "relative position {rel}"
        );
    }
}

#[test]
fn umt5_hidden_states_match_reference_with_and_without_padding() {
    let model = Umt5Encoder::from_dir(&fixtures_dir().join("umt5_tiny"), &Device::Cpu).unwrap();
    let cases = load_cases("umt5_cases.safetensors");
    for i in 0..fixture_instructions().len() {
        let ids: Vec<i64> = cases[&format!("ids.{i}")].to_vec1().unwrap();
        let ids: Vec<u32> = ids.iter().map(|&v| v as u32).collect();
        let ours = model.forward(&ids, None).unwrap();
        let e = rel_err(&ours, &cases[&format!("hidden.{i}")]);
        assert!(e <= REL_TOL, "unpadded {i}: rel err {e}");
        // Padded to the text length with a mask: the real positions must match the reference's
        // padded run, and those equal the unpadded ones.
        let mut padded = ids.clone();
        padded.resize(FIXTURE_TEXT_LEN, 0);
        let mask: Vec<u32> = (0..FIXTURE_TEXT_LEN)
            .map(|p| u32::from(p < ids.len()))
            .collect();
        let ours_p = model.forward(&padded, Some(&mask)).unwrap();
        let real = ours_p.narrow(1, 0, ids.len()).unwrap();
        let ref_p = &cases[&format!("hidden_padded.{i}")];
        let e = rel_err(&real, &ref_p.narrow(1, 0, ids.len()).unwrap());
        assert!(e <= REL_TOL, "padded {i}: rel err {e}");
    }
}

#[test]
fn text_encoder_output_is_zeroed_and_padded_like_the_reference() {
    let dir = fixtures_dir();
    let tok = Umt5Tokenizer::from_file(&dir.join("tokenizer").join("tokenizer.json")).unwrap();
    let model = Umt5Encoder::from_dir(&dir.join("umt5_tiny"), &Device::Cpu).unwrap();
    let enc = Umt5TextEncoder::new(tok, model, FIXTURE_TEXT_LEN).unwrap();
    assert_eq!((enc.text_len(), enc.text_dim()), (FIXTURE_TEXT_LEN, 32));
    let cases = load_cases("umt5_cases.safetensors");
    for (i, text) in fixture_instructions().iter().enumerate() {
        let ours = enc.encode(text).unwrap();
        let e = rel_err(&ours, &cases[&format!("prompt_embeds.{i}")]);
        assert!(e <= REL_TOL, "prompt_embeds {i}: rel err {e}");
    }
}

#[test]
fn lru_cache_encodes_each_instruction_once_and_stays_bounded() {
    let enc = fare_encoders::presets::text_encoder(fare_encoders::Preset::Tiny, 3, 8, &Device::Cpu)
        .unwrap();
    let direct_a = enc.encode("pick up the red block").unwrap();
    let cached = CachedTextEncoder::new(enc, 2);
    let a = cached.encode("pick up the red block").unwrap();
    assert_eq!(rel_err(&a, &direct_a), 0.0);
    // Same instruction after cleaning: a hit.
    cached.encode("  pick up   the red block ").unwrap();
    cached.encode("").unwrap();
    let s = cached.stats();
    assert_eq!((s.hits, s.misses, s.len), (1, 2, 2));
    // A third instruction evicts the least recently used (the red block was used before "").
    cached.encode("stack the blue cups").unwrap();
    cached.encode("").unwrap();
    assert_eq!(cached.stats().hits, 2);
    cached.encode("pick up the red block").unwrap();
    let s = cached.stats();
    assert_eq!((s.hits, s.misses, s.len), (2, 4, 2));
}

#[test]
fn precomputed_backend_pads_and_reports_unknown_instructions() {
    let dev = Device::Cpu;
    let a = Tensor::ones((3, 4), DType::F32, &dev).unwrap();
    let neg = Tensor::ones((1, 1, 4), DType::F32, &dev).unwrap();
    let mut map = HashMap::new();
    map.insert("open the drawer".to_string(), a);
    map.insert(String::new(), neg);
    let path = std::env::temp_dir().join(format!(
        "fare-precomputed-{}.safetensors",
        std::process::id()
    ));
    candle_core::safetensors::save(&map, &path).unwrap();
    let enc = CachedTextEncoder::new(
        PrecomputedTextEncoder::from_file(&path, 6, &dev).unwrap(),
        4,
    );
    std::fs::remove_file(&path).ok();
    let out = enc.encode("open  the drawer").unwrap();
    assert_eq!(out.dims(), &[1, 6, 4]);
    let sums: Vec<f32> = out.squeeze(0).unwrap().sum(1).unwrap().to_vec1().unwrap();
    assert_eq!(sums, vec![4.0, 4.0, 4.0, 0.0, 0.0, 0.0]);
    let negative = enc.encode("").unwrap();
    assert_eq!(negative.dims(), &[1, 6, 4]);
    let err = enc.encode("close the drawer").unwrap_err();
    assert!(
        matches!(&err, EncoderError::UnknownInstruction(k) if k == "close the drawer"),
        "{err}"
    );
    // An entry longer than text_len is rejected with its name.
    let mut bad = HashMap::new();
    bad.insert(
        "too long".to_string(),
        Tensor::zeros((9, 4), DType::F32, &dev).unwrap(),
    );
    let err = PrecomputedTextEncoder::from_map(bad, 6).unwrap_err();
    assert!(err.to_string().contains("too long"), "{err}");
}

#[test]
fn prompt_clean_follows_diffusers() {
    assert_eq!(
        prompt_clean("  pick\tup \n the &amp;amp; cup  "),
        "pick up the & cup"
    );
    assert_eq!(prompt_clean("a &lt;b&gt; &#39;c&#x27;"), "a <b> 'c'");
    assert_eq!(prompt_clean("R&D &unknown; x"), "R&D &unknown; x");
}

#[test]
fn padding_and_truncation_stored_in_tokenizer_json_are_ignored() {
    let mut json = preset_tokenizer_json();
    json["padding"] = serde_json::json!({"strategy": {"Fixed": 16}, "direction": "Right",
        "pad_to_multiple_of": null, "pad_id": 0, "pad_type_id": 0, "pad_token": "<pad>"});
    json["truncation"] = serde_json::json!({"direction": "Right", "max_length": 2,
        "strategy": "LongestFirst", "stride": 0});
    let tok = Umt5Tokenizer::from_json(&json.to_string()).unwrap();
    let plain = Umt5Tokenizer::preset().unwrap();
    let ids = tok.encode("pick up the red block", 64).unwrap();
    assert_eq!(ids, plain.encode("pick up the red block", 64).unwrap());
    assert_eq!(ids.last(), Some(&1));
    assert_eq!(ids.len(), 6);
    // Our own truncation keeps the final </s>.
    assert_eq!(
        tok.encode("pick up the red block", 3).unwrap(),
        vec![ids[0], ids[1], 1]
    );
}
