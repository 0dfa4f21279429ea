//! `--dtype int8`: the linears as int8 products (`model::int8`: weights per output channel, activations per token).
//! Accuracy against the f32 run on the parity
//! fixture's tiny model and on a DA3-LARGE-sized random model (depth relative error median and p99, the largest
//! ray-direction angle, camera rotation and translation), and proof that the int8 path ran, on the fastest kernel
//! this CPU has. One test, because the
//! precision is process-wide.

mod common;

use candle_core::{Device, Tensor};
use nodrift3r::bench::PrecisionGap;
use nodrift3r::config::preset;
use nodrift3r::model::blas::{set_precision, Precision};
use nodrift3r::model::dispatch::{counts_of, PathKind};
use nodrift3r::model::int8::Kernel;
use nodrift3r::model::net::{Da3Model, NetOptions};
use nodrift3r::weights::RandomWeights;

/// int8 products so far: all of them, and those of the fastest kernel of this CPU.
fn int8_calls() -> (u64, u64) {
    let counts = counts_of(PathKind::CpuKernel);
    let of = |name: &str| counts.get(name).copied().unwrap_or(0);
    (of("int8-linear"), of(Kernel::chosen().unwrap().counter()))
}

/// The int8 run against the f32 run on `images`, and how many int8 products it made.
fn gap(model: &Da3Model, images: &Tensor) -> (PrecisionGap, u64) {
    set_precision(Precision::F32).unwrap();
    let full = model.forward(images, None, &NetOptions::default(), None).unwrap();
    let before = int8_calls();
    set_precision(Precision::Int8).unwrap();
    let low = model.forward(images, None, &NetOptions::default(), None);
    set_precision(Precision::F32).unwrap();
    let after = int8_calls();
    assert_eq!(after.0 - before.0, after.1 - before.1, "an int8 product ran on another kernel than {}", Kernel::chosen().unwrap().name());
    (PrecisionGap::between(&low.unwrap(), &full).unwrap(), after.0 - before.0)
}

#[test]
fn int8_linears_stay_close_to_f32_and_are_taken() {
    // the parity fixture's tiny any-view model on its recorded input
    let dir = common::fixture_dir("da3/anyview");
    let model = Da3Model::load(dir.to_str().unwrap(), &Device::Cpu).unwrap();
    let trace = common::Trace::load("da3/anyview/trace.safetensors").unwrap();
    let images = trace.get("input.images").unwrap().squeeze(0).unwrap();
    let (g, calls) = gap(&model, &images);
    eprintln!("tiny any-view fixture: {g} ({calls} int8 products, {} kernel)", Kernel::chosen().unwrap().name());
    assert!(calls > 0, "the int8 path was not taken");
    // measured (weights per output channel, activations per token): depth median 5.0e-3, p99 2.3e-2, ray 0.034 deg,
    // rotation 3.2 deg, translation 1.4e-2
    assert!(g.depth_median < 1e-2 && g.depth_p99 < 5e-2, "{g}");
    assert!(g.ray_max_deg.unwrap() < 0.2, "{g}");
    assert!(g.rotation_max_deg.unwrap() < 6.5 && g.translation_max.unwrap() < 5e-2, "{g}");

    // DA3-LARGE-sized random weights; with random weights the camera decoder's raw quaternion is short, so small
    // changes of its input turn into degrees (bf16 gave 0.64 deg there): the camera bounds are loose, the depth ones
    // tight
    let model = Da3Model::new(RandomWeights::new(0, 0.02).var_builder(&Device::Cpu), &preset("da3-large").unwrap()).unwrap();
    // a fixed input (the result must not depend on the run): smooth stripes of unit-ish amplitude
    let values: Vec<f32> = (0..2 * 3 * 56 * 56).map(|i| ((i as f32) * 0.37).sin() + 0.5 * ((i / 56) as f32 * 0.11).cos()).collect();
    let images = Tensor::from_vec(values, (2, 3, 56, 56), &Device::Cpu).unwrap();
    let (g, calls) = gap(&model, &images);
    eprintln!("DA3-LARGE-sized, random weights, 2 views of 56x56: {g} ({calls} int8 products)");
    assert!(calls >= 24 * 4, "{calls} int8 products: every backbone linear should be one");
    // measured: depth median 8.1e-5, p99 3.2e-4, ray 0.23 deg, rotation 7.2 deg, translation 5.5e-2 (with a random
    // input instead, the rotation ranged 3.4-15 deg under q8_0: the degenerate camera amplifies any change, so its
    // bound only catches a broken path; the depth and ray bounds are the tight ones)
    assert!(g.depth_median < 1e-3 && g.depth_p99 < 2e-3, "{g}");
    assert!(g.ray_max_deg.unwrap() < 1.0, "{g}");
    assert!(g.rotation_max_deg.unwrap() < 20.0 && g.translation_max.unwrap() < 0.2, "{g}");
}
