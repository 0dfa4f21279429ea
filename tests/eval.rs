//! `nodrift3r eval` end to end on a synthetic walk (two tiny models: the any-view fixture with DA3's own Gaussians
//! and an RGC model), and the target-pose refinement on a scene with exact cameras.

mod common;

use std::process::Command;

use candle_core::{Device, Tensor};
use nalgebra::{Matrix4, Rotation3, Vector3};
use nodrift3r::data::synthetic::{generate, path_pose, room, CameraPath, SyntheticSpec};
use nodrift3r::eval::refine::{refine_pose, RefineOptions};
use nodrift3r::train::render_op::{pack_gaussians, Intrinsics, RasterBackend, SplatRenderer};

const BIN: &str = env!("CARGO_BIN_EXE_nodrift3r");

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("nodrift3r-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn eval_writes_metrics_table_plot_and_renders_for_every_model_and_view_count() {
    let dir = temp("run");
    let spec = SyntheticSpec {
        frames: 24,
        width: 56,
        height: 42,
        path: CameraPath::Orbit,
        fov_deg: 70.0,
        texture: common::fixture_dir("examples/view_2.jpg"),
        resolution: 60,
        seed: 0,
    };
    generate(&spec, &dir.join("data/orbit")).unwrap();
    let rgc = dir.join("rgc");
    let o = Command::new(BIN).args(["rgc-init", "--model", common::fixture_dir("da3/swiglu").to_str().unwrap(), "-o"]).arg(&rgc).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = dir.join("out");
    let o = Command::new(BIN)
        .args(["eval", "--model", common::fixture_dir("da3/anyview").to_str().unwrap(), "--model", rgc.to_str().unwrap()])
        .args(["--model", common::fixture_dir("da3/swiglu").to_str().unwrap()])
        .args(["--data", dir.join("data").to_str().unwrap(), "--views", "3,6", "--targets", "2", "--res", "56", "--renderer", "cpu", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");

    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let models = doc["models"].as_array().unwrap();
    assert_eq!(models.len(), 3);
    // a DA3 model without a Gaussian head: pose and depth only
    let plain = &models[2]["views"]["6"]["mean"];
    assert!(plain["psnr"].is_null() && plain["pose"]["first_view"]["auc@10"].is_number() && plain["depth"]["abs_rel"].is_number());
    for m in &models[..2] {
        for v in ["3", "6"] {
            let mean = &m["views"][v]["mean"];
            let psnr = mean["psnr"].as_f64().expect("both models render targets");
            assert!(psnr > 3.0 && psnr < 60.0, "{psnr}");
            let ssim = mean["ssim"].as_f64().unwrap();
            assert!((-1.0..=1.0).contains(&ssim));
            let lpips = mean["lpips"].as_f64().unwrap();
            assert!(lpips > 0.0 && lpips < 1.5);
            for key in ["auc@5", "auc@10", "auc@20", "mean_error_deg"] {
                assert!(mean["pose"]["first_view"][key].is_number(), "{key}");
            }
            for key in ["auc@3", "auc@5", "auc@10", "auc@20", "auc@30"] {
                let a = mean["pose"]["all_pairs"][key].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&a));
            }
            assert!(mean["depth"]["abs_rel"].as_f64().unwrap() >= 0.0, "the synthetic scene has true depth");
            let scenes = m["views"][v]["scenes"].as_array().unwrap();
            assert_eq!(scenes.len(), 1);
            assert_eq!(scenes[0]["context"].as_array().unwrap().len(), v.parse::<usize>().unwrap());
            assert_eq!(scenes[0]["images"].as_array().unwrap().len(), 2);
        }
    }
    assert_eq!(doc["protocol"]["target_cameras"], "aligned");
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert_eq!(table.lines().filter(|l| ["| anyview", "| rgc", "| swiglu"].iter().any(|m| l.starts_with(m))).count(), 6, "{table}");
    let plot = image::open(out.join("drift.png")).unwrap();
    assert_eq!((plot.width(), plot.height()), (1200, 720));
    let render = image::open(out.join("renders/rgc/6-views/orbit").read_dir().unwrap().next().unwrap().unwrap().path()).unwrap();
    assert_eq!((render.width(), render.height()), (2 * 56 + 4, 42), "render beside its target");

    // a model without cameras / a bad view count are refused with a clear line
    let o = Command::new(BIN)
        .args(["eval", "--model", rgc.to_str().unwrap(), "--data", dir.join("data").to_str().unwrap(), "--views", "30", "-o"])
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("24 frames"), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn refinement_recovers_a_perturbed_target_pose() {
    let texture = image::open(common::fixture_dir("examples/view_0.jpg")).unwrap().to_rgb8();
    let scene = room(&texture, 60);
    let n = scene.len();
    let t = |v: Vec<f32>, shape: (usize, usize)| Tensor::from_vec(v, shape, &Device::Cpu).unwrap();
    let packed = pack_gaussians(
        &t(scene.means.iter().flatten().copied().collect(), (n, 3)),
        &t(scene.quats_wxyz.iter().flatten().copied().collect(), (n, 4)),
        &t(scene.scales.iter().flatten().copied().collect(), (n, 3)),
        &Tensor::from_vec(scene.opacities.clone(), n, &Device::Cpu).unwrap(),
        &Tensor::from_vec(scene.sh.iter().flatten().copied().collect::<Vec<f32>>(), (n, 1, 3), &Device::Cpu).unwrap(),
    )
    .unwrap();
    let (w, h) = (48usize, 36usize);
    let intr = Intrinsics { fx: 34.0, fy: 34.0, cx: 24.0, cy: 18.0 };
    let renderer = SplatRenderer { backend: RasterBackend::CpuF32, options: Default::default(), width: w, height: h };
    let truth = path_pose(CameraPath::Forward, 2, 10, &[0.0; 6]);
    let cam = |m: &Matrix4<f64>| t((0..3).flat_map(|r| (0..4).map(move |c| m[(r, c)] as f32)).collect(), (3, 4)).unsqueeze(0).unwrap();
    let target = renderer.render(&packed, &cam(&truth), &[intr]).unwrap().narrow(3, 0, 3).unwrap().squeeze(0).unwrap();
    // 2 degrees and 5 cm off
    let mut nudge = Matrix4::identity();
    nudge.fixed_view_mut::<3, 3>(0, 0).copy_from(Rotation3::from_scaled_axis(Vector3::new(0.02, -0.025, 0.01)).matrix());
    nudge.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(0.04, -0.02, 0.03));
    let start = nudge * truth;
    let r = refine_pose(&renderer, &packed, &start, intr, &target, &RefineOptions { iterations: 150, lr: 3e-3 }).unwrap();
    let err = |m: &Matrix4<f64>| {
        let d = m * nodrift3r::geometry::affine_inverse(&truth);
        let angle = Rotation3::from_matrix_unchecked(d.fixed_view::<3, 3>(0, 0).into_owned()).angle();
        (angle.to_degrees(), d.fixed_view::<3, 1>(0, 3).norm())
    };
    let (a0, t0) = err(&start);
    let (a1, t1) = err(&r.w2c);
    assert!(r.final_mse < 0.3 * r.initial_mse, "MSE {} -> {}", r.initial_mse, r.final_mse);
    assert!(a1 < 0.5 * a0 && t1 < 0.5 * t0, "rotation {a0:.3} -> {a1:.3} deg, translation {t0:.4} -> {t1:.4}");
}
