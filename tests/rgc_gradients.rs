//! The acceptance test of the differentiable path: a tiny RGC model in f64 on the CPU, the rasterizer's f64 reference
//! inside the render op, and the paper's whole objective (MSE + LPIPS of the rendered context views, Huber on the
//! pose encoding, ray-map MSE), also with a held-out target view rendered from its true camera. Its gradient with
//! respect to sampled weights of every module equals central finite differences; every trainable parameter receives
//! a gradient unless it is structurally unused; and the f32 model with its fast paths agrees with f64.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use nodrift3r::model::lifting::{camera_tensors, rays_from_cameras};
use nodrift3r::model::checkpoint::backward;
use nodrift3r::model::net::Da3Model;
use nodrift3r::model::rgc_init::init_checkpoint;
use nodrift3r::train::losses::LossWeights;
use nodrift3r::train::objective::{Clip, Objective, RenderIntrinsics, Targets};
use nodrift3r::train::render_op::{Intrinsics, RasterBackend, SplatRenderer};
use nodrift3r::lpips::{Lpips, Net};
use nodrift3r::weights::{RandomWeights, StrictLoader, TrainableVars};
use splat_wgpu::RenderOptions;

const H: usize = 28;
const W: usize = 42;
const VIEWS: usize = 2;

struct Setup {
    model: Da3Model,
    vars: TrainableVars,
    images: Tensor,
    target_rgb: Tensor,
    gt_pose: Tensor,
    gt_rays: Tensor,
    /// ground-truth context w2c [V, 3, 4]
    gt_w2c: Tensor,
    held_out: HeldOut,
}

/// A view the model does not see (the objective's `Targets`): the third example photo, from a camera at the first
/// view's centre turned 3° about y. The objective scales target translations by the predicted over the true context
/// cameras' spread, a number of the step without gradient (by design); this camera's translation is 0, so that
/// factor cannot move it between the ±ε evaluations, and finite differences see the function the analytic
/// gradient differentiates.
struct HeldOut {
    /// [1, H, W, 3]
    rgb: Tensor,
    /// [1, 3, 4]
    w2c: Tensor,
    intrinsics: Vec<Intrinsics>,
}

const F: f64 = 40.0;

/// Example photo `i` at W x H, channels first, in [0, 1].
fn photo(i: usize) -> Vec<f64> {
    let img = image::open(common::fixture_dir(&format!("examples/view_{i}.jpg"))).unwrap().to_rgb8();
    let img = image::imageops::resize(&img, W as u32, H as u32, image::imageops::FilterType::Triangle);
    (0..3).flat_map(|c| img.pixels().map(move |p| p[c] as f64 / 255.0)).collect()
}

