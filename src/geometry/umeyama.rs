//! Sim(3) pose alignment: `utils/pose_align.py: align_poses_umeyama` (with evo's
//! `umeyama_alignment` and `PosePath3D.align(correct_scale=True)`), its RANSAC variant, and
//! the API post-processing `_align_to_input_extrinsics_intrinsics` (spec f.2).

use super::numpy_rng::NumpyPcg64;
use super::rotation::{affine_inverse, to_homogeneous, top_3x4};
use anyhow::{bail, ensure, Result};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};

pub use super::sim3::Sim3;

/// evo `umeyama_alignment(x, y, with_scale=True)`: the Sim(3) taking points `x` onto `y`.
/// Fails like evo when the covariance has rank < 2.
pub fn umeyama_alignment(x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Result<Sim3> {
    ensure!(x.len() == y.len(), "umeyama: {} vs {} points", x.len(), y.len());
    ensure!(!x.is_empty(), "umeyama: no points");
    let n = x.len() as f64;
    let mean_x = x.iter().sum::<Vector3<f64>>() / n;
    let mean_y = y.iter().sum::<Vector3<f64>>() / n;
    let sigma_x = x.iter().map(|p| (p - mean_x).norm_squared()).sum::<f64>() / n;
    let mut cov = Matrix3::zeros();
    for (px, py) in x.iter().zip(y) {
        cov += (py - mean_y) * (px - mean_x).transpose();
    }
    cov /= n;
    ensure!(cov.iter().all(|v| v.is_finite()), "umeyama: non-finite covariance");
    let svd = cov.svd(true, true);
    let (u, v_t, d) = (svd.u.expect("U"), svd.v_t.expect("Vt"), svd.singular_values);
    if d.iter().filter(|&&s| s > f64::EPSILON).count() < 2 {
        bail!("Degenerate covariance rank, Umeyama alignment is not possible");
    }
    let mut s = Matrix3::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let rotation = u * s * v_t;
    let scale = (Matrix3::from_diagonal(&d) * s).trace() / sigma_x;
    let translation = mean_y - rotation * mean_x * scale;
    Ok(Sim3 { rotation, translation, scale })
}

/// RANSAC settings of `_ransac_align_sim3`; `Default` is what the API uses
/// (10 iterations, seed 42, subset ⌈N/2⌉ (≥ 3), threshold = median nearest-pose distance).
#[derive(Clone, Debug)]
pub struct SimRansac {
    pub sub_n: Option<usize>,
    pub inlier_thresh: Option<f64>,
    pub max_iters: usize,
    pub seed: u64,
}

impl Default for SimRansac {
    fn default() -> Self {
        SimRansac { sub_n: None, inlier_thresh: None, max_iters: 10, seed: 42 }
    }
}

fn centres(poses: &[Matrix4<f64>]) -> Vec<Vector3<f64>> {
    poses.iter().map(|p| p.fixed_view::<3, 1>(0, 3).into_owned()).collect()
}

fn subset<T: Clone>(v: &[T], idx: &[usize]) -> Vec<T> {
    idx.iter().map(|&i| v[i].clone()).collect()
}

/// numpy median (mean of the two middle values for an even count).
fn numpy_median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    }
}

fn ransac_sim3(pose_ref: &[Matrix4<f64>], pose_est: &[Matrix4<f64>], cfg: &SimRansac) -> Result<Sim3> {
    let n = pose_ref.len();
    let sub_n = match cfg.sub_n {
        None => 3.max(n.div_ceil(2)),
        Some(k) => 3.max(k.min(n)),
    };
    ensure!(sub_n <= n, "pose RANSAC: subset of {sub_n} from {n} poses");
    let (c_ref, c_est) = (centres(pose_ref), centres(pose_est));
    let sim0 = umeyama_alignment(&c_est, &c_ref)?;
    let thresh = match cfg.inlier_thresh {
        Some(t) => t,
        None => numpy_median(
            pose_est
                .iter()
                .map(|p| {
                    let c = sim0.apply_to_c2w(p).fixed_view::<3, 1>(0, 3).into_owned();
                    c_ref.iter().map(|r| (r - c).norm()).fold(f64::INFINITY, f64::min)
                })
                .collect(),
        ),
    };
    let mut rng = NumpyPcg64::from_seed(cfg.seed);
    let mut best_model = sim0;
    let mut best_inliers: Option<Vec<bool>> = None;
    let mut best_score = (-1i64, f64::INFINITY);
    for _ in 0..cfg.max_iters {
        let sample = rng.choice_without_replacement(n, sub_n)?;
        let Ok(sim) = umeyama_alignment(&subset(&c_est, &sample), &subset(&c_ref, &sample)) else {
            continue;
        };
        let errs: Vec<f64> = pose_est
            .iter()
            .zip(&c_ref)
            .map(|(p, r)| (sim.apply_to_c2w(p).fixed_view::<3, 1>(0, 3) - r).norm())
            .collect();
        let inliers: Vec<bool> = errs.iter().map(|&e| e <= thresh).collect();
        let k = inliers.iter().filter(|&&b| b).count() as i64;
        let mean_err = if k > 0 {
            errs.iter().zip(&inliers).filter(|(_, &b)| b).map(|(e, _)| e).sum::<f64>() / k as f64
        } else {
            f64::INFINITY
        };
        if k > best_score.0 || (k == best_score.0 && mean_err < best_score.1) {
            best_score = (k, mean_err);
            best_model = sim;
            best_inliers = Some(inliers);
        }
    }
    if let Some(mask) = best_inliers {
        let idx: Vec<usize> = (0..n).filter(|&i| mask[i]).collect();
        if idx.len() >= 3 {
            return umeyama_alignment(&subset(&c_est, &idx), &subset(&c_ref, &idx));
        }
    }
    Ok(best_model)
}

