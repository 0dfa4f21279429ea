//! One evaluation of the paper's objective on a clip (§3.2): run the RGC model, render the context views from the
//! cameras the camera head predicts (decoded as tensors, so the RGB loss reaches the camera decoder as well as the
//! rays, depth and Gaussian head), and add the weighted terms. `model::checkpoint::backward(&loss, params)` on the
//! result (it adds the gradients of the checkpointed heads) trains every box.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use candle_core::{DType, Tensor};

use super::losses::{camera_loss, mse, ray_loss, LossWeights};
use crate::lpips::Lpips;
use super::render_op::{pack_gaussians, Intrinsics, SplatRenderer};
use crate::model::camera::decode_pose_encoding_tensor;
use crate::model::net::{Da3Model, NetOptions};
use crate::model::ref_view::RefViewStrategy;

/// A clip of context views with its supervision.
pub struct Clip<'a> {
    /// ImageNet-normalised network input [V, 3, H, W].
    pub images: &'a Tensor,
    /// The same views in [0, 1], channels-last [V, H, W, 3].
    pub target_rgb: &'a Tensor,
    /// Ground-truth pose encodings [V, 9] (camera loss), relative to the first view.
    pub gt_pose: Option<&'a Tensor>,
    /// Ground-truth ray maps [V, h, w, 6] at the ray head's resolution (ray loss).
    pub gt_rays: Option<&'a Tensor>,
    /// Held-out views of the clip, rendered from their ground-truth cameras (RGB loss).
    pub targets: Option<Targets<'a>>,
}

/// Views the model does not see, with cameras in the clip's normalised first-view frame.
#[derive(Clone, Copy)]
pub struct Targets<'a> {
    /// [T, H, W, 3] in [0, 1]
    pub rgb: &'a Tensor,
    /// [T, 3, 4]
    pub w2c: &'a Tensor,
    pub intrinsics: &'a [Intrinsics],
    /// ground-truth context w2c [V, 3, 4]: the predicted context cameras' spread over theirs sets the targets' scale
    pub context_w2c: &'a Tensor,
}