/// Ground truth: two photos of the bundled examples, cameras 0.1 apart with f = 40 px, and the held-out view.
fn setup(dtype: DType, dev: &Device) -> Setup {
    // a folder per call: tests of one binary run in parallel threads of one process
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, Ordering::SeqCst);
    let dir = std::env::temp_dir().join(format!("nodrift3r-rgc-grad-{}-{call}-{dtype:?}-{:?}", std::process::id(), dev.location()));
    let _ = std::fs::remove_dir_all(&dir);
    init_checkpoint(common::fixture_dir("da3/swiglu").to_str().unwrap(), &dir, 1, 11).unwrap();
    let cfg = nodrift3r::config::ModelConfig::from_file(&dir.join("config.json")).unwrap();
    let (loader, vars) = StrictLoader::trainable(&dir.join("model.safetensors"), dtype, dev).unwrap();
    let model = Da3Model::new(loader.vb.clone(), &cfg).unwrap();
    loader.finish().unwrap();

    let rgb = Tensor::from_vec((0..VIEWS).flat_map(photo).collect::<Vec<f64>>(), (VIEWS, 3, H, W), dev).unwrap();
    let mean = Tensor::new(&[0.485f64, 0.456, 0.406], dev).unwrap().reshape((1, 3, 1, 1)).unwrap();
    let std = Tensor::new(&[0.229f64, 0.224, 0.225], dev).unwrap().reshape((1, 3, 1, 1)).unwrap();
    let images = rgb.broadcast_sub(&mean).unwrap().broadcast_div(&std).unwrap().to_dtype(dtype).unwrap();

    let k = nalgebra::Matrix3::new(F, 0.0, W as f64 / 2.0, 0.0, F, H as f64 / 2.0, 0.0, 0.0, 1.0);
    let mut second = nalgebra::Matrix3x4::identity();
    second[(0, 3)] = -0.1;
    let cams = [(nalgebra::Matrix3x4::identity(), k), (second, k)];
    let enc: Vec<f64> = cams.iter().flat_map(|(e, k)| nodrift3r::geometry::extri_intri_to_pose_encoding(e, k, H, W)).collect();
    let gt_pose = Tensor::from_vec(enc, (VIEWS, 9), dev).unwrap().to_dtype(dtype).unwrap();
    let (e, kt) = camera_tensors(&cams, dtype, dev).unwrap();
    let (rh, rw) = (8 * H / 14, 8 * W / 14);
    let gt_rays = rays_from_cameras(&e, &kt, rh, rw, H, W).unwrap();

    let turn = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), 3f64.to_radians());
    let w2c: Vec<f64> = (0..3).flat_map(|r| (0..4).map(move |c| if c < 3 { turn.matrix()[(r, c)] } else { 0.0 })).collect();
    let held_out = HeldOut {
        rgb: Tensor::from_vec(photo(2), (1, 3, H, W), dev).unwrap().permute((0, 2, 3, 1)).unwrap().to_dtype(dtype).unwrap(),
        w2c: Tensor::from_vec(w2c, (1, 3, 4), dev).unwrap().to_dtype(dtype).unwrap(),
        intrinsics: vec![Intrinsics { fx: F, fy: F, cx: W as f64 / 2.0, cy: H as f64 / 2.0 }],
    };
    let target_rgb = rgb.permute((0, 2, 3, 1)).unwrap().to_dtype(dtype).unwrap();
    Setup { model, vars, images, target_rgb, gt_pose, gt_rays, gt_w2c: e, held_out }
}

/// The paper's objective (MSE + LPIPS of the context views rendered from the predicted cameras and, `with_target`,
/// of the held-out view from its true camera; Huber on the pose encoding, ray-map MSE), evaluated by the library's
/// `Objective`. Returns the loss and the intrinsics the context views were rendered with.
fn objective(s: &Setup, backend: RasterBackend, intrinsics: &RenderIntrinsics, with_target: bool) -> (Tensor, Vec<Intrinsics>) {
    let objective = Objective {
        weights: LossWeights::default(),
        renderer: SplatRenderer { backend, options: RenderOptions::default(), width: W, height: H },
        lpips: Some(lpips(s.images.dtype(), s.images.device())),
    };
    let h = &s.held_out;
    let targets = with_target.then(|| Targets { rgb: &h.rgb, w2c: &h.w2c, intrinsics: &h.intrinsics, context_w2c: &s.gt_w2c });
    let clip = Clip { images: &s.images, target_rgb: &s.target_rgb, gt_pose: Some(&s.gt_pose), gt_rays: Some(&s.gt_rays), targets };
    let terms = objective.evaluate(&s.model, &clip, intrinsics).unwrap();
    assert!(terms.lpips.is_some() && terms.cam.is_some() && terms.ray.is_some(), "every term takes part");
    assert_eq!(terms.rendered.dim(0).unwrap(), VIEWS + usize::from(with_target), "the held-out view is rendered with the context views");
    assert_eq!(terms.target_scale.is_some(), with_target);
    // the objective appends the targets' own intrinsics after the context views'
    (terms.total, terms.intrinsics[..VIEWS].to_vec())
}

