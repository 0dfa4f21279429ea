//! `nodrift3r eval`: a model (or several) on posed scenes at several view counts, with the measurements of the
//! paper's tables: pose accuracy of the context cameras under both protocols, rendering quality of held-out targets,
//! and depth accuracy where the scene has ground-truth depth.
//!
//! Frames per scene and view count V (the rule of YoNoSplat/NoPoSplat-style evaluation over a fixed span): context
//! views are V frames evenly spaced over the whole sequence (`round(k·(n−1)/(V−1))`), so more views cover the same
//! trajectory more densely and the reconstruction must stay consistent along all of it; targets are the frames
//! halfway between consecutive context views, up to `targets` of them, evenly spread over the gaps.
//!
//! Target cameras are brought into the predicted frame by one of two routes: `aligned` maps the true target pose by
//! the Sim(3) (Umeyama, evo's convention) taking the true context camera centres onto the predicted ones; `refine`
//! starts there and optimises the target pose photometrically with the Gaussians frozen (NoPoSplat's test-time pose
//! alignment, [`super::refine`]).
//!
//! The prediction enters through [`ViewPredictor`] ([`evaluate_scene`]): the network ([`Engine`]) for `run`, or a
//! replay of the ground truth ([`crate::prediction_source::GroundTruthReplay`]) for checks with known answers.

/// The `eval` command: its clap arguments and the function that runs them.
pub mod cli;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Matrix4, Vector3};
use serde_json::{json, Value};

use super::image_metrics::{mean_metrics, ImageEvaluator, RgbImageF64};
use super::pose_metrics::{camera_centre, pose_metrics, PoseMetrics};
use super::refine::{refine_pose, RefineOptions};
pub use super::results::{summarise, DepthMetrics, ModelResult, SceneResult, Summary};
use crate::data::{Frame, Scene};
use crate::export::write_atomically;
use crate::geometry::affine_inverse;
use crate::geometry::umeyama::{umeyama_alignment, Sim3};
use crate::pipeline::{ComputeDevice, Engine};
use crate::prediction_source::{ViewPredictor, ViewRequest};
use crate::preprocess::{load_rgb8, preprocess, ResizeMethod};
use crate::train::render_op::{pack_prediction_gaussians, Intrinsics, RasterBackend, SplatRenderer};

/// How target cameras reach the predicted frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TargetRoute {
    Aligned,
    Refine,
}

impl std::str::FromStr for TargetRoute {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "aligned" => Self::Aligned,
            "refine" => Self::Refine,
            _ => bail!("unknown --target-cameras `{s}` (aligned | refine)"),
        })
    }
}

impl TargetRoute {
    pub fn name(self) -> &'static str {
        match self {
            Self::Aligned => "aligned",
            Self::Refine => "refine",
        }
    }
}

#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub models: Vec<String>,
    pub views: Vec<usize>,
    pub targets: usize,
    pub res: usize,
    pub resize: ResizeMethod,
    pub route: TargetRoute,
    pub refine: RefineOptions,
    /// LPIPS (VGG and AlexNet) on the renders; needs the LPIPS weights
    pub lpips: bool,
    pub backend: RasterBackend,
    pub out: PathBuf,
    pub seed: u64,
    /// stream the context views in chunks (`eval --chunk/--overlap`): a view count above the chunk size is
    /// reconstructed chunk by chunk and stitched, loop-closed when DINOv2-S is at hand
    pub stream: Option<crate::stream::plan::ChunkShape>,
}

/// Context and target frame indices of a scene of `n` frames at `views` views (see the module docs).
pub fn evaluation_frames(n: usize, views: usize, targets: usize) -> Result<(Vec<usize>, Vec<usize>)> {
    ensure!(views >= 2 && n >= views, "{views} views need at least {views} frames, the scene has {n}");
    let context: Vec<usize> = (0..views).map(|k| ((k * (n - 1)) as f64 / (views - 1) as f64).round() as usize).collect();
    let mids: Vec<usize> = context.windows(2).filter(|w| w[1] - w[0] >= 2).map(|w| (w[0] + w[1]) / 2).collect();
    let picked = if mids.len() <= targets {
        mids
    } else {
        (0..targets).map(|k| mids[((k as f64 + 0.5) * mids.len() as f64 / targets as f64) as usize]).collect()
    };
    Ok((context, picked))
}

