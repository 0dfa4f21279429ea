//! Training clips: which frames of a scene a step uses, and their tensors.
//!
//! A clip has N context views `s, s+g, …, s+(N−1)g` (g = the scheduler's interval, shrunk when the scene is too
//! short for it) and up to T target views drawn from the frames strictly between the first and last context view
//! that are not context views ("inside the clip"; none when g = 1).
//!
//! Ground truth is expressed **relative to the first context view** (its camera is the identity) and scaled so
//! the farthest context camera centre is at distance 1 from it (the two-view baseline normalisation of
//! pixelSplat/NoPoSplat, taken over all context views; a clip whose centres coincide keeps scale 1). The model runs
//! with the first view as its reference view (`RefViewStrategy::First`), so its predicted frame is this frame.

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Matrix3x4, Matrix4};
use rand::Rng;

use super::render_op::Intrinsics;
use crate::data::Scene;
use crate::geometry::extri_intri_to_pose_encoding;
use crate::geometry::rotation::{affine_inverse, top_3x4};
use crate::model::lifting::{camera_tensors, rays_from_cameras};
use crate::preprocess::{load_rgb8, preprocess, to_normalized_tensor, ResizeMethod};

/// Frame indices of one clip.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClipFrames {
    pub context: Vec<usize>,
    pub targets: Vec<usize>,
    /// the interval actually used (≤ the one asked for)
    pub interval: usize,
}

/// Picks the frames of a clip of `views` context views at `interval` from a scene of `frames` frames.
pub fn sample_clip(frames: usize, views: usize, interval: usize, targets: usize, rng: &mut impl Rng) -> Result<ClipFrames> {
    ensure!(views >= 1 && frames >= views, "a clip of {views} views needs at least {views} frames, the scene has {frames}");
    let g = if views == 1 { interval.max(1) } else { interval.max(1).min((frames - 1) / (views - 1)) };
    let span = (views - 1) * g;
    let start = rng.random_range(0..frames - span);
    let context: Vec<usize> = (0..views).map(|k| start + k * g).collect();
    let mut between: Vec<usize> = (start..=start + span).filter(|i| !context.contains(i)).collect();
    let mut picked = Vec::new();
    while picked.len() < targets && !between.is_empty() {
        picked.push(between.swap_remove(rng.random_range(0..between.len())));
    }
    picked.sort();
    Ok(ClipFrames { context, targets: picked, interval: g })
}

/// Ground-truth cameras of the views rendered from given poses.
pub struct TargetViews {
    /// [T, H, W, 3] in [0, 1]
    pub rgb: Tensor,
    /// [T, 3, 4] in the clip's normalised frame
    pub w2c: Tensor,
    pub intrinsics: Vec<Intrinsics>,
}

/// The tensors of a clip (see `train::objective::Clip` for how they are used).
pub struct ClipTensors {
    /// ImageNet-normalised context views [N, 3, H, W]
    pub images: Tensor,
    /// context views in [0, 1], [N, H, W, 3]
    pub rgb: Tensor,
    /// [N, 9] pose encodings (relative, scale-normalised)
    pub gt_pose: Tensor,
    /// [N, h, w, 6] ray maps at the ray head's resolution
    pub gt_rays: Tensor,
    /// w2c [N, 3, 4] and pixel K [N, 3, 3] of the context views, normalised
    pub gt_w2c: Tensor,
    pub gt_k: Tensor,
    pub targets: Option<TargetViews>,
    /// the factor camera translations were divided by
    pub scale: f64,
    pub height: usize,
    pub width: usize,
}

/// The ray head's output size for an H×W input (8 cells per 14-pixel patch).
pub fn ray_map_size(height: usize, width: usize) -> (usize, usize) {
    (8 * height / 14, 8 * width / 14)
}

/// Relative, scale-normalised w2c of `poses` with respect to `poses[0]`; the scale is set by the first `context`
/// cameras (see the module docs). Returns the cameras and the scale divided out.
pub fn normalise_cameras(poses: &[Matrix4<f64>], context: usize) -> (Vec<Matrix3x4<f64>>, f64) {
    let c2w0 = affine_inverse(&poses[0]);
    let rel: Vec<Matrix4<f64>> = poses.iter().map(|p| p * c2w0).collect();
    // centre of camera i in the first camera's frame: −Rᵀt
    let centre = |m: &Matrix4<f64>| -(m.fixed_view::<3, 3>(0, 0).transpose() * m.fixed_view::<3, 1>(0, 3));
    let spread = rel[..context].iter().map(|m| centre(m).norm()).fold(0.0, f64::max);
    let scale = if spread > 1e-9 { spread } else { 1.0 };
    let cams = rel
        .iter()
        .map(|m| {
            let mut e = top_3x4(m);
            for r in 0..3 {
                e[(r, 3)] /= scale;
            }
            e
        })
        .collect();
    (cams, scale)
}