/// LPIPS-VGG with seeded random weights: the test checks the gradient path, not the metric's values (those are
/// checked against the `lpips` package in tests/lpips.rs).
fn lpips(dtype: DType, dev: &Device) -> Lpips {
    let vb = candle_nn::VarBuilder::from_backend(Box::new(RandomWeights::new(5, 0.05)), dtype, dev.clone());
    Lpips::new(Net::Vgg, vb).unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// Parameters the objective cannot reach, with the reason.
fn structurally_unused(name: &str) -> Option<&'static str> {
    if name.starts_with("model.cam_enc.") {
        return Some("the camera encoder only runs when known cameras condition the model");
    }
    for level in 0..3 {
        if name.contains(&format!("output_conv1_aux.{level}.")) || name.contains(&format!("output_conv2_aux.{level}.0.")) || name.contains(&format!("output_conv2_aux.{level}.5.")) {
            return Some("DualDPT reads its ray map from the finest aux level only (levels 0-2 are loaded, never used)");
        }
    }
    None
}

/// One sampled tensor per module the issue names.
const SAMPLED: &[(&str, &str)] = &[
    ("patch embedding", "model.backbone.pretrained.patch_embed.proj.weight"),
    ("position embedding", "model.backbone.pretrained.pos_embed"),
    ("local block", "model.backbone.pretrained.blocks.0.attn.qkv.weight"),
    ("global block", "model.backbone.pretrained.blocks.3.attn.qkv.weight"),
    ("global block FFN", "model.backbone.pretrained.blocks.3.mlp.w12.weight"),
    ("camera token", "model.backbone.pretrained.camera_token"),
    ("DPT neck", "model.head.projects.0.weight"),
    ("DPT fusion", "model.head.scratch.refinenet2.resConfUnit1.conv1.weight"),
    ("depth head", "model.head.scratch.output_conv2.2.weight"),
    ("ray head", "model.head.scratch.output_conv2_aux.3.5.weight"),
    ("ray head shared LayerNorm", "model.head.scratch.output_conv2_aux.0.2.weight"),
    ("Gaussian head neck", "model.gs_head.projects.2.weight"),
    ("Gaussian head output", "model.gs_head.scratch.output_conv2.2.weight"),
    ("Gaussian head image merger", "model.gs_head.images_merger.0.weight"),
    ("camera decoder", "model.cam_dec.backbone.0.weight"),
    ("camera decoder rotation", "model.cam_dec.fc_qvec.weight"),
];

/// The modules whose gradient the held-out view adds to: everything that shapes the Gaussians (not the camera
/// decoder, whose cameras only render the context views).
const SAMPLED_WITH_TARGET: &[&str] =
    &["patch embedding", "global block", "DPT fusion", "depth head", "ray head", "Gaussian head output", "Gaussian head image merger"];

/// One evaluation of the objective with its analytic gradients.
struct Analytic {
    loss: f64,
    grads: GradStore,
    /// the intrinsics the finite differences hold still: the step differentiates with the intrinsics as constants
    /// (the rasterizer has no intrinsics gradient), so the perturbed evaluations keep this step's values
    fixed: RenderIntrinsics,
}

fn analytic(s: &Setup, with_target: bool) -> Analytic {
    let (loss, intrinsics) = objective(s, RasterBackend::CpuF64, &RenderIntrinsics::Predicted, with_target);
    let grads = backward(&loss, &s.vars.vars()).unwrap();
    Analytic { loss: scalar(&loss), grads, fixed: RenderIntrinsics::Fixed(intrinsics) }
}