/// The true target pose in the predicted frame: the Sim(3) of the true context centres onto the predicted ones
/// applied to the target's camera-to-world. Fewer than three non-collinear centres: rotation and translation of
/// the first camera and the scale of the centres' spread.
pub fn target_in_predicted_frame(pred_ctx: &[Matrix4<f64>], gt_ctx: &[Matrix4<f64>], gt_target: &Matrix4<f64>) -> Matrix4<f64> {
    let sim = context_alignment(pred_ctx, gt_ctx);
    affine_inverse(&sim.apply_to_c2w(&affine_inverse(gt_target)))
}

fn context_alignment(pred_ctx: &[Matrix4<f64>], gt_ctx: &[Matrix4<f64>]) -> Sim3 {
    let pc: Vec<Vector3<f64>> = pred_ctx.iter().map(camera_centre).collect();
    let gc: Vec<Vector3<f64>> = gt_ctx.iter().map(camera_centre).collect();
    if let Ok(s) = umeyama_alignment(&gc, &pc) {
        return s;
    }
    // c2w_pred0 = S·c2w_gt0 with S's rotation taken from the first cameras
    let spread = |c: &[Vector3<f64>]| c.iter().map(|p| (p - c[0]).norm()).fold(0.0, f64::max);
    let scale = if spread(&gc) > 1e-12 { spread(&pc) / spread(&gc) } else { 1.0 };
    let r_pred = affine_inverse(&pred_ctx[0]).fixed_view::<3, 3>(0, 0).into_owned();
    let r_gt = affine_inverse(&gt_ctx[0]).fixed_view::<3, 3>(0, 0).into_owned();
    let rotation: Matrix3<f64> = r_pred * r_gt.transpose();
    Sim3 { translation: pc[0] - rotation * gc[0] * scale, rotation, scale }
}

/// [`DepthMetrics`] of one view (`pred` scaled by the ratio of the medians); `None` without a valid pixel.
pub fn depth_metrics(pred: &[f32], gt: &[f32]) -> Option<DepthMetrics> {
    let valid: Vec<(f64, f64)> = pred.iter().zip(gt).filter(|(p, g)| **g > 0.0 && **p > 0.0 && p.is_finite()).map(|(p, g)| (*p as f64, *g as f64)).collect();
    if valid.is_empty() {
        return None;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    };
    let s = median(valid.iter().map(|v| v.1).collect()) / median(valid.iter().map(|v| v.0).collect());
    let n = valid.len() as f64;
    let abs_rel = valid.iter().map(|(p, g)| (p * s - g).abs() / g).sum::<f64>() / n;
    let delta = valid.iter().filter(|(p, g)| (p * s / g).max(g / (p * s)) < 1.25).count() as f64 / n;
    Some(DepthMetrics { abs_rel, delta_1_25: delta })
}

fn w2c4(e: &nalgebra::Matrix3x4<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 4>(0, 0).copy_from(e);
    m
}

/// The scene's ground-truth depth maps, when it has them (`depth.safetensors`, as `synthesize` writes).
fn scene_depths(scene: &Scene) -> Option<std::collections::HashMap<String, Tensor>> {
    let dir = if scene.source.is_dir() { scene.source.clone() } else { scene.source.parent()?.to_path_buf() };
    candle_core::safetensors::load(dir.join("depth.safetensors"), &Device::Cpu).ok()
}

fn to_hwc(img: &image::RgbImage) -> Result<Tensor> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data: Vec<f32> = img.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
    Ok(Tensor::from_vec(data, (h, w, 3), &Device::Cpu)?)
}

fn side_by_side(a: &image::RgbImage, b: &image::RgbImage) -> image::RgbImage {
    let mut out = image::RgbImage::from_pixel(a.width() * 2 + 4, a.height(), image::Rgb([255, 255, 255]));
    image::imageops::overlay(&mut out, a, 0, 0);
    image::imageops::overlay(&mut out, b, (a.width() + 4) as i64, 0);
    out
}

fn safe(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') { c } else { '_' }).take(80).collect()
}

