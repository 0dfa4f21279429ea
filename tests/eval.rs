//! `nodrift3r eval` end to end on a synthetic walk (two tiny models: the any-view fixture with DA3's own Gaussians
//! and an RGC model), the target-pose refinement on a scene with exact cameras, and known answers: the evaluation's
//! own code path (`evaluate_scene`) on replays of a synthetic scene's ground truth (`GroundTruthReplay`), exact or
//! with a known error, whose scores follow from the protocols' definitions by hand.

mod common;

use std::path::PathBuf;
use std::process::Command;

use candle_core::{Device, Tensor};
use nalgebra::{Matrix4, Rotation3, Unit, Vector3};
use nodrift3r::data::dataset::load_dataset;
use nodrift3r::data::synthetic::{generate, path_pose, room, scene_gaussians, CameraPath, SyntheticSpec};
use nodrift3r::data::Scene;
use nodrift3r::eval::benchmark::{evaluate_scene, EvalConfig, SceneResult, TargetRoute};
use nodrift3r::eval::image_metrics::ImageEvaluator;
use nodrift3r::eval::pose_metrics::{PairError, PoseMetrics, ALL_PAIRS_THRESHOLDS, FIRST_VIEW_THRESHOLDS};
use nodrift3r::eval::refine::{refine_pose, RefineOptions};
use nodrift3r::geometry::umeyama::Sim3;
use nodrift3r::prediction_source::{GroundTruthReplay, ViewPredictor};
use nodrift3r::stream::plan::ChunkShape;
use nodrift3r::stream::predictor::{ChunkModel, StreamedEngine};
use nodrift3r::stream::source::ReplayFaults;
use nodrift3r::preprocess::ResizeMethod;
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

/// The known-answer scene at 4 views: of its 7 frames the context is round(k·6/3) = 0, 2, 4, 6 and the 2 targets
/// are the midpoints 1 and 5 (`evaluation_frames`).
const VIEWS: usize = 4;
const CONTEXT: [usize; VIEWS] = [0, 2, 4, 6];
const TARGETS: [usize; 2] = [1, 5];

/// Largest error (degrees) of a pose compared with itself after rounding: arccos near 1 turns the last ulp of its
/// argument into √(2·ulp) ≈ 1.5e-8 rad (≈ 1e-6°), and the all-pairs formulas floor the loss at 1e-15 (≈ 3.6e-6°).
const SAME_POSE_DEG: f64 = 1e-5;

/// A small synthetic forward walk with exact cameras, scored by `evaluate_scene` (what `nodrift3r eval` runs per
/// scene) on replays of its own ground truth.
struct KnownScene {
    dir: PathBuf,
    spec: SyntheticSpec,
    scene: Scene,
}

impl KnownScene {
    fn new(name: &str) -> Self {
        let dir = temp(name);
        let spec = SyntheticSpec {
            frames: 7,
            width: 56,
            height: 42,
            path: CameraPath::Forward,
            fov_deg: 70.0,
            texture: common::fixture_dir("examples/view_0.jpg"),
            resolution: 40,
            seed: 0,
        };
        generate(&spec, &dir.join("data")).unwrap();
        // read back as `eval` reads it (cameras.json), so the truth is the evaluated scene's, not the generator's
        let mut scenes = load_dataset(&[dir.join("data")]).unwrap();
        assert_eq!(scenes.len(), 1);
        Self { dir, spec, scene: scenes.remove(0) }
    }

    /// The truth as a prediction: the scene's own Gaussians and true cameras.
    fn truth(&self) -> GroundTruthReplay {
        GroundTruthReplay::new(scene_gaussians(&self.spec).unwrap())
    }

