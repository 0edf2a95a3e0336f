//! Parity of the Wan2.2 VAE with diffusers' `AutoencoderKLWan` (fixture: `tests/fixtures/gen_vae.py`).

use crate::common::{fixtures_dir, load_cases, rel_err, REL_TOL};
use candle_core::Device;
use fare_encoders::vae::WanVae;

fn vae() -> WanVae {
    WanVae::from_dir(&fixtures_dir().join("vae_tiny"), &Device::Cpu).expect("load tiny VAE")
}

#[test]
fn encode_whole_clip_matches_reference() {
    let vae = vae();
    let cases = load_cases("vae_cases.safetensors");
    let clip = &cases["clip"];
    // The reference encodes a clip as 1, 4, 4 frames on one stream.
    let mut st = vae.new_encode_state();
    let mut outs = vec![vae.encode(&mut st, &clip.narrow(2, 0, 1).unwrap()).unwrap()];
    for i in 0..2 {
        outs.push(
            vae.encode(&mut st, &clip.narrow(2, 1 + 4 * i, 4).unwrap())
                .unwrap(),
        );
    }
    let ours = candle_core::Tensor::cat(&outs, 2).unwrap();
    let e = rel_err(&ours, &cases["encode_whole"]);
    println!("encode whole rel err {e:e}");
    assert!(e <= REL_TOL, "rel err {e}");
}

#[test]
fn encode_streaming_chunks_equal_whole() {
    let vae = vae();
    let cases = load_cases("vae_cases.safetensors");
    let clip = &cases["clip"];
    let mut st = vae.new_encode_state();
    let a = vae.encode(&mut st, &clip.narrow(2, 0, 1).unwrap()).unwrap();
    let b = vae.encode(&mut st, &clip.narrow(2, 1, 8).unwrap()).unwrap();
    assert_eq!(st.frames_seen(), 9);
    let ours = candle_core::Tensor::cat(&[a, b], 2).unwrap();
    let e = rel_err(&ours, &cases["encode_stream_1_8"]);
    let e2 = rel_err(&ours, &cases["encode_whole"]);
    println!("stream rel err {e:e}, vs whole {e2:e}");
    assert!(e <= REL_TOL && e2 <= REL_TOL, "rel err {e} / {e2}");
}

#[test]
fn decode_matches_reference() {
    let vae = vae();
    let cases = load_cases("vae_cases.safetensors");
    let mut st = vae.new_decode_state();
    let out = vae.decode(&mut st, &cases["decode_latents"]).unwrap();
    let e = rel_err(&out, &cases["decode_out"]);
    println!("decode rel err {e:e}");
    assert!(e <= REL_TOL, "rel err {e}");
}