/// Central differences in f64 against the analytic gradient, for two elements of each `sampled` module's tensor
/// (the one with the largest gradient and the middle one). Two things bound their agreement: rounding (about
/// 1e-16·|L|/ε) and kinks (a ReLU or a rasterizer decision flipping inside [−ε, ε] averages two slopes). The bound is
/// 1e-4·(|fd| + 1e-2·gmax) + 1e-9·max(|L|, 1), gmax the tensor's largest |gradient| (so an element whose gradient is
/// tiny next to its tensor's is held to its tensor's scale, not to its own); an element that misses it at ε = 1e-6
/// is retried at ε = 1e-7, where a kink is ten times less likely to fall inside the interval.
fn assert_finite_differences_agree(s: &Setup, with_target: bool, a: &Analytic, sampled: &[&str]) {
    let l0 = a.loss.abs().max(1.0);
    let mut report = Vec::new();
    for (module, name) in SAMPLED.iter().filter(|(m, _)| sampled.contains(m)) {
        let var = s.vars.get(name).unwrap_or_else(|| panic!("no parameter {name}"));
        let g = a.grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let gmax = g.iter().fold(0f64, |m, v| m.max(v.abs()));
        let largest = (0..g.len()).max_by(|&i, &j| g[i].abs().total_cmp(&g[j].abs())).unwrap();
        let original = var.as_tensor().copy().unwrap();
        let flat = original.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for idx in [largest, g.len() / 2] {
            let at = |d: f64| {
                let mut v = flat.clone();
                v[idx] += d;
                var.set(&Tensor::from_vec(v, original.dims(), original.device()).unwrap()).unwrap();
                scalar(&objective(s, RasterBackend::CpuF64, &a.fixed, with_target).0)
            };
            let mut verdict = "FAIL";
            let mut line = String::new();
            for eps in [1e-6, 1e-7] {
                let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                let bound = 1e-4 * (fd.abs() + 1e-2 * gmax) + 1e-9 * l0;
                let err = (g[idx] - fd).abs();
                line = format!("{module} ({name}) [{idx}] ε {eps:.0e}: analytic {:.6e} fd {fd:.6e} |diff| {err:.1e} bound {bound:.1e}", g[idx]);
                if err <= bound {
                    verdict = "ok";
                    break;
                }
            }
            var.set(&original).unwrap();
            report.push(format!("{verdict} {line}"));
        }
    }
    assert_eq!(report.len(), 2 * sampled.len(), "every sampled module is in SAMPLED");
    let what = if with_target { "with the held-out view" } else { "context views only" };
    eprintln!("{what}:\n{}", report.join("\n"));
    assert!(report.iter().all(|r| r.starts_with("ok")), "gradients differ from finite differences ({what}):\n{}", report.join("\n"));
}

#[test]
fn end_to_end_gradients_equal_finite_differences() {
    let s = setup(DType::F64, &Device::Cpu);
    let a = analytic(&s, false);

    // every parameter receives a gradient, or is listed with the reason it cannot
    let mut silent = Vec::new();
    for (name, var) in s.vars.named() {
        let g = a.grads.get(var.as_tensor()).map(|g| g.abs().unwrap().max_all().unwrap()).map(|m| scalar(&m));
        match (g, structurally_unused(&name)) {
            (Some(m), None) if m > 0.0 => {}
            (None | Some(_), Some(_)) => {}
            _ => silent.push(name),
        }
    }
    assert!(silent.is_empty(), "parameters that receive no gradient: {silent:?}");

    let every: Vec<&str> = SAMPLED.iter().map(|(m, _)| *m).collect();
    assert_finite_differences_agree(&s, false, &a, &every);
}

/// The target branch: the held-out view rendered from its true camera joins the RGB terms (objective.rs's
/// `Targets`; `finetune --targets`), and the gradient through it equals finite differences too.
#[test]
fn with_a_held_out_view_gradients_equal_finite_differences() {
    let s = setup(DType::F64, &Device::Cpu);
    assert_finite_differences_agree(&s, true, &analytic(&s, true), SAMPLED_WITH_TARGET);
}

/// f32 on the test device (`NODRIFT3R_TEST_DEVICE`: the CPU's fast paths, the generic ones under
/// `NODRIFT3R_GENERIC_OPS=1`, or CUDA) against f64 on the CPU: relative L2 difference of every parameter's gradient
/// at most 1e-3 (measured on the CPU: ~1e-5; the bound leaves room for the GPU's summation orders).
#[test]
fn f32_fast_paths_agree_with_f64_gradients() {
    let s64 = setup(DType::F64, &Device::Cpu);
    let s32 = setup(DType::F32, &common::test_device());
    let g64 = backward(&objective(&s64, RasterBackend::CpuF64, &RenderIntrinsics::Predicted, false).0, &s64.vars.vars()).unwrap();
    let g32 = backward(&objective(&s32, RasterBackend::CpuF32, &RenderIntrinsics::Predicted, false).0, &s32.vars.vars()).unwrap();
    let mut worst = (0f64, String::new());
    for (name, v64) in s64.vars.named() {
        let Some(a) = g64.get(v64.as_tensor()) else { continue };
        let b = g32.get(s32.vars.get(&name).unwrap().as_tensor()).unwrap_or_else(|| panic!("{name}: f32 lost the gradient"));
        let (a, b) = (a.flatten_all().unwrap().to_vec1::<f64>().unwrap(), b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap());
        let norm = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm == 0.0 {
            continue;
        }
        let diff = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt() / norm;
        if diff > worst.0 {
            worst = (diff, name);
        }
    }
    eprintln!("worst f32-vs-f64 gradient difference: {:.2e} ({})", worst.0, worst.1);
    assert!(worst.0 <= 1e-3, "f32 gradients differ from f64 by {:.2e} in {}", worst.0, worst.1);
}

