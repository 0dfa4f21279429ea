//! Where the [`Prediction`] of a set of posed views comes from, behind one interface ([`ViewPredictor`]):
//!
//! - the network: [`Engine`] (the views' images through the model, the first view as the reference);
//! - a replay of the ground truth: [`GroundTruthReplay`], a scene's own Gaussians and true cameras, optionally
//!   moved into another similarity frame (a known Sim(3)) and with known per-view rotation errors.
//!
//! Consumers (evaluation's `eval::benchmark::evaluate_scene`) take any `ViewPredictor`, so their code path —
//! alignment, target renders, metrics — can be run on a prediction whose answer is known in closed form.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::data::Frame;
use crate::geometry::rotation::{mat_to_quat, quat_to_mat, top_3x4};
use crate::geometry::umeyama::Sim3;
use crate::model::ref_view::RefViewStrategy;
use crate::pipeline::{Engine, ReconstructOptions};
use crate::prediction::{Gaussians, Prediction};
use crate::preprocess::{load_rgb8, preprocess, ResizeMethod};
use crate::train::render_op::{pack_prediction_gaussians, Intrinsics, RasterBackend, SplatRenderer, RENDER_CHANNELS};

/// What a source is asked for: these frames (their images and, for a replay, their true cameras), processed as the
/// network's input would be.
#[derive(Clone, Copy, Debug)]
pub struct ViewRequest<'a> {
    /// the views, in the prediction's order
    pub frames: &'a [Frame],
    pub process_res: usize,
    pub method: ResizeMethod,
    pub seed: u64,
}

/// A source of predictions for posed views: cameras (w2c, OpenCV axes) and intrinsics at the processed size, depth,
/// and Gaussians where the source makes them. The prediction's world frame is the source's own (any similarity
/// frame of the truth: consumers align).
pub trait ViewPredictor {
    fn predict(&self, request: &ViewRequest<'_>) -> Result<Prediction>;
}

impl ViewPredictor for Engine {
    /// The network on the views' image files (named by their stems), the first view as the reference; Gaussians
    /// when the model has a Gaussian head or is an RGC model.
    fn predict(&self, request: &ViewRequest<'_>) -> Result<Prediction> {
        let paths: Vec<PathBuf> = request.frames.iter().map(|f| f.image.clone()).collect();
        Ok(self.reconstruct_files(&paths, None, &request.reconstruct_options(self))?.prediction)
    }
}

impl ViewRequest<'_> {
    /// How the views are run through `engine`'s model: at the request's size and seed, the first view as the
    /// reference, with Gaussians when the model has a Gaussian head or is an RGC model.
    pub fn reconstruct_options(&self, engine: &Engine) -> ReconstructOptions {
        let cfg = engine.model.main_net().config();
        ReconstructOptions {
            process_res: self.process_res,
            method: self.method,
            strategy: RefViewStrategy::First,
            infer_gs: cfg.gs_head.is_some() || cfg.rgc.is_some(),
            seed: self.seed,
            ..Default::default()
        }
    }
}

/// The ground truth behind the network's interface: the scene's Gaussians and each requested frame's true camera.
///
/// - `frame`: the world frame the prediction is reported in. A point x of the truth is `s·R·x + t` there; a camera
///   moves with it (c2w' = S·c2w, [`Sim3::apply_to_c2w`]: rotation R·R_c2w, centre s·R·c + t); a Gaussian's mean
///   maps like a point, its rotation is turned by R and its scales multiplied by s.
/// - `rotation_errors`: by frame name, a rotation W (in the prediction's world frame) that turns that view's camera
///   about its own centre: c2w rotation W·R_c2w, centre unchanged (w2c rotation R_w2c·Wᵀ). Views not listed get
///   their camera exactly.
///
/// With the identity frame and no rotation errors every predicted camera is the frame's `w2c` bit for bit. Depth is
/// the Gaussians' expected depth rendered at each view (the depth `synthesize` stores, for the identity frame);
/// confidence is 1; there are no ray maps or sky. The images and intrinsics go through the same preprocessing as
/// the network's input (the frames' true intrinsics adjusted to the processed size).
#[derive(Clone, Debug)]
pub struct GroundTruthReplay {
    /// in the truth's world frame
    pub gaussians: splat_wgpu::Gaussians,
    pub frame: Sim3,
    pub rotation_errors: BTreeMap<String, Matrix3<f64>>,
    /// renders the depth maps
    pub backend: RasterBackend,
}

