//! End-to-end parity with the reference DA3 package: tiny seeded models of every structural variant
//! (fixtures/da3/*, made by scripts/make_da3_fixtures.py), loaded through the same strict loader users
//! get, compared stage by stage.
//!
//! Tolerance: fp32 on both sides; errors are max |ours - ref| / max |ref| per tensor. Backbone tokens and
//! head outputs agree to ~1e-6; we allow 1e-4 (the bound for features), and 2e-4 for exp-activated
//! outputs and decoded cameras, which amplify the last-ulp differences of matmul accumulation order.

mod common;

use candle_core::{Device, Tensor};
use common::{assert_close, Trace};
use nodrift3r::model::net::{Da3Model, NetOptions, NetOutput};
use nodrift3r::model::ref_view::{select_from_rows, RefViewStrategy};
use nodrift3r::model::Trace as OurTrace;

const FEATURE_TOL: f32 = 1e-4;
const OUTPUT_TOL: f32 = 2e-4;

fn load(variant: &str) -> (Da3Model, Trace) {
    let dir = common::fixture_dir(&format!("da3/{variant}"));
    let model = Da3Model::load(dir.to_str().unwrap(), &Device::Cpu).unwrap_or_else(|e| panic!("{variant}: {e:#}"));
    let trace = Trace::load(&format!("da3/{variant}/trace.safetensors")).unwrap();
    (model, trace)
}

fn run(model: &Da3Model, reference: &Trace, opts: &NetOptions) -> (NetOutput, OurTrace) {
    let images = reference.get("input.images").unwrap().squeeze(0).unwrap();
    let mut ours = OurTrace::new();
    let out = model.forward(&images, None, opts, Some(&mut ours)).unwrap();
    (out, ours)
}

fn cameras_tensors(out: &NetOutput) -> (Tensor, Tensor) {
    let cams = out.cameras.as_ref().expect("cameras");
    let mut e = Vec::new();
    let mut k = Vec::new();
    for (w2c, kk) in cams {
        for r in 0..3 {
            for c in 0..4 {
                e.push(w2c[(r, c)] as f32);
            }
            for c in 0..3 {
                k.push(kk[(r, c)] as f32);
            }
        }
    }
    let n = cams.len();
    (Tensor::from_vec(e, (n, 3, 4), &Device::Cpu).unwrap(), Tensor::from_vec(k, (n, 3, 3), &Device::Cpu).unwrap())
}

/// Every `bb.*` tensor the reference recorded must match ours.
fn compare_backbone(variant: &str, ours: &OurTrace, reference: &Trace) -> usize {
    let mut compared = 0;
    for (key, theirs) in &reference.tensors {
        if !key.starts_with("bb.") || key == "bb.ref_view" {
            continue;
        }
        let mine = ours.get(key).unwrap_or_else(|| panic!("{variant}: the engine recorded no `{key}`"));
        assert_close(&format!("{variant} {key}"), mine, theirs, FEATURE_TOL);
        compared += 1;
    }
    compared
}

#[test]
fn anyview_matches_reference_stage_by_stage() {
    let (model, reference) = load("anyview");
    let (out, ours) = run(&model, &reference, &NetOptions::default());
    let n = compare_backbone("anyview", &ours, &reference);
    assert!(n >= 10, "only {n} backbone stages compared");
    assert_eq!(out.reference_view, reference.index("bb.ref_view").unwrap(), "reference view");
    assert_ne!(out.reference_view, 0, "the fixture is chosen so that the reordering is exercised");
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), OUTPUT_TOL);
    assert_close("depth_conf", &out.depth_conf, &reference.get("depth_conf").unwrap(), OUTPUT_TOL);
    assert_close("ray", out.ray.as_ref().unwrap(), &reference.get("ray").unwrap(), OUTPUT_TOL);
    assert_close("ray_conf", out.ray_conf.as_ref().unwrap(), &reference.get("ray_conf").unwrap(), OUTPUT_TOL);
    assert_close("pose_enc", out.pose_enc.as_ref().unwrap(), &reference.get("pose_enc").unwrap(), OUTPUT_TOL);
    let (e, k) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("extrinsics").unwrap(), OUTPUT_TOL);
    assert_close("intrinsics", &k, &reference.get("intrinsics").unwrap(), OUTPUT_TOL);
}

#[test]
fn reference_view_strategies_match_reference() {
    let reference = Trace::load("da3/anyview/trace.safetensors").unwrap();
    let cls = reference.get("bb.cls_for_select").unwrap().squeeze(0).unwrap();
    let rows = cls.to_dtype(candle_core::DType::F64).unwrap().to_vec2::<f64>().unwrap();
    for (key, strategy) in [
        ("refview.first", RefViewStrategy::First),
        ("refview.middle", RefViewStrategy::Middle),
        ("refview.saddle_balanced", RefViewStrategy::SaddleBalanced),
        ("refview.saddle_sim_range", RefViewStrategy::SaddleSimRange),
    ] {
        assert_eq!(select_from_rows(&rows, strategy), reference.index(key).unwrap(), "{key}");
    }
}

#[test]
fn swiglu_variant_matches_reference() {
    let (model, reference) = load("swiglu");
    let (out, ours) = run(&model, &reference, &NetOptions::default());
    compare_backbone("swiglu", &ours, &reference);
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), OUTPUT_TOL);
    assert_close("ray", out.ray.as_ref().unwrap(), &reference.get("ray").unwrap(), OUTPUT_TOL);
    let (e, _) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("extrinsics").unwrap(), OUTPUT_TOL);
}

#[test]
fn metric_variant_matches_reference() {
    let (model, reference) = load("metric");
    let (out, ours) = run(&model, &reference, &NetOptions::default());
    compare_backbone("metric", &ours, &reference);
    assert!(out.cameras.is_none(), "metric models predict no cameras");
    assert_close("sky", out.sky.as_ref().unwrap(), &reference.get("sky").unwrap(), OUTPUT_TOL);
    assert_close(
        "depth before sky fill",
        ours.get("depth_before_sky_fill").unwrap(),
        &reference.get("depth_before_sky_fill").unwrap(),
        OUTPUT_TOL,
    );
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), OUTPUT_TOL);
}

#[test]
fn nested_variant_matches_reference() {
    let (model, reference) = load("nested");
    let (out, _) = run(&model, &reference, &NetOptions::default());
    let scale = reference.get("scale_factor").unwrap();
    let theirs = common::host(&scale)[0] as f64;
    let ours = out.scale_factor.unwrap();
    assert!((ours - theirs).abs() <= 2e-4 * theirs.abs(), "scale factor {ours} vs {theirs}");
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), OUTPUT_TOL);
    let (e, _) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("extrinsics").unwrap(), OUTPUT_TOL);
}