/// Evaluates one scene at one view count with the prediction of `source` for its context views (the network for
/// `run`; any [`ViewPredictor`]); renders go under `cfg.out/renders/label/`.
pub fn evaluate_scene(
    cfg: &EvalConfig,
    source: &dyn ViewPredictor,
    label: &str,
    scene: &Scene,
    views: usize,
    evaluator: &ImageEvaluator,
) -> Result<SceneResult> {
    let t0 = std::time::Instant::now();
    let (context, targets) = evaluation_frames(scene.frames.len(), views, cfg.targets)?;
    let frames: Vec<Frame> = context.iter().map(|&i| scene.frames[i].clone()).collect();
    let request = ViewRequest { frames: &frames, process_res: cfg.res, method: cfg.resize, seed: cfg.seed };
    let prediction = source.predict(&request).with_context(|| format!("scene `{}` at {views} views", scene.name))?;
    let pred = &prediction;
    let pred_ctx: Vec<Matrix4<f64>> =
        pred.extrinsics.as_ref().context("the model predicts no cameras; eval needs an any-view model")?.iter().map(w2c4).collect();
    let gt_ctx: Vec<Matrix4<f64>> = context.iter().map(|&i| scene.frames[i].w2c).collect();
    let pose = pose_metrics(&pred_ctx, &gt_ctx)?;

    let depth = match scene_depths(scene) {
        Some(maps) => {
            let (h, w) = (pred.height, pred.width);
            let pd = pred.depth.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let (mut p_all, mut g_all) = (Vec::new(), Vec::new());
            for (k, &i) in context.iter().enumerate() {
                let Some(gt) = maps.get(&scene.frames[i].name) else { continue };
                let (gh, gw) = gt.dims2()?;
                let gt = gt.to_vec2::<f32>()?;
                // nearest sample of the true map at each predicted pixel centre (same field of view: resize only)
                for r in 0..h {
                    for c in 0..w {
                        let (gr, gc) = (((r as f64 + 0.5) * gh as f64 / h as f64) as usize, ((c as f64 + 0.5) * gw as f64 / w as f64) as usize);
                        g_all.push(gt[gr.min(gh - 1)][gc.min(gw - 1)]);
                        p_all.push(pd[k * h * w + r * w + c]);
                    }
                }
            }
            depth_metrics(&p_all, &g_all)
        }
        None => None,
    };

    let mut images = Vec::new();
    let mut target_cameras = Vec::new();
    if let (Some(g), false) = (&pred.gaussians, targets.is_empty()) {
        let packed = pack_prediction_gaussians(g)?;
        // the targets through the same preprocessing as the context views
        let raw: Vec<image::RgbImage> = targets.iter().map(|&i| load_rgb8(&scene.frames[i].image)).collect::<Result<_>>()?;
        let ks: Vec<[[f64; 3]; 3]> = targets.iter().map(|&i| std::array::from_fn(|r| std::array::from_fn(|c| scene.frames[i].k[(r, c)]))).collect();
        let pre = preprocess(&raw, Some(&ks), cfg.res, cfg.resize)?;
        ensure!((pre.width, pre.height) == (pred.width, pred.height), "targets preprocess to {}x{}, context views to {}x{}", pre.width, pre.height, pred.width, pred.height);
        let renderer = SplatRenderer { backend: cfg.backend.clone(), options: Default::default(), width: pred.width, height: pred.height };
        let dir = cfg.out.join("renders").join(safe(label)).join(format!("{views}-views")).join(safe(&scene.name));
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        for (k, &i) in targets.iter().enumerate() {
            let kk = pre.intrinsics.as_ref().unwrap()[k];
            let intr = Intrinsics { fx: kk[0][0], fy: kk[1][1], cx: kk[0][2], cy: kk[1][2] };
            let mut w2c = target_in_predicted_frame(&pred_ctx, &gt_ctx, &scene.frames[i].w2c);
            let target = to_hwc(&pre.images_u8[k])?;
            if cfg.route == TargetRoute::Refine {
                w2c = refine_pose(&renderer, &packed, &w2c, intr, &target, &cfg.refine)?.w2c;
            }
            target_cameras.push(w2c);
            let cam: Vec<f32> = (0..3).flat_map(|r| (0..4).map(move |c| (r, c))).map(|(r, c)| w2c[(r, c)] as f32).collect();
            // on the Gaussians' device (the render op takes both inputs from one device)
            let cam = Tensor::from_vec(cam, (1, 3, 4), packed.device())?.to_dtype(packed.dtype())?;
            let rendered = renderer.render(&packed, &cam, &[intr])?.narrow(3, 0, 3)?.squeeze(0)?.clamp(0f32, 1f32)?;
            let rgb: Vec<f32> = rendered.flatten_all()?.to_vec1::<f32>()?;
            let pred_img = RgbImageF64::new(pred.width, pred.height, rgb.iter().map(|&v| v as f64).collect())?;
            let gt_img = RgbImageF64::from_rgb8(&pre.images_u8[k]);
            let m = evaluator.evaluate(&gt_img, &pred_img)?;
            let name = scene.frames[i].name.clone();
            let png = crate::render::to_image(&splat_wgpu::RenderOutput {
                width: pred.width as u32,
                height: pred.height as u32,
                rgb: rgb.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
                alpha: vec![1.0; pred.width * pred.height],
                depth: vec![0.0; pred.width * pred.height],
            });
            let both = side_by_side(&png, &pre.images_u8[k]);
            let dest = dir.join(format!("{}.png", safe(&name)));
            write_atomically(&dest, |tmp| Ok(both.save_with_format(tmp, image::ImageFormat::Png)?))?;
            images.push((name, m));
        }
    }
    Ok(SceneResult { scene: scene.name.clone(), context, targets, pose, images, target_cameras, depth, seconds: t0.elapsed().as_secs_f64() })
}

