//! End-to-end parity with the reference DA3 package: tiny seeded models of every structural variant
//! (fixtures/da3/*, made by scripts/make_da3_fixtures.py), loaded through the same strict loader users
//! get, compared stage by stage.
//!
//! Tolerance: fp32 on both sides; errors are max |ours - ref| / max |ref| per tensor. Measured: backbone
//! stages <= 1e-6, final outputs and cameras <= 4.3e-6 (exp activations and pose decoding amplify the last-ulp
//! differences of matmul accumulation order). The bounds below are 10x tighter than the 1e-4 for
//! features and leave ~7x headroom over what we measure. The one exception is the Gaussians' rotations: they are
//! raw quaternions divided by their norm (short ones in this tiny random model) and then rotated by the
//! predicted camera, which amplifies the same differences about tenfold (2.7e-5 with a correctly rounded softmax
//! exp, 3.2e-5 with the one-ulp f32 exp the CPU attention uses, 1.2e-5 since the linears add their bias before
//! the product's sum instead of after, 8e-6 with the blocked AVX2 attention kernel, 2.5e-5 with the f32 GELU, within
//! 5 ulp where the f64 one was correctly rounded); their bound is 5e-5, half the 1e-4.
//!
//! `NODRIFT3R_TEST_DEVICE=cuda` runs the networks on a GPU (a `--features cuda` build; `common::test_device`),
//! with every bound 10x wider there (`common::device_tol`; TF32 off). Host-side geometry stays on the CPU.

mod common;

use candle_core::{Device, Tensor};
use common::{assert_close, Trace};
use nodrift3r::model::net::{Da3Model, NetOptions, NetOutput};
use nodrift3r::model::ref_view::{select_from_rows, RefViewStrategy};
use nodrift3r::geometry::extrinsics::normalize_extrinsics;
use nodrift3r::geometry::ray_pose::{candidate_count, ray_pose_cameras};
use nodrift3r::geometry::sampler::RecordedPermutations;
use nodrift3r::geometry::umeyama::align_to_input_extrinsics;
use nodrift3r::model::Trace as OurTrace;
use nalgebra::{Matrix3, Matrix3x4, Matrix4};

fn feature_tol() -> f32 {
    common::device_tol(1e-5)
}
fn output_tol() -> f32 {
    common::device_tol(3e-5)
}
/// See the module comment: normalising short quaternions amplifies the last-ulp differences.
fn rotation_tol() -> f32 {
    common::device_tol(5e-5)
}

fn load(variant: &str) -> (Da3Model, Trace) {
    let dir = common::fixture_dir(&format!("da3/{variant}"));
    let model = Da3Model::load(dir.to_str().unwrap(), &common::test_device()).unwrap_or_else(|e| panic!("{variant}: {e:#}"));
    let trace = Trace::load(&format!("da3/{variant}/trace.safetensors")).unwrap();
    (model, trace)
}

fn run(model: &Da3Model, reference: &Trace, opts: &NetOptions) -> (NetOutput, OurTrace) {
    let images = reference.get("input.images").unwrap().squeeze(0).unwrap().to_device(&common::test_device()).unwrap();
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
        assert_close(&format!("{variant} {key}"), mine, theirs, feature_tol());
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
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), output_tol());
    assert_close("depth_conf", &out.depth_conf, &reference.get("depth_conf").unwrap(), output_tol());
    assert_close("ray", out.ray.as_ref().unwrap(), &reference.get("ray").unwrap(), output_tol());
    assert_close("ray_conf", out.ray_conf.as_ref().unwrap(), &reference.get("ray_conf").unwrap(), output_tol());
    assert_close("pose_enc", out.pose_enc.as_ref().unwrap(), &reference.get("pose_enc").unwrap(), output_tol());
    let (e, k) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("extrinsics").unwrap(), output_tol());
    assert_close("intrinsics", &k, &reference.get("intrinsics").unwrap(), output_tol());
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
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), output_tol());
    assert_close("ray", out.ray.as_ref().unwrap(), &reference.get("ray").unwrap(), output_tol());
    let (e, _) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("extrinsics").unwrap(), output_tol());
}

#[test]
fn metric_variant_matches_reference() {
    let (model, reference) = load("metric");
    let (out, ours) = run(&model, &reference, &NetOptions::default());
    compare_backbone("metric", &ours, &reference);
    assert!(out.cameras.is_none(), "metric models predict no cameras");
    assert_close("sky", out.sky.as_ref().unwrap(), &reference.get("sky").unwrap(), output_tol());
    assert_close(
        "depth before sky fill",
        ours.get("depth_before_sky_fill").unwrap(),
        &reference.get("depth_before_sky_fill").unwrap(),
        output_tol(),
    );
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), output_tol());
}