    /// `replay` scored as `eval --views 4 --targets 2 --res 56 --target-cameras aligned --renderer cpu --no-lpips`
    /// scores a model (56x42 frames at --res 56: no resize, so the replay renders at the frames' own size).
    fn evaluate(&self, replay: &dyn ViewPredictor) -> SceneResult {
        let cfg = EvalConfig {
            models: vec![],
            views: vec![VIEWS],
            targets: TARGETS.len(),
            res: 56,
            resize: ResizeMethod::UpperBoundResize,
            route: TargetRoute::Aligned,
            refine: RefineOptions::default(),
            lpips: false,
            backend: RasterBackend::CpuF32,
            out: self.dir.join("out"),
            seed: 0,
            stream: None,
        };
        let r = evaluate_scene(&cfg, replay, "replay", &self.scene, VIEWS, &ImageEvaluator::without_lpips()).unwrap();
        assert_eq!((r.context.as_slice(), r.targets.as_slice()), (&CONTEXT[..], &TARGETS[..]));
        r
    }

    /// The true w2c of each target, in `TARGETS` order.
    fn true_targets(&self) -> Vec<Matrix4<f64>> {
        TARGETS.iter().map(|&i| self.scene.frames[i].w2c).collect()
    }
}

impl Drop for KnownScene {
    /// Keeps the frames and renders of a failed test for a look.
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Every pair and view error is that of a pose with itself: all-pairs AUC exactly 1 (every error in the first 1°
/// bin), first-view AUC 1 up to the curve rising at ≈ 0 instead of 0 (at most 2·SAME_POSE_DEG/τ, see the
/// turned-camera test), and ATE 0 (at scale `ate_scale` when given).
fn assert_poses_exact(pose: &PoseMetrics, ate_scale: Option<f64>) {
    let worst = pose.pairs.iter().chain(&pose.first_view.errors).map(PairError::max_deg).fold(0.0, f64::max);
    assert!(worst < SAME_POSE_DEG, "largest pose error {worst:e} deg");
    assert_eq!(pose.all_pairs_auc.len(), ALL_PAIRS_THRESHOLDS.len());
    for &(t, auc) in &pose.all_pairs_auc {
        assert_eq!(auc, 1.0, "all-pairs AUC@{t}");
    }
    assert_eq!(pose.first_view.auc.len(), FIRST_VIEW_THRESHOLDS.len());
    for (&t, &auc) in FIRST_VIEW_THRESHOLDS.iter().zip(&pose.first_view.auc) {
        assert!((auc - 1.0).abs() <= 2.0 * SAME_POSE_DEG / t, "first-view AUC@{t}: {auc}");
    }
    let ate = pose.ate.as_ref().expect("4 non-collinear centres");
    assert!(ate.rmse < 1e-6 && ate_scale.is_none_or(|s| (ate.sim3.scale - s).abs() < 1e-9), "ATE {:e} at scale {}", ate.rmse, ate.sim3.scale);
}

/// The targets, rendered from the cameras the alignment found, match their frames: PSNR >= 40 dB (the frames are
/// u8 PNGs of the same render, so only their rounding differs: about 59 dB).
fn assert_targets_render_truth(r: &SceneResult) {
    assert_eq!(r.images.len(), TARGETS.len());
    for (name, m) in &r.images {
        assert!(m.psnr >= 40.0, "{name}: PSNR {:.2} dB", m.psnr);
    }
}

/// Entry by entry within `tol`.
fn assert_cameras_close(got: &[Matrix4<f64>], want: &[Matrix4<f64>], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        let e = (g - w).amax();
        assert!(e <= tol, "camera {k} is off by {e:e}: {g} against {w}");
    }
}

/// A w2c after the world moves by x -> s·R·x + t, from that definition: the centre moves like a point and the
/// camera's axes turn with the world (rotation R_w2c·Rᵀ).
fn moved_camera(w2c: &Matrix4<f64>, sim: &Sim3) -> Matrix4<f64> {
    let r = w2c.fixed_view::<3, 3>(0, 0).into_owned();
    let centre: Vector3<f64> = -(r.transpose() * w2c.fixed_view::<3, 1>(0, 3));
    let centre = sim.rotation * centre * sim.scale + sim.translation;
    let r = r * sim.rotation.transpose();
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(r * centre)));
    out
}