/// Runs the evaluation and writes `metrics.json`, `table.md`, `drift.png` and the renders into `cfg.out`.
pub fn run(cfg: &EvalConfig, scenes: &[Scene], device: ComputeDevice) -> Result<Vec<ModelResult>> {
    ensure!(!cfg.models.is_empty(), "no --model given");
    ensure!(!cfg.views.is_empty(), "no --views given");
    let evaluator = if cfg.lpips { ImageEvaluator::load_default().context("LPIPS for the image metrics (or pass --no-lpips)")? } else { ImageEvaluator::without_lpips() };
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("cannot create {}", cfg.out.display()))?;
    let mut results = Vec::new();
    let labels = model_labels(&cfg.models);
    for (spec, label) in cfg.models.iter().zip(&labels) {
        let engine = Engine::load(spec, device.clone())?;
        let descriptors = match cfg.stream {
            Some(_) => crate::stream::loop_descriptors(Default::default(), &engine.device)
                .map_err(|e| eprintln!("warning: streamed eval without loop closure: {e:#}"))
                .ok(),
            None => None,
        };
        let streamed = cfg.stream.map(|shape| crate::stream::predictor::StreamedEngine {
            model: crate::stream::predictor::ChunkModel::Network(&engine),
            shape,
            work: cfg.out.join("stream").join(safe(label)),
            descriptors: descriptors.as_ref().map(|d| d as &dyn crate::stream::descriptors::FrameDescriptors),
        });
        let source: &dyn ViewPredictor = match &streamed {
            Some(s) => s,
            None => &engine,
        };
        let mut by_views = BTreeMap::new();
        for &v in &cfg.views {
            let mut rows = Vec::new();
            for s in scenes {
                if s.frames.len() < v {
                    eprintln!("note: scene `{}` has {} frames, skipped at {v} views", s.name, s.frames.len());
                    continue;
                }
                let r = evaluate_scene(cfg, source, label, s, v, &evaluator)
                    .with_context(|| format!("evaluating {label} on scene `{}` at {v} views", s.name))?;
                eprintln!("{label} | {v} views | {}: {}", s.name, summary_line(&r));
                rows.push(r);
            }
            by_views.insert(v, rows);
        }
        results.push(ModelResult { model: spec.clone(), label: label.clone(), by_views });
    }
    let doc = to_json(cfg, &results);
    write_atomically(&cfg.out.join("metrics.json"), |tmp| Ok(std::fs::write(tmp, serde_json::to_string_pretty(&doc)?)?))?;
    write_atomically(&cfg.out.join("table.md"), |tmp| Ok(std::fs::write(tmp, table(cfg, &results))?))?;
    super::drift_plot::plot(&results, &cfg.out.join("drift.png"))?;
    Ok(results)
}