/// Loads and preprocesses the frames of a clip exactly as `reconstruct` does (`res`, `method`), with the
/// intrinsics adjusted by the same resize and crop.
pub fn load_clip(scene: &Scene, frames: &ClipFrames, res: usize, method: ResizeMethod, dtype: DType, device: &Device) -> Result<ClipTensors> {
    let order: Vec<usize> = frames.context.iter().chain(&frames.targets).copied().collect();
    let mut images = Vec::with_capacity(order.len());
    let mut ks = Vec::with_capacity(order.len());
    for &i in &order {
        let f = &scene.frames[i];
        let img = load_rgb8(&f.image)?;
        ensure!(
            (img.width() as usize, img.height() as usize) == (f.width, f.height),
            "{}: the image is {}x{}, its camera says {}x{}",
            f.image.display(),
            img.width(),
            img.height(),
            f.width,
            f.height
        );
        images.push(img);
        ks.push(std::array::from_fn(|r| std::array::from_fn(|c| f.k[(r, c)])));
    }
    let p = preprocess(&images, Some(&ks), res, method).with_context(|| format!("preprocessing a clip of scene `{}`", scene.name))?;
    let (h, w) = (p.height, p.width);
    let ks: Vec<Matrix3<f64>> = p.intrinsics.as_ref().unwrap().iter().map(|k| Matrix3::from_fn(|r, c| k[r][c])).collect();
    let poses: Vec<Matrix4<f64>> = order.iter().map(|&i| scene.frames[i].w2c).collect();
    let n = frames.context.len();
    let (cams, scale) = normalise_cameras(&poses, n);

    let normalized = to_normalized_tensor(&p, device)?.squeeze(0)?;
    let rgb_all = to_unit_rgb(&p.images_u8, h, w, device)?;
    let context_cams: Vec<(Matrix3x4<f64>, Matrix3<f64>)> = (0..n).map(|i| (cams[i], ks[i])).collect();
    let enc: Vec<f64> = context_cams.iter().flat_map(|(e, k)| extri_intri_to_pose_encoding(e, k, h, w)).collect();
    let gt_pose = Tensor::from_vec(enc, (n, 9), device)?.to_dtype(dtype)?;
    let (gt_w2c, gt_k) = camera_tensors(&context_cams, DType::F64, device)?;
    let (rh, rw) = ray_map_size(h, w);
    let gt_rays = rays_from_cameras(&gt_w2c, &gt_k, rh, rw, h, w)?.to_dtype(dtype)?;
    let targets = if frames.targets.is_empty() {
        None
    } else {
        let t_cams: Vec<(Matrix3x4<f64>, Matrix3<f64>)> = (n..order.len()).map(|i| (cams[i], ks[i])).collect();
        let (t_w2c, _) = camera_tensors(&t_cams, dtype, device)?;
        Some(TargetViews {
            rgb: rgb_all.narrow(0, n, order.len() - n)?.to_dtype(dtype)?,
            w2c: t_w2c,
            intrinsics: t_cams.iter().map(|(_, k)| Intrinsics { fx: k[(0, 0)], fy: k[(1, 1)], cx: k[(0, 2)], cy: k[(1, 2)] }).collect(),
        })
    };
    Ok(ClipTensors {
        images: normalized.narrow(0, 0, n)?.to_dtype(dtype)?,
        rgb: rgb_all.narrow(0, 0, n)?.to_dtype(dtype)?,
        gt_pose,
        gt_rays,
        gt_w2c: gt_w2c.to_dtype(dtype)?,
        gt_k: gt_k.to_dtype(dtype)?,
        targets,
        scale,
        height: h,
        width: w,
    })
}

/// uint8 RGB images to [V, H, W, 3] f32 in [0, 1].
fn to_unit_rgb(images: &[image::RgbImage], h: usize, w: usize, device: &Device) -> Result<Tensor> {
    let data: Vec<f32> = images.iter().flat_map(|im| im.as_raw().iter().map(|&v| v as f32 / 255.0)).collect();
    Ok(Tensor::from_vec(data, (images.len(), h, w, 3), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, SeedableRng};

    #[test]
    fn clips_fit_the_scene_and_targets_lie_between_context_views() {
        let mut rng = StdRng::seed_from_u64(3);
        for _ in 0..200 {
            let c = sample_clip(40, 4, 15, 2, &mut rng).unwrap();
            assert_eq!(c.interval, 13, "15 does not fit 4 views in 40 frames");
            assert!(*c.context.last().unwrap() < 40);
            assert!(c.targets.iter().all(|t| *t > c.context[0] && *t < c.context[3] && !c.context.contains(t)));
            assert_eq!(c.targets.len(), 2);
        }
        let dense = sample_clip(10, 3, 1, 2, &mut rng).unwrap();
        assert!(dense.targets.is_empty(), "interval 1 leaves no frame between the context views");
        assert!(sample_clip(2, 3, 1, 0, &mut rng).unwrap_err().to_string().contains("needs at least 3 frames"));
    }

    #[test]
    fn normalised_cameras_start_at_identity_with_unit_spread() {
        let pose = |tx: f64, ty: f64, yaw: f64| {
            let r = nalgebra::Rotation3::from_euler_angles(0.0, yaw, 0.0);
            let mut m = Matrix4::identity();
            m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
            m[(0, 3)] = tx;
            m[(1, 3)] = ty;
            m
        };
        let poses = [pose(1.0, 2.0, 0.3), pose(3.0, 2.0, 0.1), pose(1.0, 6.0, -0.2), pose(9.0, 9.0, 0.0)];
        let (cams, scale) = normalise_cameras(&poses, 3);
        assert!((cams[0] - Matrix3x4::identity()).norm() < 1e-12);
        let centre = |e: &Matrix3x4<f64>| -(e.fixed_view::<3, 3>(0, 0).transpose() * e.fixed_view::<3, 1>(0, 3));
        let spread = cams[..3].iter().map(|e| centre(e).norm()).fold(0.0, f64::max);
        assert!((spread - 1.0).abs() < 1e-12);
        // relative poses are preserved up to the scale: camera 1 seen from camera 0
        let rel = poses[1] * affine_inverse(&poses[0]);
        assert!((cams[1].fixed_view::<3, 3>(0, 0) - rel.fixed_view::<3, 3>(0, 0)).norm() < 1e-12);
        assert!((cams[1].fixed_view::<3, 1>(0, 3) * scale - rel.fixed_view::<3, 1>(0, 3)).norm() < 1e-12);
    }
}
