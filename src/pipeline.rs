//! The reconstruction pipeline: load the model, preprocess the views, run the network, post-process,
//! export. Times every stage for the summary line.

/// The `reconstruct` command: its clap arguments and the function that runs them.
pub mod cli;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use nalgebra::{Matrix3, Matrix3x4, Matrix4};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Kept at their old paths (the device is below every command that takes `--device`).
pub use crate::device::{same_gpu_adapter, ComputeDevice};
use crate::export::{self, cameras::CameraFile, ExportFormat, ExportOptions};
use crate::geometry::extrinsics::normalize_extrinsics;
use crate::geometry::umeyama::align_to_input_extrinsics;
use crate::model::net::{Da3Model, NetOptions};
use crate::model::ref_view::RefViewStrategy;
use crate::prediction::Prediction;
use crate::preprocess::{self, ResizeMethod};
use crate::progress::Stage;

#[derive(Debug, Clone)]
pub struct ReconstructOptions {
    pub process_res: usize,
    pub method: ResizeMethod,
    pub strategy: RefViewStrategy,
    pub use_ray_pose: bool,
    pub infer_gs: bool,
    pub seed: u64,
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        Self {
            process_res: 504,
            method: ResizeMethod::UpperBoundResize,
            strategy: RefViewStrategy::SaddleBalanced,
            use_ray_pose: false,
            infer_gs: false,
            seed: 0,
        }
    }
}

pub struct Engine {
    pub model: Da3Model,
    pub device: Device,
    pub origin: String,
    pub load_time: Duration,
}

#[derive(Debug, Default, Clone)]
pub struct Timings {
    pub stages: Vec<(&'static str, Duration)>,
}

impl Timings {
    fn add(&mut self, name: &'static str, d: Duration) {
        self.stages.push((name, d));
    }
}

/// A finished reconstruction, ready to export.
pub struct Run {
    pub prediction: Prediction,
    pub timings: Timings,
}

impl Engine {
    /// Loads a model folder or HF repo id strictly (every tensor present, shaped right, and used).
    pub fn load(spec: &str, device: ComputeDevice) -> Result<Self> {
        let start = Instant::now();
        let stage = Stage::start(format!("loading model {spec}"));
        let device = device.candle()?;
        let model = Da3Model::load(spec, &device)?;
        stage.finish();
        Ok(Self { model, device, origin: spec.to_string(), load_time: start.elapsed() })
    }

    /// Reads the images (with clear errors per file) and reconstructs them, named by their file stems.
    pub fn reconstruct_files(&self, paths: &[PathBuf], cameras: Option<&CameraFile>, opts: &ReconstructOptions) -> Result<Run> {
        self.reconstruct_views(paths, &crate::inputs::view_names(paths), cameras, opts)
    }

    /// [`Self::reconstruct_files`] with the view names given (`cameras` are matched by them).
    pub fn reconstruct_views(
        &self,
        paths: &[PathBuf],
        names: &[String],
        cameras: Option<&CameraFile>,
        opts: &ReconstructOptions,
    ) -> Result<Run> {
        let t = Instant::now();
        let images = paths.iter().map(|p| preprocess::load_rgb8(p)).collect::<Result<Vec<_>>>()?;
        let mut run = self.reconstruct(&images, names, cameras, opts)?;
        run.timings.stages.insert(0, ("read", t.elapsed().saturating_sub(run.timings.stages.iter().map(|s| s.1).sum::<Duration>())));
        Ok(run)
    }

