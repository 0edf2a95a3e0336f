//! Both CPU convolution kernels (the direct kernel and candle's conv2d summed over taps) give
//! the reference results. Its own test binary: the kernel switch is process-wide.

#[path = "encoders/common/mod.rs"]
mod common;

use candle_core::{Device, Tensor};
use common::{fixtures_dir, load_cases, rel_err, REL_TOL};
use fare_encoders::vae::{set_conv_impl, ConvImpl, WanVae};

#[test]
fn direct_and_conv2d_taps_kernels_both_match_the_reference() {
    let vae = WanVae::from_dir(&fixtures_dir().join("vae_tiny"), &Device::Cpu).unwrap();
    let cases = load_cases("vae_cases.safetensors");
    let clip = &cases["clip"];
    let mut results = Vec::new();
    for imp in [ConvImpl::Conv2dTaps, ConvImpl::Direct] {
        set_conv_impl(imp);
        let mut st = vae.new_encode_state();
        let a = vae.encode(&mut st, &clip.narrow(2, 0, 1).unwrap()).unwrap();
        let b = vae.encode(&mut st, &clip.narrow(2, 1, 8).unwrap()).unwrap();
        let enc = Tensor::cat(&[a, b], 2).unwrap();
        let e = rel_err(&enc, &cases["encode_whole"]);
        assert!(e <= REL_TOL, "{imp:?} encode rel err {e}");
        let dec = vae
            .decode(&mut vae.new_decode_state(), &cases["decode_latents"])
            .unwrap();
        let e = rel_err(&dec, &cases["decode_out"]);
        assert!(e <= REL_TOL, "{imp:?} decode rel err {e}");
        results.push((enc, dec));
    }
    assert!(rel_err(&results[0].0, &results[1].0) <= REL_TOL);
    set_conv_impl(ConvImpl::Direct);
}