/// The truth itself (its Gaussians, its cameras) gets the best score there is: AUC 1 under both protocols at every
/// threshold, no pose error, the true target cameras, renders and depth equal to the frames'.
#[test]
fn the_truth_as_prediction_scores_perfectly() {
    let k = KnownScene::new("truth");
    let r = k.evaluate(&k.truth());
    assert_poses_exact(&r.pose, Some(1.0));
    assert_cameras_close(&r.target_cameras, &k.true_targets(), 1e-9);
    assert_targets_render_truth(&r);
    // the replay's depth is the render `generate` stored, sampled at the same size
    let d = r.depth.expect("the synthetic scene has true depth");
    assert!(d.abs_rel < 1e-6 && d.delta_1_25 == 1.0, "{d:?}");
}

/// One context camera turned about its own centre by θ gives the AUCs the protocols' definitions give by hand.
///
/// The turn W (world frame) makes that view's w2c rotation R_k·Wᵀ. Every pair with view k then has rotation error
/// θ. A pair's relative translation is one centre seen from the other camera, R_j·(c_i − c_j): unchanged for the
/// first-view pairs (0, k) and the all-pairs (k, j), turned by Wᵀ (by at most θ) for the all-pairs (i, k). So
/// max(rot, trans) is θ for the V − 1 pairs with view k and ≈ 0 for the others. θ = 7.5° sits mid-bin, so no
/// rounding moves it across a 1° edge of the histogram.
/// - All pairs (n = 6, of which m = 3 at θ, in bin ⌊θ⌋ = 7; the rest in bin 0): the cumulative fraction is
///   (n − m)/n below bin 7 and 1 from it on (errors above τ are dropped but still counted in n), so
///   AUC@τ = (min(τ, 7)·(n − m)/n + max(τ − 7, 0)) / τ: 0.5, 0.5, 0.65, 0.825, 0.88333 at 3, 5, 10, 20, 30.
/// - First view (N = 3 views, one at θ): the recall curve rises to (N − 1)/N at ≈ 0 and to 1 at θ. For τ < θ it is
///   held at (N − 1)/N up to τ: AUC = (N − 1)/N. For τ > θ the area is θ·((N − 1)/N + 1)/2 + (τ − θ), so
///   AUC = 1 − θ/(2Nτ): 2/3, 0.875, 0.9375 at 5, 10, 20; the ≈ 0 errors move the area by at most 2·SAME_POSE_DEG.
#[test]
fn a_turned_context_camera_gives_the_auc_of_its_angle() {
    const THETA: f64 = 7.5;
    // context index 2 (frame 4): neither the first view nor the last
    let turned = 2;
    let k = KnownScene::new("turned");
    let axis = Unit::new_normalize(Vector3::new(0.3, 1.0, -0.2));
    let w = *Rotation3::from_axis_angle(&axis, THETA.to_radians()).matrix();
    let r = k.evaluate(&k.truth().with_rotation_error(k.scene.frames[CONTEXT[turned]].name.clone(), w));

    let n = (VIEWS * (VIEWS - 1) / 2) as f64;
    let m = (VIEWS - 1) as f64;
    assert_eq!(r.pose.pairs.len(), n as usize);
    for p in &r.pose.pairs {
        if p.i == turned || p.j == turned {
            assert!((p.rot_deg - THETA).abs() < 1e-9 && p.trans_deg <= THETA + 1e-9, "{p:?}");
        } else {
            assert!(p.max_deg() < SAME_POSE_DEG, "{p:?}");
        }
    }
    let bin = THETA.floor();
    assert_eq!(r.pose.all_pairs_auc.len(), ALL_PAIRS_THRESHOLDS.len());
    for &(t, auc) in &r.pose.all_pairs_auc {
        let t = t as f64;
        let want = (t.min(bin) * (n - m) / n + (t - bin).max(0.0)) / t;
        assert!((auc - want).abs() < 1e-12, "all-pairs AUC@{t}: {auc}, by hand {want}");
    }

    let views = (VIEWS - 1) as f64;
    assert_eq!(r.pose.first_view.errors.len(), VIEWS - 1);
    for e in &r.pose.first_view.errors {
        if e.j == turned {
            assert!((e.rot_deg - THETA).abs() < 1e-9 && e.trans_deg < SAME_POSE_DEG, "{e:?}");
        } else {
            assert!(e.max_deg() < SAME_POSE_DEG, "{e:?}");
        }
    }
    let mean = r.pose.first_view.mean_error_deg;
    assert!((mean - THETA / views).abs() < SAME_POSE_DEG, "first-view mean error {mean}");
    assert_eq!(r.pose.first_view.auc.len(), FIRST_VIEW_THRESHOLDS.len());
    for (&t, &auc) in FIRST_VIEW_THRESHOLDS.iter().zip(&r.pose.first_view.auc) {
        let want = if t < THETA { (views - 1.0) / views } else { 1.0 - THETA / (2.0 * views * t) };
        assert!((auc - want).abs() <= 2.0 * SAME_POSE_DEG / t, "first-view AUC@{t}: {auc}, by hand {want}");
    }

    // the aligned route uses the context centres only, and the turn leaves them in place
    assert_cameras_close(&r.target_cameras, &k.true_targets(), 1e-9);
    assert_targets_render_truth(&r);
}