    pub fn reconstruct(
        &self,
        images: &[image::RgbImage],
        names: &[String],
        cameras: Option<&CameraFile>,
        opts: &ReconstructOptions,
    ) -> Result<Run> {
        if images.is_empty() {
            bail!("no views to reconstruct");
        }
        let mut timings = Timings::default();
        let t = Instant::now();
        let given = cameras.map(|c| match_cameras(c, names, images)).transpose()?;
        let given_k: Option<Vec<[[f64; 3]; 3]>> = given.as_ref().map(|g| g.iter().map(|(_, k)| to_rows3(k)).collect());
        let pre = preprocess::preprocess(images, given_k.as_deref(), opts.process_res, opts.method)?;
        let x = preprocess::to_normalized_tensor(&pre, &self.device)?.squeeze(0)?;
        timings.add("preprocess", t.elapsed());

        let condition = match (&given, &pre.intrinsics) {
            (Some(g), Some(ks)) => {
                let w2c4: Vec<Matrix4<f64>> = g.iter().map(|(e, _)| *e).collect();
                let normed = normalize_extrinsics(&w2c4)?;
                Some(normed.iter().zip(ks).map(|(e, k)| (top3x4(e), from_rows3(k))).collect::<Vec<_>>())
            }
            _ => None,
        };
        let net_opts = NetOptions {
            strategy: opts.strategy,
            use_ray_pose: opts.use_ray_pose,
            infer_gs: opts.infer_gs,
            seed: opts.seed,
        };
        let t = Instant::now();
        let stage = Stage::start(format!("running the network on {} view(s) at {}x{}", images.len(), pre.width, pre.height));
        let out = self.model.forward(&x, condition.as_deref(), &net_opts, None)?;
        stage.finish();
        debug_assert!(t.elapsed() >= out.timings.iter().map(|s| s.1).sum());
        for (name, d) in &out.timings {
            timings.add(name, *d);
        }

        let t = Instant::now();
        let mut depth = out.depth;
        let mut extrinsics = out.cameras.as_ref().map(|c| c.iter().map(|(e, _)| *e).collect::<Vec<_>>());
        let mut intrinsics = out.cameras.as_ref().map(|c| c.iter().map(|(_, k)| *k).collect::<Vec<_>>());
        if let (Some(g), Some(pred_e), Some(ks)) = (&given, &extrinsics, &pre.intrinsics) {
            // The reference's API post-processing: user cameras win, the depth follows their scale.
            let input: Vec<Matrix3x4<f64>> = g.iter().map(|(e, _)| top3x4(e)).collect();
            let divisor = match align_to_input_extrinsics(pred_e, &input, true) {
                Ok(aligned) => aligned.depth_divisor,
                Err(e) => {
                    // One or two views, or camera centres on a line: the Sim(3) is undetermined (the
                    // reference raises here). The scale is still defined by the spread of the centres.
                    let s = centre_spread(pred_e) / centre_spread(&input);
                    let s = if s.is_finite() && s > 0.0 { s } else { 1.0 };
                    eprintln!("warning: {e:#}; aligning the scale by the camera-centre spread instead (scale {s:.4})");
                    s
                }
            };
            depth = (depth / divisor)?;
            extrinsics = Some(input);
            intrinsics = Some(ks.iter().map(from_rows3).collect());
        }
        let prediction = Prediction {
            names: names.to_vec(),
            height: pre.height,
            width: pre.width,
            images: pre.images_u8,
            depth,
            conf: out.depth_conf,
            ray: out.ray,
            ray_conf: out.ray_conf,
            sky: out.sky,
            extrinsics,
            intrinsics,
            gaussians: out.gaussians,
            reference_view: out.reference_view,
            is_metric: self.model.is_metric(),
        };
        timings.add("postprocess", t.elapsed());
        Ok(Run { prediction, timings })
    }
}

/// Cameras for the inputs, by view name; each must describe the original image size.
fn match_cameras(file: &CameraFile, names: &[String], images: &[image::RgbImage]) -> Result<Vec<(Matrix4<f64>, Matrix3<f64>)>> {
    names
        .iter()
        .zip(images)
        .map(|(name, im)| {
            let c = file
                .cameras
                .iter()
                .find(|c| &c.name == name)
                .with_context(|| format!("the cameras file has no camera named `{name}`"))?;
            if (c.width, c.height) != (im.width() as usize, im.height() as usize) {
                bail!("camera `{name}` is for {}x{}, the image is {}x{}", c.width, c.height, im.width(), im.height());
            }
            let w2c = Matrix4::from_fn(|r, col| c.w2c[r][col]);
            let k = Matrix3::new(c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0);
            Ok((w2c, k))
        })
        .collect()
}

/// RMS distance of the camera centres from their mean.
fn centre_spread(w2c: &[Matrix3x4<f64>]) -> f64 {
    let centres: Vec<nalgebra::Vector3<f64>> = w2c
        .iter()
        .map(|e| {
            let r = e.fixed_view::<3, 3>(0, 0);
            -(r.transpose() * e.fixed_view::<3, 1>(0, 3))
        })
        .collect();
    let mean = centres.iter().sum::<nalgebra::Vector3<f64>>() / centres.len() as f64;
    (centres.iter().map(|c| (c - mean).norm_squared()).sum::<f64>() / centres.len() as f64).sqrt()
}

fn top3x4(m: &Matrix4<f64>) -> Matrix3x4<f64> {
    m.fixed_view::<3, 4>(0, 0).into_owned()
}

fn to_rows3(k: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [[k[(0, 0)], k[(0, 1)], k[(0, 2)]], [k[(1, 0)], k[(1, 1)], k[(1, 2)]], [k[(2, 0)], k[(2, 1)], k[(2, 2)]]]
}

fn from_rows3(k: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| k[r][c])
}