impl GroundTruthReplay {
    /// The truth itself: identity frame, no rotation errors, depth from the CPU rasterizer in f32.
    pub fn new(gaussians: splat_wgpu::Gaussians) -> Self {
        Self { gaussians, frame: Sim3::identity(), rotation_errors: BTreeMap::new(), backend: RasterBackend::CpuF32 }
    }

    /// Reports everything in the similarity frame `frame` of the truth.
    pub fn in_frame(mut self, frame: Sim3) -> Self {
        self.frame = frame;
        self
    }

    /// Turns the camera of the frame named `name` about its centre by the world rotation `w` (see the type's docs).
    pub fn with_rotation_error(mut self, name: impl Into<String>, w: Matrix3<f64>) -> Self {
        self.rotation_errors.insert(name.into(), w);
        self
    }

    fn frame_is_identity(&self) -> bool {
        self.frame == Sim3::identity()
    }

    /// The camera (w2c) this replay predicts for `frame`.
    pub fn predicted_w2c(&self, frame: &Frame) -> Matrix4<f64> {
        let r = frame.w2c.fixed_view::<3, 3>(0, 0).into_owned();
        let t = frame.w2c.fixed_view::<3, 1>(0, 3).into_owned();
        // c2w' = S·c2w written on the w2c [R | t]: R' = R·R_sᵀ, t' = s·t − R'·t_s (exact for the identity frame)
        let s = &self.frame;
        let mut r1: Matrix3<f64> = r * s.rotation.transpose();
        let mut t1: Vector3<f64> = t * s.scale - r1 * s.translation;
        if let Some(w) = self.rotation_errors.get(&frame.name) {
            let centre = -(r1.transpose() * t1);
            r1 = r1 * w.transpose();
            t1 = -(r1 * centre);
        }
        let mut out = Matrix4::identity();
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r1);
        out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t1);
        out
    }

    /// The Gaussians in the prediction's frame. SH beyond degree 0 would have to turn with the frame's rotation:
    /// refused unless the rotation is the identity.
    pub fn predicted_gaussians(&self) -> Result<splat_wgpu::Gaussians> {
        let g = &self.gaussians;
        g.validate()?;
        if self.frame_is_identity() {
            return Ok(g.clone());
        }
        let s = &self.frame;
        ensure!(
            g.sh_degree == 0 || s.rotation == Matrix3::identity(),
            "the ground-truth replay turns SH of degree 0 only (these Gaussians have degree {}) into a rotated frame",
            g.sh_degree
        );
        let means = g
            .means
            .iter()
            .map(|m| {
                let p = s.rotation * Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) * s.scale + s.translation;
                [p.x as f32, p.y as f32, p.z as f32]
            })
            .collect();
        let quats_wxyz = g
            .quats_wxyz
            .iter()
            .map(|q| {
                // quat_to_mat / mat_to_quat take (x, y, z, w)
                let r = s.rotation * quat_to_mat([q[1] as f64, q[2] as f64, q[3] as f64, q[0] as f64]);
                let [x, y, z, w] = mat_to_quat(&r);
                [w as f32, x as f32, y as f32, z as f32]
            })
            .collect();
        let scales = g.scales.iter().map(|&v| v.map(|x| (x as f64 * s.scale) as f32)).collect();
        Ok(splat_wgpu::Gaussians { means, quats_wxyz, scales, opacities: g.opacities.clone(), sh: g.sh.clone(), sh_degree: g.sh_degree })
    }
}