/// Short unique labels: the model folders' names (or repo ids), numbered when they repeat.
pub fn model_labels(models: &[String]) -> Vec<String> {
    // a fine-tuning run's OUT/model is named after its run folder
    let name = |m: &String| {
        let p = Path::new(m.trim_end_matches('/'));
        let leaf = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| m.clone());
        match p.parent().and_then(|q| q.file_name()) {
            Some(parent) if leaf == "model" => parent.to_string_lossy().into_owned(),
            _ => leaf,
        }
    };
    let base: Vec<String> = models.iter().map(name).collect();
    base.iter()
        .enumerate()
        .map(|(i, b)| if base.iter().filter(|x| *x == b).count() > 1 { format!("{b}#{}", i + 1) } else { b.clone() })
        .collect()
}

fn summary_line(r: &SceneResult) -> String {
    let img = mean_metrics(&r.images.iter().map(|(_, m)| m.clone()).collect::<Vec<_>>());
    let img = img
        .map(|m| format!("PSNR {:.2} SSIM {}", m.psnr, m.ssim.map_or("-".into(), |v| format!("{v:.3}"))))
        .unwrap_or_else(|| "no renders".into());
    format!("{img}, first-view AUC@10 {:.3}, all-pairs AUC@30 {:.3}", r.pose.first_view.auc[1], auc30(&r.pose))
}

fn auc30(p: &PoseMetrics) -> f64 {
    p.all_pairs_auc.iter().find(|(t, _)| *t == 30).map(|x| x.1).unwrap_or(f64::NAN)
}

fn summary_json(s: &Summary) -> Value {
    let mut all_pairs = serde_json::Map::new();
    for (t, v) in &s.all_pairs_auc {
        all_pairs.insert(format!("auc@{t}"), json!(v));
    }
    json!({
        "scenes": s.scenes,
        "psnr": s.psnr, "ssim": s.ssim, "lpips": s.lpips,
        "pose": {
            "first_view": {"mean_error_deg": s.first_view_error, "auc@5": s.first_view_auc[0], "auc@10": s.first_view_auc[1], "auc@20": s.first_view_auc[2]},
            "all_pairs": all_pairs,
            "rra@5": s.rra5, "rta@5": s.rta5, "ate": s.ate,
        },
        "depth": {"abs_rel": s.abs_rel, "delta<1.25": s.delta},
    })
}

fn to_json(cfg: &EvalConfig, results: &[ModelResult]) -> Value {
    let models: Vec<Value> = results
        .iter()
        .map(|m| {
            let mut views = serde_json::Map::new();
            for (v, rows) in &m.by_views {
                let scenes: Vec<Value> = rows
                    .iter()
                    .map(|r| {
                        let mut one = summary_json(&summarise(std::slice::from_ref(r)));
                        one["scene"] = json!(r.scene);
                        one["context"] = json!(r.context);
                        one["targets"] = json!(r.targets);
                        one["images"] = json!(r.images.iter().map(|(n, m)| json!({"name": n, "psnr": m.psnr, "ssim": m.ssim, "lpips_vgg": m.lpips_vgg, "lpips_alex": m.lpips_alex})).collect::<Vec<_>>());
                        one["seconds"] = json!(r.seconds);
                        one
                    })
                    .collect();
                views.insert(v.to_string(), json!({"mean": summary_json(&summarise(rows)), "scenes": scenes}));
            }
            json!({"model": m.model, "label": m.label, "views": views})
        })
        .collect();
    json!({
        "protocol": {
            "frames": "context: V frames evenly spaced over the sequence; targets: midpoints between consecutive context frames",
            "target_cameras": cfg.route.name(),
            "pose": {"first_view": "YoNoSplat/NoPoSplat: pairs (first, i); per scene the mean error; AUC@5/10/20 by the trapezoid rule over the scenes' mean errors (one scene: over its pairs)",
                     "all_pairs": "DA3/VGGT: all pairs, max(rotation, translation-angle) error, 1-degree histogram AUC"},
            "lpips": "VGG", "resolution": cfg.res,
        },
        "models": models,
    })
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}")).unwrap_or_else(|| "–".into())
}