/// The truth moved into another similarity frame (x -> s·R·x + t, s = 1.7): the Sim(3) of the context centres
/// (Umeyama) maps each true target camera into that frame within 1e-6, so the targets still render their frames;
/// the relative pose metrics do not see the frame, and ATE (after its own Sim(3), of scale 1/s) is 0.
#[test]
fn the_target_alignment_undoes_a_similarity_of_the_world() {
    let sim = Sim3 {
        rotation: *Rotation3::from_euler_angles(0.3, -0.2, 0.5).matrix(),
        translation: Vector3::new(1.0, -2.0, 0.5),
        scale: 1.7,
    };
    let k = KnownScene::new("similarity");
    let r = k.evaluate(&k.truth().in_frame(sim.clone()));
    let moved: Vec<Matrix4<f64>> = k.true_targets().iter().map(|w2c| moved_camera(w2c, &sim)).collect();
    assert_cameras_close(&r.target_cameras, &moved, 1e-6);
    assert_targets_render_truth(&r);
    assert_poses_exact(&r.pose, Some(1.0 / sim.scale));
    // depth is compared after per-view median scaling: the frame's scale drops out (unscaled, AbsRel would be 0.7)
    let d = r.depth.expect("the synthetic scene has true depth");
    assert!(d.abs_rel < 1e-3, "{d:?}");
}

/// `eval --chunk`: the context views streamed in chunks (here 3 views sharing 2 with the next), each chunk in a
/// random similarity frame of its own (the ground truth replayed behind the network's interface), stitched and
/// scored by the same code path: the pose metrics are those of the truth itself, whatever the stitched world's
/// scale.
#[test]
fn streamed_context_views_of_the_exact_truth_score_perfectly() {
    let k = KnownScene::new("streamed");
    let streamed = StreamedEngine {
        model: ChunkModel::Replay { faults: ReplayFaults::default(), seed: 3 },
        shape: ChunkShape { chunk: 3, overlap: 2 },
        work: k.dir.join("stream"),
        descriptors: None,
    };
    let r = k.evaluate(&streamed);
    assert_poses_exact(&r.pose, None);
    assert!((r.pose.ate.as_ref().unwrap().sim3.scale - 1.0).abs() > 1e-3, "the chunks' random frames were not in play");
    // two chunks were predicted and stitched
    let work = std::fs::read_dir(k.dir.join("stream")).unwrap().next().unwrap().unwrap().path();
    assert!(work.join("chunk_0001.safetensors").is_file() && !work.join("chunk_0002.safetensors").exists());
}