/// The evaluation mode: a network built from the detached trainable tensors records no graph, takes the fast
/// paths, and computes what the trainable one computes.
#[test]
fn evaluation_mode_builds_no_graph_and_agrees() {
    let s = setup(DType::F32, &common::test_device());
    let cfg = nodrift3r::config::ModelConfig::Single(s.model.main_net().config().clone());
    let eval = Da3Model::new(s.vars.detached_var_builder(DType::F32, &common::test_device()), &cfg).unwrap();
    let opts = nodrift3r::model::net::NetOptions { infer_gs: true, ..Default::default() };
    let train_out = s.model.forward(&s.images, None, &opts, None).unwrap();
    let eval_out = eval.forward(&s.images, None, &opts, None).unwrap();
    assert!(train_out.depth.track_op(), "the trainable model records its graph");
    for (name, a, b) in [
        ("depth", &train_out.depth, &eval_out.depth),
        ("ray", train_out.ray.as_ref().unwrap(), eval_out.ray.as_ref().unwrap()),
        ("means", &train_out.gaussians.as_ref().unwrap().means, &eval_out.gaussians.as_ref().unwrap().means),
        ("pose", train_out.pose_enc.as_ref().unwrap(), eval_out.pose_enc.as_ref().unwrap()),
    ] {
        assert!(!b.track_op(), "{name}: the evaluation model must not record a graph");
        let e = common::rel_err(b, a);
        assert!(e < 1e-4, "{name}: evaluation and training forwards differ by {e:.2e}");
    }
}

/// Which implementations a training step dispatches (the objective and its backward, f32): the device-generic
/// custom ops always (checkpointed blocks and heads, recomputing attention, the render bridge); CPU kernels on the
/// CPU, and none at all in the generic-path mode (`NODRIFT3R_GENERIC_OPS=1`, where a CUDA tensor's paths run).
#[test]
fn a_training_step_dispatches_the_paths_its_mode_says() {
    use nodrift3r::model::dispatch::{counts_of, generic_mode, PathKind};
    let s = setup(DType::F32, &Device::Cpu);
    let (loss, _) = objective(&s, RasterBackend::CpuF32, &RenderIntrinsics::Predicted, false);
    backward(&loss, &s.vars.vars()).unwrap();
    let generic = counts_of(PathKind::Generic);
    let cpu = counts_of(PathKind::CpuKernel);
    eprintln!("generic ops mode: {}; dispatches: {}", generic_mode(), nodrift3r::model::dispatch::summary());
    for op in ["checkpoint", "recomputed-attention", "splat-render"] {
        assert!(generic.get(op).is_some_and(|&n| n > 0), "generic op {op} never dispatched: {generic:?}");
    }
    if generic_mode() {
        assert!(cpu.is_empty(), "CPU kernels ran in generic ops mode: {cpu:?}");
    } else {
        for op in [
            "conv2d", "conv2d-relu", "cpu-attention", "cpu-attention-backward", "parallel-gelu-erf", "parallel-gelu-erf-backward",
            "fused-layer-norm", "fused-layer-norm-backward", "f32-linear-backward", "add-scaled-backward", "lpips-max-pool2d",
            "lpips-normalize-channels", "bilinear-upsample-backward",
        ] {
            assert!(cpu.get(op).is_some_and(|&n| n > 0), "CPU kernel {op} not counted: {cpu:?}");
        }
    }
}