impl Run {
    /// Writes the requested formats into `out_dir`; returns the written paths. Every payload is built
    /// before the first file is written, so an export that cannot be made leaves no output at all.
    pub fn export(&self, out_dir: &Path, formats: &[ExportFormat], opts: &ExportOptions) -> Result<Vec<PathBuf>> {
        let (pred, seed) = (&self.prediction, opts.seed);
        // shared by points.ply and scene.glb, and by the three Gaussian formats
        let points = match formats.iter().any(|f| matches!(f, ExportFormat::Points | ExportFormat::Glb)) {
            true => Some(export::points::colored_points(pred, &export::points::PointsOptions { seed, ..Default::default() })?),
            false => None,
        };
        let splats = match formats.iter().any(|f| f.needs_gaussians()) {
            true => Some(export::gaussians::to_splats(pred)?),
            false => None,
        };
        let (points, splats) = (points.as_ref(), splats.as_ref());
        let mut payloads: Vec<(PathBuf, Vec<u8>)> = Vec::new();
        for f in formats {
            let (name, bytes) = match f {
                ExportFormat::Npz | ExportFormat::Depth => continue, // encoded straight to their files below
                ExportFormat::Cameras => ("cameras.json", serde_json::to_vec_pretty(&export::cameras::cameras_of(pred)?)?),
                ExportFormat::Points => ("points.ply", export::points::points_ply_bytes(points.unwrap())),
                ExportFormat::Glb => ("scene.glb", export::glb::to_glb_bytes(&export::glb::scene_of(pred, points.unwrap())?)?),
                ExportFormat::Gaussians => ("gaussians.ply", splat_wgpu::ply::to_ply_bytes(splats.unwrap())?),
                ExportFormat::Spz => ("gaussians.spz", export::spz::to_spz_bytes(splats.unwrap())?),
                ExportFormat::Splat => ("gaussians.splat", export::splat::to_splat_bytes(splats.unwrap())?),
                ExportFormat::Colmap | ExportFormat::Transforms => {
                    let files = match f {
                        ExportFormat::Colmap => export::posed_scene::colmap_files(pred, seed, opts.colmap_text)?,
                        _ => export::posed_scene::transforms_files(pred, seed)?,
                    };
                    payloads.extend(files.into_iter().map(|(rel, b)| (out_dir.join(rel), b)));
                    continue;
                }
            };
            payloads.push((out_dir.join(name), bytes));
        }
        let mut written = Vec::new();
        if formats.contains(&ExportFormat::Depth) {
            let depth = pred.depth.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
            let (h, w) = (pred.height, pred.width);
            for (i, name) in pred.names.iter().enumerate() {
                written.push(export::depth_npy(&out_dir.join("depth"), name, &depth[i * h * w..(i + 1) * h * w], h, w, 1.0)?);
            }
        }
        if formats.contains(&ExportFormat::Npz) {
            let p = out_dir.join("results.npz");
            export::npz::write_npz(pred, &p)?;
            written.push(p);
        }
        for (path, bytes) in payloads {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            }
            export::write_atomically(&path, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
            written.push(path);
        }
        Ok(written)
    }

    /// One line: views, resolution, time per stage.
    pub fn summary(&self) -> String {
        let p = &self.prediction;
        let total: Duration = self.timings.stages.iter().map(|s| s.1).sum();
        let stages: Vec<String> =
            self.timings.stages.iter().map(|(n, d)| format!("{n} {:.2}s", d.as_secs_f64())).collect();
        format!(
            "reconstructed {} view(s) at {}x{} in {:.2}s ({}); reference view {}",
            p.names.len(),
            p.width,
            p.height,
            total.as_secs_f64(),
            stages.join(", "),
            p.names.get(p.reference_view).map(String::as_str).unwrap_or("?")
        )
    }
}