/// splat-wgpu's Gaussians as a prediction's tensors on the CPU ([1, N, ...], harmonics [1, N, 3, K]).
pub fn prediction_gaussians(g: &splat_wgpu::Gaussians) -> Result<Gaussians> {
    g.validate()?;
    let (n, k) = (g.len(), g.num_sh());
    let dev = Device::Cpu;
    let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let mut harmonics = vec![0f32; n * 3 * k];
    for i in 0..n {
        for j in 0..k {
            for c in 0..3 {
                harmonics[(i * 3 + c) * k + j] = g.sh[i * k + j][c];
            }
        }
    }
    Ok(Gaussians {
        means: Tensor::from_vec(flat3(&g.means[..]), (1, n, 3), &dev)?,
        scales: Tensor::from_vec(flat3(&g.scales[..]), (1, n, 3), &dev)?,
        rotations: Tensor::from_vec(g.quats_wxyz.iter().flatten().copied().collect::<Vec<f32>>(), (1, n, 4), &dev)?,
        harmonics: Tensor::from_vec(harmonics, (1, n, 3, k), &dev)?,
        opacities: Tensor::from_vec(g.opacities.clone(), (1, n), &dev)?,
    })
}

impl ViewPredictor for GroundTruthReplay {
    fn predict(&self, request: &ViewRequest<'_>) -> Result<Prediction> {
        let frames = request.frames;
        ensure!(!frames.is_empty(), "no views to predict");
        let paths: Vec<PathBuf> = frames.iter().map(|f| f.image.clone()).collect();
        let raw: Vec<image::RgbImage> = paths.iter().map(|p| load_rgb8(p)).collect::<Result<_>>()?;
        let ks: Vec<[[f64; 3]; 3]> = frames.iter().map(|f| std::array::from_fn(|r| std::array::from_fn(|c| f.k[(r, c)]))).collect();
        let pre = preprocess(&raw, Some(&ks), request.process_res, request.method)?;
        let pre_ks = pre.intrinsics.clone().context("preprocessing returned no intrinsics")?;
        let (n, h, w) = (frames.len(), pre.height, pre.width);

        let w2c: Vec<Matrix4<f64>> = frames.iter().map(|f| self.predicted_w2c(f)).collect();
        let gaussians = prediction_gaussians(&self.predicted_gaussians()?)?;

        // depth: the expected depth ΣzαT / α (0 where α < 1e-6, as splat-wgpu's `expected_depth`) at every view
        let packed = pack_prediction_gaussians(&gaussians)?;
        let cams: Vec<f32> = w2c.iter().flat_map(|m| (0..3).flat_map(move |r| (0..4).map(move |c| m[(r, c)] as f32))).collect();
        let cams = Tensor::from_vec(cams, (n, 3, 4), packed.device())?.to_dtype(packed.dtype())?;
        let intr: Vec<Intrinsics> = pre_ks.iter().map(|k| Intrinsics { fx: k[0][0], fy: k[1][1], cx: k[0][2], cy: k[1][2] }).collect();
        let renderer = SplatRenderer { backend: self.backend.clone(), options: Default::default(), width: w, height: h };
        let px = renderer.render(&packed, &cams, &intr)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let depth: Vec<f32> = px
            .chunks_exact(RENDER_CHANNELS)
            .map(|p| if p[3] < 1e-6 { 0.0 } else { p[4] / p[3] })
            .collect();

        Ok(Prediction {
            names: crate::inputs::view_names(&paths),
            height: h,
            width: w,
            images: pre.images_u8,
            depth: Tensor::from_vec(depth, (n, h, w), &Device::Cpu)?,
            conf: Tensor::ones((n, h, w), DType::F32, &Device::Cpu)?,
            ray: None,
            ray_conf: None,
            sky: None,
            extrinsics: Some(w2c.iter().map(top_3x4).collect()),
            intrinsics: Some(pre_ks.iter().map(|k| Matrix3::from_fn(|r, c| k[r][c])).collect()),
            gaussians: Some(gaussians),
            // the world frame is the truth's (moved by `frame`), not the first camera's
            reference_view: 0,
            is_metric: false,
        })
    }
}