/// The loss terms of one evaluation (scalars on the graph) and where the time went.
pub struct LossTerms {
    pub total: Tensor,
    pub mse: Tensor,
    pub lpips: Option<Tensor>,
    pub cam: Option<Tensor>,
    pub ray: Option<Tensor>,
    /// the intrinsics the views were rendered with (context views, then targets)
    pub intrinsics: Vec<Intrinsics>,
    /// the rendered views [V + T, H, W, 3] (context views from predicted cameras, then targets), detached
    pub rendered: Tensor,
    /// how many of `rendered` are context views
    pub context_views: usize,
    /// the scale applied to the targets' translations (predicted over true context-camera spread)
    pub target_scale: Option<f64>,
    /// model stages, then "render" and "losses"
    pub timings: Vec<(&'static str, Duration)>,
}

pub struct Objective {
    pub weights: LossWeights,
    /// width/height are taken from the clip
    pub renderer: SplatRenderer,
    pub lpips: Option<Lpips>,
}

/// How the context views are rendered. The rasterizer has no intrinsics gradient, so the intrinsics are constants of
/// each step: decoded from the prediction (`Predicted`) or given (`Fixed`, e.g. to hold them still while a finite-
/// difference check perturbs the weights). The focal lengths are trained by the camera loss.
#[derive(Clone, Debug, Default)]
pub enum RenderIntrinsics {
    #[default]
    Predicted,
    Fixed(Vec<Intrinsics>),
}

impl Objective {
    pub fn evaluate(&self, model: &Da3Model, clip: &Clip, intrinsics: &RenderIntrinsics) -> Result<LossTerms> {
        let (_, _, h, w) = clip.images.dims4()?;
        let opts = NetOptions { infer_gs: true, strategy: RefViewStrategy::First, ..Default::default() };
        let out = model.forward(clip.images, None, &opts, None)?;
        let mut timings = out.timings.clone();
        let t = Instant::now();
        let g = out.gaussians.as_ref().context("the objective needs a model with a Gaussian head")?;
        let n = g.means.dim(1)?;
        let packed = pack_gaussians(
            &g.means.squeeze(0)?,
            &g.rotations.squeeze(0)?,
            &g.scales.squeeze(0)?,
            &g.opacities.reshape(n)?,
            &g.harmonics.squeeze(0)?.transpose(1, 2)?, // [N, 3, K] -> [N, K, 3]
        )?;
        let pose = out.pose_enc.as_ref().context("the objective needs a model with a camera head")?;
        let (w2c, k) = decode_pose_encoding_tensor(pose, h, w)?;
        let intrinsics = match intrinsics {
            RenderIntrinsics::Predicted => intrinsics_of(&k)?,
            RenderIntrinsics::Fixed(given) => given.clone(),
        };
        let mut w2c = w2c.to_dtype(packed.dtype())?;
        let mut target_rgb = clip.target_rgb.clone();
        let mut intrinsics = intrinsics;
        let mut target_scale = None;
        if let Some(tg) = &clip.targets {
            // The model's frame is the first context view's, as is the targets'; its scale is the model's own
            // until the camera loss has pulled it to the normalised one, so the targets' translations follow the
            // predicted context cameras' spread (a constant of the step).
            let s = spread(&w2c)? / spread(tg.context_w2c)?.max(1e-9);
            let s = if s.is_finite() && s > 0.0 { s } else { 1.0 };
            let rot = tg.w2c.narrow(2, 0, 3)?;
            let t = (tg.w2c.narrow(2, 3, 1)? * s)?;
            w2c = Tensor::cat(&[w2c, Tensor::cat(&[rot, t], 2)?.to_dtype(packed.dtype())?], 0)?;
            target_rgb = Tensor::cat(&[target_rgb, tg.rgb.clone()], 0)?;
            intrinsics.extend_from_slice(tg.intrinsics);
            target_scale = Some(s);
        }
        let renderer = SplatRenderer { width: w, height: h, ..self.renderer.clone() };
        let rendered = renderer.render(&packed, &w2c, &intrinsics)?.narrow(3, 0, 3)?;
        timings.push(("render", t.elapsed()));

        let t = Instant::now();
        let wts = &self.weights;
        let l_mse = mse(&rendered, &target_rgb)?;
        let mut total = (&l_mse * wts.mse)?;
        let l_lpips = match (&self.lpips, wts.lpips > 0.0) {
            (Some(lp), true) => {
                let nchw = |t: &Tensor| t.permute((0, 3, 1, 2));
                let d = lp.forward(&nchw(&rendered)?, &nchw(&target_rgb)?)?.mean_all()?;
                total = (total + (&d * wts.lpips)?)?;
                Some(d)
            }
            _ => None,
        };
        let l_cam = match (clip.gt_pose, wts.cam > 0.0) {
            (Some(gt), true) => {
                let c = camera_loss(pose, gt)?;
                total = (total + (&c * wts.cam)?)?;
                Some(c)
            }
            _ => None,
        };
        let l_ray = match (clip.gt_rays, out.ray.as_ref(), wts.ray > 0.0) {
            (Some(gt), Some(ray), true) => {
                let r = ray_loss(ray, gt)?;
                total = (total + (&r * wts.ray)?)?;
                Some(r)
            }
            _ => None,
        };
        timings.push(("losses", t.elapsed()));
        let context_views = clip.images.dim(0)?;
        Ok(LossTerms { total, mse: l_mse, lpips: l_lpips, cam: l_cam, ray: l_ray, intrinsics, rendered: rendered.detach(), context_views, target_scale, timings })
    }
}

/// Pixel intrinsics [V, 3, 3] as the numbers the rasterizer takes.
pub fn intrinsics_of(k: &Tensor) -> Result<Vec<Intrinsics>> {
    Ok(k.to_dtype(DType::F64)?.to_vec3::<f64>()?.iter().map(|m| Intrinsics { fx: m[0][0], fy: m[1][1], cx: m[0][2], cy: m[1][2] }).collect())
}

/// Largest distance of a camera centre from the first one's, for w2c [V, 3, 4] (a number, no gradient).
fn spread(w2c: &Tensor) -> Result<f64> {
    let m = w2c.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    let centre = |e: &Vec<Vec<f64>>| -> [f64; 3] { std::array::from_fn(|c| -(0..3).map(|r| e[r][c] * e[r][3]).sum::<f64>()) };
    let c0 = centre(&m[0]);
    Ok(m.iter().map(|e| { let c = centre(e); (0..3).map(|i| (c[i] - c0[i]).powi(2)).sum::<f64>().sqrt() }).fold(0.0, f64::max))
}