#[test]
fn nested_variant_matches_reference() {
    let (model, reference) = load("nested");
    let (out, _) = run(&model, &reference, &NetOptions::default());
    let scale = reference.get("scale_factor").unwrap();
    let theirs = common::host(&scale)[0] as f64;
    let ours = out.scale_factor.unwrap();
    assert!((ours - theirs).abs() <= common::device_tol(2e-4) as f64 * theirs.abs(), "scale factor {ours} vs {theirs}");
    assert_close("depth", &out.depth, &reference.get("depth").unwrap(), output_tol());
    let (e, _) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("extrinsics").unwrap(), output_tol());
}

fn mats4(t: &Tensor) -> Vec<Matrix4<f64>> {
    common::host(t).chunks(16).map(|c| Matrix4::from_fn(|r, k| c[r * 4 + k] as f64)).collect()
}

fn mats3(t: &Tensor) -> Vec<Matrix3<f64>> {
    common::host(t).chunks(9).map(|c| Matrix3::from_fn(|r, k| c[r * 3 + k] as f64)).collect()
}

fn w2c_tensor(m: &[Matrix3x4<f64>]) -> Tensor {
    let v: Vec<f32> = m.iter().flat_map(|e| (0..3).flat_map(move |r| (0..4).map(move |c| e[(r, c)] as f32))).collect();
    Tensor::from_vec(v, (m.len(), 3, 4), &Device::Cpu).unwrap()
}

#[test]
fn camera_conditioning_and_alignment_match_reference() {
    let (model, reference) = load("anyview");
    let images = reference.get("input.images").unwrap().squeeze(0).unwrap().to_device(&common::test_device()).unwrap();
    let input_w2c = mats4(&reference.get("cond.extrinsics_in").unwrap());
    let input_k = mats3(&reference.get("cond.intrinsics_in").unwrap());
    let normed = normalize_extrinsics(&input_w2c).unwrap();
    let normed_t: Vec<f32> = normed.iter().flat_map(|m| (0..4).flat_map(move |r| (0..4).map(move |c| m[(r, c)] as f32))).collect();
    assert_close(
        "normalised extrinsics",
        &Tensor::from_vec(normed_t, (normed.len(), 4, 4), &Device::Cpu).unwrap(),
        &reference.get("cond.extrinsics_norm").unwrap(),
        feature_tol(),
    );
    let condition: Vec<_> = normed.iter().zip(&input_k).map(|(e, k)| (e.fixed_view::<3, 4>(0, 0).into_owned(), *k)).collect();
    let mut ours = OurTrace::new();
    let out = model.forward(&images, Some(&condition), &NetOptions::default(), Some(&mut ours)).unwrap();
    assert_eq!(out.reference_view, 0, "conditioning disables the reference-view reordering");
    assert_close("cam_enc tokens", &ours["cond.cam_enc"], &reference.get("cond.cam_enc").unwrap(), feature_tol());
    assert_close("depth", &out.depth, &reference.get("cond.depth").unwrap(), output_tol());
    assert_close("depth_conf", &out.depth_conf, &reference.get("cond.depth_conf").unwrap(), output_tol());
    assert_close("pose_enc", out.pose_enc.as_ref().unwrap(), &reference.get("cond.pose_enc").unwrap(), output_tol());
    let (e, _) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("cond.extrinsics").unwrap(), output_tol());

    // API post-processing: Umeyama Sim(3) onto the predicted poses, user extrinsics kept, depth rescaled.
    let predicted: Vec<Matrix3x4<f64>> = out.cameras.as_ref().unwrap().iter().map(|(e, _)| *e).collect();
    let input: Vec<Matrix3x4<f64>> = input_w2c.iter().map(|m| m.fixed_view::<3, 4>(0, 0).into_owned()).collect();
    let aligned = align_to_input_extrinsics(&predicted, &input, true).unwrap();
    assert_close("aligned extrinsics", &w2c_tensor(&aligned.extrinsics), &reference.get("cond.aligned_extrinsics").unwrap(), output_tol());
    let depth = (out.depth / aligned.depth_divisor).unwrap();
    assert_close("aligned depth", &depth, &reference.get("cond.aligned_depth").unwrap(), output_tol());
}

