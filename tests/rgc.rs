//! RGC checkpoints: made from a DA3 checkpoint (a fresh Gaussian head whose neck is copied from the depth head, or
//! DA3-GIANT's own head with its adapter's parameterisation), loaded strictly as normal model folders, and exported by
//! `reconstruct --export gs_ply` and in results.npz.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use nodrift3r::model::gs_adapter::{GaussianAdapter, GaussianAdapterConfig};
use nodrift3r::model::lifting::{lift, upsample_rays};
use nodrift3r::model::net::{Da3Model, NetOptions};
use nodrift3r::model::ref_view::RefViewStrategy;
use nodrift3r::model::rgc_init::init_checkpoint;

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nodrift3r-rgc-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn images(views: usize, h: usize, w: usize) -> Tensor {
    Tensor::randn(0f32, 1.0, (views, 3, h, w), &Device::Cpu).unwrap()
}

fn opts() -> NetOptions {
    NetOptions { infer_gs: true, strategy: RefViewStrategy::First, ..Default::default() }
}

/// Means of an RGC output recomputed from its own ray map and depth: `o + D·d` on the depth grid.
fn check_lifted(model: &Da3Model, views: usize, h: usize, w: usize) {
    let out = model.forward(&images(views, h, w), None, &opts(), None).unwrap();
    let g = out.gaussians.expect("RGC models export Gaussians");
    assert_eq!(g.means.dims(), &[1, views * h * w, 3]);
    let expected = lift(&upsample_rays(out.ray.as_ref().unwrap(), h, w).unwrap(), &out.depth).unwrap();
    let d = (g.means.reshape((views, h, w, 3)).unwrap() - expected).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    let q = g.rotations.sqr().unwrap().sum(2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(q.iter().all(|n| (n - 1.0).abs() < 1e-5), "rotations must be unit quaternions");
    let o = g.opacities.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(o.iter().all(|a| *a > 0.0 && *a < 1.0));
    let s = g.scales.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(s.iter().all(|v| v.is_finite() && *v > 0.0));
}

#[test]
fn a_fresh_gaussian_head_copies_the_depth_neck_and_loads_strictly() {
    let out = temp_dir("fresh");
    let init = init_checkpoint(common::fixture_dir("da3/swiglu").to_str().unwrap(), &out, 1, 7).unwrap();
    assert!(init.rgc.colour_residual && init.rgc.sh_degree == 1 && init.rgc.skip_channels == 0 && !init.rgc.kept_head);
    for needle in ["projects.0.weight", "resize_layers.0.weight", "scratch.layer4_rn.weight", "scratch.refinenet1.out_conv.weight", "scratch.output_conv1.weight", "scratch.output_conv2.0.weight"] {
        assert!(init.copied.iter().any(|k| k.ends_with(needle)), "{needle} should be copied from the depth head");
    }
    for needle in ["images_merger.0.weight", "images_merger.4.bias", "scratch.output_conv2.2.weight", "scratch.output_conv2.2.bias"] {
        assert!(init.initialised.iter().any(|k| k.ends_with(needle)), "{needle} should be new");
    }
    // the copy is a real copy of the depth head's tensor
    let st = candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
    let a = st["model.gs_head.projects.1.weight"].to_dtype(DType::F32).unwrap();
    let b = st["model.head.projects.1.weight"].to_dtype(DType::F32).unwrap();
    assert_eq!(a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    let bias = st["model.gs_head.scratch.output_conv2.2.bias"].to_vec1::<f32>().unwrap();
    assert_eq!(bias.len(), 3 + 4 + 3 * 4 + 1);
    assert_eq!(*bias.last().unwrap(), 2.0);
    let model = Da3Model::load(out.to_str().unwrap(), &Device::Cpu).unwrap();
    assert!(model.main_net().config().rgc.is_some());
    check_lifted(&model, 2, 28, 42);
    assert!(init_checkpoint(out.to_str().unwrap(), &temp_dir("twice"), 1, 7).is_err(), "an RGC model cannot be converted again");
}

#[test]
fn da3_giant_style_heads_keep_their_adapter_parameterisation() {
    let out = temp_dir("giant");
    let init = init_checkpoint(common::fixture_dir("da3/anyview").to_str().unwrap(), &out, 0, 1).unwrap();
    assert_eq!((init.rgc.sh_degree, init.rgc.skip_channels, init.rgc.colour_residual, init.rgc.kept_head), (2, 2, false, true));
    assert!(init.copied.is_empty() && init.initialised.is_empty(), "the giant head is kept as it is");
    let model = Da3Model::load(out.to_str().unwrap(), &Device::Cpu).unwrap();
    check_lifted(&model, 3, 28, 28);
}

/// An RGC model made from DA3-GIANT starts from DA3's own Gaussians (issue 20). On the GIANT parity fixture's
/// Gaussian input, its scales, rotations (the adapter's (x, y, z, w) array), SH and opacities are what DA3-GIANT's
/// adapter makes of the same head output and predicted cameras, to 1e-5, and so the reference's (`gs_small.gs.*`)
/// to the parity bounds of tests/parity.rs. Only the centres differ: `o + D·d` from the ray map and depth.
#[test]
fn a_kept_giant_head_starts_from_da3s_own_gaussians() {
    let dir = temp_dir("kept");
    let init = init_checkpoint(common::fixture_dir("da3/anyview").to_str().unwrap(), &dir, 0, 1).unwrap();
    assert!(init.rgc.kept_head && !init.rgc.colour_residual);
    let dev = common::test_device();
    let model = Da3Model::load(dir.to_str().unwrap(), &dev).unwrap();
    assert!(model.main_net().config().rgc.as_ref().unwrap().kept_head, "the flag survives config.json");
    let trace = common::Trace::load("da3/anyview/trace.safetensors").unwrap();
    let images = trace.get("gs_small.input.images").unwrap().squeeze(0).unwrap().to_device(&dev).unwrap();
    let (_, _, h, w) = images.dims4().unwrap();
    let opts = NetOptions { infer_gs: true, ..NetOptions::default() }; // saddle_balanced, as the trace
    let out = model.forward(&images, None, &opts, None).unwrap();
    let g = out.gaussians.as_ref().unwrap();
    let raw = out.gaussians_raw.as_ref().unwrap();
    common::assert_close("raw gs", &raw.raw_gs, &trace.get("gs_small.gs.raw").unwrap(), common::device_tol(3e-5));
    // the fixture's adapter is DA3-GIANT's (sh 2, both offsets, scales 1e-5..30)
    let adapter = GaussianAdapter::new(GaussianAdapterConfig::default())
        .unwrap()
        .forward(out.cameras.as_ref().unwrap(), &out.depth, &raw.raw_gs, &raw.raw_gs_conf, 1, None)
        .unwrap();
    for (name, ours, theirs) in [
        ("scales", &g.scales, &adapter.scales),
        ("rotations", &g.rotations, &adapter.rotations),
        ("harmonics", &g.harmonics, &adapter.harmonics),
        ("opacities", &g.opacities, &adapter.opacities),
    ] {
        assert_eq!(ours.dims(), theirs.dims(), "{name}");
        common::assert_close(name, ours, theirs, common::device_tol(1e-5));
        // normalising short raw quaternions amplifies last-ulp head differences (tests/parity.rs)
        let tol = if name == "rotations" { 5e-5 } else { 3e-5 };
        let reference = trace.get(&format!("gs_small.gs.{name}")).unwrap();
        common::assert_close(&format!("{name} vs reference"), ours, &reference, common::device_tol(tol));
    }
    let expected = lift(&upsample_rays(out.ray.as_ref().unwrap(), h, w).unwrap(), &out.depth).unwrap();
    common::assert_close("means = o + D·d", &g.means.reshape(expected.dims()).unwrap(), &expected, 1e-6);
}

/// results.npz carries every Gaussian, unpruned, under the same keys for RGC models (kept and fresh heads, written
/// with `npz` alone) as for DA3-GIANT's adapter.
#[test]
fn results_npz_carries_every_gaussian() {
    let kept = temp_dir("npz-kept");
    init_checkpoint(common::fixture_dir("da3/anyview").to_str().unwrap(), &kept, 0, 1).unwrap();
    let fresh = temp_dir("npz-fresh");
    init_checkpoint(common::fixture_dir("da3/swiglu").to_str().unwrap(), &fresh, 0, 1).unwrap();
    for (model, export, d_sh) in [(kept, "npz", 9), (fresh, "npz", 1), (common::fixture_dir("da3/anyview"), "npz,gs_ply", 9)] {
        let out = temp_dir("npz-out");
        let o = Command::new(env!("CARGO_BIN_EXE_nodrift3r"))
            .arg("reconstruct")
            .arg(common::fixture_dir("examples"))
            .arg("--model")
            .arg(&model)
            .arg("-o")
            .arg(&out)
            .args(["--export", export, "--process-res", "56"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let a: std::collections::HashMap<String, Tensor> = Tensor::read_npz(out.join("results.npz")).unwrap().into_iter().collect();
        let (v, h, w) = a["depth"].dims3().unwrap();
        let n = v * h * w;
        let what = model.display();
        assert_eq!(a["gaussians_means"].dims(), &[n, 3], "{what}");
        assert_eq!(a["gaussians_scales"].dims(), &[n, 3], "{what}");
        assert_eq!(a["gaussians_rotations"].dims(), &[n, 4], "{what}");
        assert_eq!(a["gaussians_harmonics"].dims(), &[n, 3, d_sh], "{what}");
        assert_eq!(a["gaussians_opacities"].dims(), &[n], "{what}");
    }
}

fn reconstruct(model: &Path, out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_nodrift3r"))
        .args(["reconstruct"])
        .arg(common::fixture_dir("examples"))
        .arg("--model")
        .arg(model)
        .arg("-o")
        .arg(out)
        .args(["--export", "gs_ply,cameras", "--process-res", "56"])
        .output()
        .unwrap()
}

#[test]
fn reconstruct_exports_rgc_gaussians() {
    let model = temp_dir("cli-model");
    let o = Command::new(env!("CARGO_BIN_EXE_nodrift3r"))
        .args(["rgc-init", "--model"])
        .arg(common::fixture_dir("da3/swiglu"))
        .arg("-o")
        .arg(&model)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("copied from the depth head"));
    let out = temp_dir("cli-out");
    let o = reconstruct(&model, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let splats = splat_wgpu::ply::read_ply(&out.join("gaussians.ply")).unwrap();
    assert!(!splats.is_empty());
    for q in &splats.quats_wxyz {
        let n = q.iter().map(|v| v * v).sum::<f32>();
        assert!((n - 1.0).abs() < 1e-4);
    }
    // a broken rgc block is named
    let cfg = model.join("config.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    v["rgc"]["sh_degree"] = serde_json::json!(7);
    std::fs::write(&cfg, v.to_string()).unwrap();
    let o = reconstruct(&model, &temp_dir("cli-bad"));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("sh_degree") && err.contains("config.json"), "{err}");
    // converting a metric model (no ray head) is refused with the file named
    let o = Command::new(env!("CARGO_BIN_EXE_nodrift3r")).args(["rgc-init", "--model"]).arg(common::fixture_dir("da3/metric")).arg("-o").arg(temp_dir("cli-metric")).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("config.json") && err.contains("DualDPT"), "{err}");
}