/// The paper's table layout: one row per model and view count.
pub fn table(cfg: &EvalConfig, results: &[ModelResult]) -> String {
    let mut out = format!(
        "Target cameras: {}. Pose: first-view protocol (YoNoSplat) AUC@5/10/20, all-pairs protocol (DA3/VGGT) AUC@30.\n\n",
        cfg.route.name()
    );
    out.push_str("| model | views | PSNR ↑ | SSIM ↑ | LPIPS ↓ | AUC@5 ↑ | AUC@10 ↑ | AUC@20 ↑ | all-pairs AUC@30 ↑ | ATE ↓ | AbsRel ↓ | δ<1.25 ↑ |\n");
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for m in results {
        for (v, rows) in &m.by_views {
            let s = summarise(rows);
            let a30 = s.all_pairs_auc.iter().find(|x| x.0 == 30).map(|x| x.1);
            out.push_str(&format!(
                "| {} | {v} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {} | {} | {} | {} |\n",
                m.label,
                fmt(s.psnr, 2),
                fmt(s.ssim, 3),
                fmt(s.lpips, 3),
                s.first_view_auc[0],
                s.first_view_auc[1],
                s.first_view_auc[2],
                fmt(a30, 3),
                fmt(s.ate, 4),
                fmt(s.abs_rel, 3),
                fmt(s.delta, 3)
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn frames_are_evenly_spread_with_targets_between() {
        let (c, t) = evaluation_frames(100, 6, 3).unwrap();
        assert_eq!(c, vec![0, 20, 40, 59, 79, 99]);
        assert_eq!(t.len(), 3);
        assert!(t.iter().all(|x| !c.contains(x) && *x > 0 && *x < 99));
        let (c, t) = evaluation_frames(6, 6, 2).unwrap();
        assert_eq!(c, vec![0, 1, 2, 3, 4, 5]);
        assert!(t.is_empty(), "no frame lies between adjacent context frames");
        assert!(evaluation_frames(5, 6, 1).is_err());
    }

    fn pose(yaw: f64, t: [f64; 3]) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(Rotation3::from_euler_angles(0.1, yaw, -0.05).matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(t));
        m
    }

    #[test]
    fn aligned_targets_follow_the_similarity_of_the_prediction() {
        let gt: Vec<Matrix4<f64>> = (0..5).map(|i| pose(0.2 * i as f64, [i as f64 * 0.5, (i * i) as f64 * 0.1, 1.0 - 0.3 * i as f64])).collect();
        let target = pose(0.33, [0.7, 0.2, 0.4]);
        // the prediction: the truth in another similarity frame (c2w' = S·c2w)
        let sim = Sim3 { rotation: *Rotation3::from_euler_angles(0.3, -0.2, 0.5).matrix(), translation: Vector3::new(1.0, -2.0, 0.5), scale: 2.5 };
        let to_pred = |w2c: &Matrix4<f64>| affine_inverse(&sim.apply_to_c2w(&affine_inverse(w2c)));
        let pred: Vec<Matrix4<f64>> = gt.iter().map(to_pred).collect();
        let got = target_in_predicted_frame(&pred, &gt, &target);
        assert!((got - to_pred(&target)).norm() < 1e-9);
        // two cameras: the fallback aligns by the first camera and the spread
        let got2 = target_in_predicted_frame(&pred[..2], &gt[..2], &target);
        assert!((got2 - to_pred(&target)).norm() < 1e-9, "{}", (got2 - to_pred(&target)).norm());
    }

    #[test]
    fn depth_metrics_are_scale_invariant() {
        let gt = [1.0f32, 2.0, 3.0, 4.0, 0.0];
        let pred = [0.5f32, 1.0, 1.5, 2.0, 7.0];
        let m = depth_metrics(&pred, &gt).unwrap();
        assert!(m.abs_rel < 1e-12 && (m.delta_1_25 - 1.0).abs() < 1e-12);
        let worse = depth_metrics(&[0.5, 1.0, 3.0, 2.0], &gt[..4]).unwrap();
        assert!(worse.abs_rel > 0.1 && worse.delta_1_25 < 1.0);
    }
}