#[test]
fn ray_pose_from_our_rays_matches_reference() {
    let (model, reference) = load("anyview");
    let (out, _) = run(&model, &reference, &NetOptions::default());
    let ray = out.ray.as_ref().unwrap();
    let (s, h, w, _) = ray.dims4().unwrap();
    let (_, _, ih, iw) = reference.get("input.images").unwrap().squeeze(0).unwrap().dims4().unwrap();
    let table: Vec<Vec<usize>> = reference
        .get("raypose.sample_idx")
        .unwrap()
        .to_vec2::<i64>()
        .unwrap()
        .into_iter()
        .map(|r| r.into_iter().map(|v| v as usize).collect())
        .collect();
    assert_eq!(reference.index("raypose.randperm_count").unwrap(), table.len(), "only the hypothesis table was drawn");
    let mut sampler = RecordedPermutations::from_table_and_permutations(&table, candidate_count(h * w), vec![]).unwrap();
    let cams = ray_pose_cameras(
        &common::host(ray),
        &common::host(out.ray_conf.as_ref().unwrap()),
        s,
        h,
        w,
        ih,
        iw,
        &mut sampler,
    )
    .unwrap();
    let e: Vec<Matrix3x4<f64>> = cams.iter().map(|c| c.0).collect();
    let k: Vec<f32> = cams.iter().flat_map(|c| c.1.transpose().as_slice().iter().map(|&v| v as f32).collect::<Vec<_>>()).collect();
    assert_close("ray-pose extrinsics", &w2c_tensor(&e), &reference.get("raypose.extrinsics").unwrap(), common::device_tol(1e-4));
    assert_close("ray-pose intrinsics", &Tensor::from_vec(k, (s, 3, 3), &Device::Cpu).unwrap(), &reference.get("raypose.intrinsics").unwrap(), common::device_tol(1e-4));
}

#[test]
fn world_points_match_reference_exporter() {
    let (model, reference) = load("anyview");
    let (out, _) = run(&model, &reference, &NetOptions::default());
    let (s, h, w) = out.depth.dims3().unwrap();
    let depth = common::host(&out.depth);
    let mut pts = Vec::new();
    for (v, (e, k)) in out.cameras.as_ref().unwrap().iter().enumerate() {
        let p = nodrift3r::geometry::extrinsics::depth_to_world_points(&depth[v * h * w..(v + 1) * h * w], e, k, h, w).unwrap();
        pts.extend(p.into_iter().flatten());
    }
    let ours = Tensor::from_vec(pts, (s, h, w, 3), &Device::Cpu).unwrap();
    assert_close("world points", &ours, &reference.get("world_points").unwrap(), output_tol());
}

#[test]
fn bf16_checkpoints_load_into_f32_exactly() {
    // The same weights stored as bf16 and as their exact f32 values give identical outputs.
    let src = common::fixture_dir("da3/anyview");
    let tensors = candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    let root = std::env::temp_dir().join(format!("nodrift3r-bf16-{}", std::process::id()));
    let mut outputs = Vec::new();
    for dtype in [candle_core::DType::BF16, candle_core::DType::F32] {
        let dir = root.join(format!("{dtype:?}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
        let converted: std::collections::HashMap<String, Tensor> = tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.to_dtype(candle_core::DType::BF16).unwrap().to_dtype(dtype).unwrap()))
            .collect();
        candle_core::safetensors::save(&converted, dir.join("model.safetensors")).unwrap();
        let model = Da3Model::load(dir.to_str().unwrap(), &common::test_device()).unwrap();
        let reference = Trace::load("da3/anyview/trace.safetensors").unwrap();
        outputs.push(run(&model, &reference, &NetOptions::default()).0.depth);
    }
    let _ = std::fs::remove_dir_all(&root);
    assert_eq!(common::host(&outputs[0]), common::host(&outputs[1]));
}

#[test]
fn gaussians_match_reference() {
    let (model, reference) = load("anyview");
    let images = reference.get("gs_small.input.images").unwrap().squeeze(0).unwrap().to_device(&common::test_device()).unwrap();
    let opts = NetOptions { infer_gs: true, ..NetOptions::default() };
    let out = model.forward(&images, None, &opts, None).unwrap();
    assert_close("depth", &out.depth, &reference.get("gs_small.depth").unwrap(), output_tol());
    let (e, _) = cameras_tensors(&out);
    assert_close("extrinsics", &e, &reference.get("gs_small.extrinsics").unwrap(), output_tol());
    let raw = out.gaussians_raw.as_ref().unwrap();
    assert_close("raw gs", &raw.raw_gs, &reference.get("gs_small.gs.raw").unwrap(), output_tol());
    assert_close("raw gs conf", &raw.raw_gs_conf, &reference.get("gs_small.gs.raw_conf").unwrap(), output_tol());
    let g = out.gaussians.as_ref().unwrap();
    for (name, ours) in [
        ("means", &g.means),
        ("scales", &g.scales),
        ("rotations", &g.rotations),
        ("harmonics", &g.harmonics),
        ("opacities", &g.opacities),
    ] {
        let tol = if name == "rotations" { rotation_tol() } else { output_tol() };
        assert_close(name, ours, &reference.get(&format!("gs_small.gs.{name}")).unwrap(), tol);
    }
}