/// `align_poses_umeyama(ext_ref, ext_est, return_aligned=True, ransac, random_state)`.
///
/// Both inputs are w2c. The Sim(3) maps the *est* camera centres onto the *ref* ones
/// (c2w poses: ref ≈ sim ∘ est); the second output is est mapped into the ref frame, as
/// w2c (`affine_inverse` of the mapped c2w poses).
pub fn align_poses_umeyama(
    ext_ref: &[Matrix3x4<f64>],
    ext_est: &[Matrix3x4<f64>],
    ransac: Option<&SimRansac>,
) -> Result<(Sim3, Vec<Matrix3x4<f64>>)> {
    ensure!(
        ext_ref.len() == ext_est.len(),
        "align_poses_umeyama: {} reference vs {} estimated poses",
        ext_ref.len(),
        ext_est.len()
    );
    let pose_ref: Vec<Matrix4<f64>> = ext_ref.iter().map(|e| affine_inverse(&to_homogeneous(e))).collect();
    let pose_est: Vec<Matrix4<f64>> = ext_est.iter().map(|e| affine_inverse(&to_homogeneous(e))).collect();
    let sim = match ransac {
        None => umeyama_alignment(&centres(&pose_est), &centres(&pose_ref))?,
        Some(cfg) => ransac_sim3(&pose_ref, &pose_est, cfg)?,
    };
    let aligned = pose_est.iter().map(|p| top_3x4(&affine_inverse(&sim.apply_to_c2w(p)))).collect();
    Ok((sim, aligned))
}

/// The Gaussian adapter's pose scale when ground-truth poses were given (spec d.3, last note):
/// `batch_align_poses_umeyama(ref = gt, est = predicted)` without RANSAC, 1.0 when the
/// alignment fails (the reference catches the error), `None` when the two sets are equal
/// (the reference then skips the scaling). The caller clamps it to [1/3, 3] and multiplies the
/// c2w translations and the Gaussian depths by it.
pub fn gs_pose_scale(gt_w2c: &[Matrix3x4<f64>], predicted_w2c: &[Matrix3x4<f64>]) -> Option<f64> {
    if gt_w2c == predicted_w2c {
        return None;
    }
    Some(align_poses_umeyama(gt_w2c, predicted_w2c, None).map_or(1.0, |(sim, _)| sim.scale))
}

/// Result of [`align_to_input_extrinsics`].
#[derive(Clone, Debug)]
pub struct InputAlignment {
    /// The Sim(3) from input c2w poses onto predicted ones.
    pub sim3: Sim3,
    /// The output extrinsics (w2c).
    pub extrinsics: Vec<Matrix3x4<f64>>,
    /// Divide the predicted depth by this (1.0 when the depth is left alone).
    pub depth_divisor: f64,
}

impl InputAlignment {
    /// `prediction.depth /= scale` (a no-op when `depth_divisor` is 1).
    pub fn apply_to_depth(&self, depth: &mut [f32]) {
        if self.depth_divisor != 1.0 {
            for d in depth {
                *d = (*d as f64 / self.depth_divisor) as f32;
            }
        }
    }
}

/// `_align_to_input_extrinsics_intrinsics` for user-given poses (spec f.2).
///
/// `align_poses_umeyama(ref = predicted, est = input)` with RANSAC when there are >= 10 views.
/// With `align_to_input_ext_scale` (the API default) the output extrinsics are the input ones
/// and the depth must be divided by the Sim(3) scale; otherwise the output extrinsics are the
/// input poses mapped into the prediction's frame and the depth is unchanged. The reference
/// also replaces the predicted intrinsics by the (processed) input intrinsics; that copy is
/// the caller's.
pub fn align_to_input_extrinsics(
    predicted_w2c: &[Matrix3x4<f64>],
    input_w2c: &[Matrix3x4<f64>],
    align_to_input_ext_scale: bool,
) -> Result<InputAlignment> {
    let ransac = SimRansac::default();
    let use_ransac = input_w2c.len() >= 10;
    let (sim3, aligned) = align_poses_umeyama(predicted_w2c, input_w2c, use_ransac.then_some(&ransac))?;
    Ok(if align_to_input_ext_scale {
        InputAlignment { depth_divisor: sim3.scale, sim3, extrinsics: input_w2c.to_vec() }
    } else {
        InputAlignment { depth_divisor: 1.0, sim3, extrinsics: aligned }
    })
}
