//! Rays → camera: the weighted-homography RANSAC of `utils/ray_utils.py`
//! (`get_extrinsic_from_camray`, spec section e), computed in f64.
//!
//! Per view, with N = h·w ray-map cells:
//! 1. src = NDC cell centres (x, y), dst = ray direction (dx/dz, dy/dz) where |dz| > 1e-4;
//!    weights = ray_conf, zeroed where the z-test fails (also for the translation average).
//!    Cells failing the test keep their raw (dx, dy) and still take part in inlier tests
//!    with weight 0, as in the reference.
//! 2. Candidates: the max(8, ⌊0.3·N⌋) highest weights. 100 hypotheses × 8 candidates,
//!    indices from a [`RansacSampler`]; weighted DLT (rows scaled by √w), H = null vector / H₂₂.
//! 3. Inliers: reprojection error < 0.2; score = Σ inlier weights; first best hypothesis wins.
//! 4. Refit on its inliers (above 8000: the top 95 % by weight, at least 8000, then a random
//!    8000 of them); det(H) < 0 → −H; QL via QR of H·P; R = Q (c2w rotation), L /= L₂₂.
//! 5. focal = 1/(L₀₀, L₁₁), principal point = (L₂₀, L₂₁) + 1 (NDC, image side = 2);
//!    t = Σ w·origin / Σ w.
//!
//! Sorting reproduces torch's unstable CPU `argsort` (see [`super::torch_sort`]), so tied
//! weights are ordered as in the reference.

use super::rotation::{affine_inverse, compose, to_homogeneous, top_3x4};
use super::sampler::RansacSampler;
use super::torch_sort::argsort_descending;
use anyhow::{bail, ensure, Result};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, SMatrix, SymmetricEigen, Vector3};
use rayon::prelude::*;

/// Number of RANSAC hypotheses.
pub const RANSAC_ITERS: usize = 100;
/// Points per hypothesis.
pub const POINTS_PER_HYPOTHESIS: usize = 8;
/// Fraction of the cells (highest weights first) hypotheses are drawn from.
pub const CANDIDATE_RATIO: f64 = 0.3;
/// Inlier threshold on the reprojection error, in NDC units.
pub const REPROJ_THRESHOLD: f64 = 0.2;
/// Minimum |z| of a ray direction for it to count.
pub const Z_THRESHOLD: f64 = 1e-4;
/// Above this many inliers the refit uses a random subset of this size.
pub const MAX_REFIT_INLIERS: usize = 8000;

/// One solved camera, in the NDC units `camray_to_caminfo` returns.
#[derive(Clone, Debug, PartialEq)]
pub struct RayPose {
    /// Camera-to-world rotation.
    pub c2w_rotation: Matrix3<f64>,
    /// Camera centre in world coordinates (c2w translation).
    pub translation: Vector3<f64>,
    /// (f_x, f_y) for an image of side 2.
    pub focal: [f64; 2],
    /// (c_x, c_y) for an image spanning [0, 2].
    pub principal_point: [f64; 2],
}

impl RayPose {
    /// [R | t] as a 4x4 camera-to-world matrix.
    pub fn c2w(&self) -> Matrix4<f64> {
        to_homogeneous(&compose(&self.c2w_rotation, &self.translation))
    }

    /// World-to-camera extrinsics as the net stores them: `affine_inverse([R|t])[:3]`.
    pub fn w2c(&self) -> Matrix3x4<f64> {
        top_3x4(&affine_inverse(&self.c2w()))
    }

    /// Pixel intrinsics for the input image (`_process_ray_pose_estimation`):
    /// fx = f_x/2·W, fy = f_y/2·H, cx = c_x·W/2, cy = c_y·H/2.
    pub fn intrinsics(&self, image_height: usize, image_width: usize) -> Matrix3<f64> {
        let (h, w) = (image_height as f64, image_width as f64);
        Matrix3::new(
            self.focal[0] / 2.0 * w,
            0.0,
            self.principal_point[0] * w * 0.5,
            0.0,
            self.focal[1] / 2.0 * h,
            self.principal_point[1] * h * 0.5,
            0.0,
            0.0,
            1.0,
        )
    }
}

/// How many top-weighted cells hypotheses are drawn from: max(8, int(0.3·N)).
pub fn candidate_count(n_cells: usize) -> usize {
    POINTS_PER_HYPOTHESIS.max((n_cells as f64 * CANDIDATE_RATIO) as usize)
}

/// The [100, 8] hypothesis table: one `randperm(n_sample)[:8]` per hypothesis.
pub fn draw_hypothesis_table(
    sampler: &mut dyn RansacSampler,
    n_cells: usize,
) -> Result<Vec<[usize; POINTS_PER_HYPOTHESIS]>> {
    let n_sample = candidate_count(n_cells);
    (0..RANSAC_ITERS)
        .map(|_| {
            let row = sampler.randperm_prefix(n_sample, POINTS_PER_HYPOTHESIS)?;
            ensure!(row.len() == POINTS_PER_HYPOTHESIS, "sampler returned {} indices", row.len());
            let mut out = [0; POINTS_PER_HYPOTHESIS];
            out.copy_from_slice(&row);
            Ok(out)
        })
        .collect()
}

/// Solves every view of a ray map: `ray` is [views, h, w, 6] (direction, origin),
/// `conf` is [views, h, w]. Draws the hypothesis table once, then solves views in order,
/// which is also the reference's order of random draws.
pub fn solve_ray_poses(
    ray: &[f32],
    conf: &[f32],
    views: usize,
    h: usize,
    w: usize,
    sampler: &mut dyn RansacSampler,
) -> Result<Vec<RayPose>> {
    let n = h * w;
    ensure!(
        ray.len() == views * n * 6 && conf.len() == views * n,
        "solve_ray_poses: ray has {} values and conf {}, expected {views}x{h}x{w}x6 and {views}x{h}x{w}",
        ray.len(),
        conf.len()
    );
    let table = draw_hypothesis_table(sampler, n)?;
    (0..views)
        .map(|v| {
            solve_ray_pose(&ray[v * n * 6..(v + 1) * n * 6], &conf[v * n..(v + 1) * n], h, w, &table, sampler)
        })
        .collect()
}

/// Solves one view ([h, w, 6] rays, [h, w] confidences) with a given hypothesis table.
/// The sampler is only used for the > 8000-inlier subsample.
pub fn solve_ray_pose(
    ray: &[f32],
    conf: &[f32],
    h: usize,
    w: usize,
    table: &[[usize; POINTS_PER_HYPOTHESIS]],
    sampler: &mut dyn RansacSampler,
) -> Result<RayPose> {
    let n = h * w;
    ensure!(
        ray.len() == n * 6 && conf.len() == n,
        "solve_ray_pose: ray has {} values and conf {}, expected {h}x{w}x6 and {h}x{w}",
        ray.len(),
        conf.len()
    );
    ensure!(n >= POINTS_PER_HYPOTHESIS, "solve_ray_pose: ray map {h}x{w} has fewer than 8 cells");
    ensure!(!table.is_empty(), "solve_ray_pose: empty hypothesis table");
    let cells = Cells::new(ray, conf, h, w)?;

    let n_sample = candidate_count(n);
    let candidates = argsort_descending(&cells.weight);
    let candidates = &candidates[..n_sample];
    for (r, row) in table.iter().enumerate() {
        ensure!(
            row.iter().all(|&i| i < n_sample),
            "hypothesis row {r} indexes beyond the {n_sample} candidates"
        );
    }

    let hypotheses: Vec<Matrix3<f64>> = table
        .iter()
        .map(|row| cells.fit(row.iter().map(|&i| candidates[i])))
        .collect();
    let scores: Vec<f64> = hypotheses.par_iter().map(|hm| cells.score(hm)).collect();
    let mut best = 0;
    for (i, &s) in scores.iter().enumerate() {
        if s > scores[best] {
            best = i;
        }
    }

    let inliers: Vec<usize> = (0..n).filter(|&i| cells.is_inlier(&hypotheses[best], i)).collect();
    ensure!(
        inliers.len() >= 4,
        "ray pose: best hypothesis has {} inliers, at least 4 are needed",
        inliers.len()
    );
    let inlier_weights: Vec<f64> = inliers.iter().map(|&i| cells.weight[i]).collect();
    let mut refit: Vec<usize> = argsort_descending(&inlier_weights).into_iter().map(|k| inliers[k]).collect();
    if refit.len() > MAX_REFIT_INLIERS {
        let keep = MAX_REFIT_INLIERS.max((refit.len() as f64 * 0.95) as usize);
        refit.truncate(keep);
        let perm = sampler.randperm_prefix(keep, MAX_REFIT_INLIERS)?;
        ensure!(perm.iter().all(|&p| p < keep), "subsample index out of range");
        refit = perm.iter().map(|&p| refit[p]).collect();
    }
    let mut homography = cells.fit(refit.iter().copied());
    if homography.determinant() < 0.0 {
        homography = -homography;
    }
    let (q, l) = ql_decomposition(&homography);
    let l = l / l[(2, 2)];
    ensure!(
        q.iter().chain(l.iter()).all(|v| v.is_finite()),
        "ray pose: degenerate homography (non-finite QL factors)"
    );

    let weight_sum: f64 = cells.weight.iter().sum();
    let mut t = Vector3::zeros();
    for (i, wt) in cells.weight.iter().enumerate() {
        let o = &ray[i * 6 + 3..i * 6 + 6];
        t += Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64) * *wt;
    }
    ensure!(weight_sum > 0.0, "ray pose: all confidences are zero after the z test");
    Ok(RayPose {
        c2w_rotation: q,
        translation: t / weight_sum,
        focal: [1.0 / l[(0, 0)], 1.0 / l[(1, 1)]],
        principal_point: [l[(2, 0)] + 1.0, l[(2, 1)] + 1.0],
    })
}

/// Solves all views and converts them as the net does: (w2c 3x4, pixel K) per view, with
/// `image_height` × `image_width` the network input size.
#[allow(clippy::too_many_arguments)]
pub fn ray_pose_cameras(
    ray: &[f32],
    conf: &[f32],
    views: usize,
    h: usize,
    w: usize,
    image_height: usize,
    image_width: usize,
    sampler: &mut dyn RansacSampler,
) -> Result<Vec<(Matrix3x4<f64>, Matrix3<f64>)>> {
    Ok(solve_ray_poses(ray, conf, views, h, w, sampler)?
        .iter()
        .map(|p| (p.w2c(), p.intrinsics(image_height, image_width)))
        .collect())
}

/// Per-cell source/destination points and weights after the z test.
struct Cells {
    src: Vec<[f64; 2]>,
    dst: Vec<[f64; 2]>,
    weight: Vec<f64>,
}

impl Cells {
    fn new(ray: &[f32], conf: &[f32], h: usize, w: usize) -> Result<Self> {
        let n = h * w;
        let (mut src, mut dst, mut weight) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..h {
            for j in 0..w {
                let c = i * w + j;
                let d = &ray[c * 6..c * 6 + 3];
                let (dx, dy, dz) = (d[0] as f64, d[1] as f64, d[2] as f64);
                let cf = conf[c] as f64;
                if !(dx.is_finite() && dy.is_finite() && dz.is_finite() && cf.is_finite()) {
                    bail!("ray pose: non-finite ray or confidence at cell ({i}, {j})");
                }
                ensure!(cf >= 0.0, "ray pose: negative confidence {cf} at cell ({i}, {j})");
                src.push([-1.0 + (2 * j + 1) as f64 / w as f64, -1.0 + (2 * i + 1) as f64 / h as f64]);
                if dz.abs() > Z_THRESHOLD {
                    dst.push([dx / dz, dy / dz]);
                    weight.push(cf);
                } else {
                    dst.push([dx, dy]);
                    weight.push(0.0);
                }
            }
        }
        Ok(Cells { src, dst, weight })
    }

    /// Weighted DLT: null vector of A (rows scaled by √w), via the normal matrix AᵀA in f64.
    fn fit(&self, idx: impl Iterator<Item = usize>) -> Matrix3<f64> {
        let mut ata = SMatrix::<f64, 9, 9>::zeros();
        for i in idx {
            let ([x, y], [u, v], wt) = (self.src[i], self.dst[i], self.weight[i]);
            let r1 = [-x, -y, -1.0, 0.0, 0.0, 0.0, x * u, y * u, u];
            let r2 = [0.0, 0.0, 0.0, -x, -y, -1.0, x * v, y * v, v];
            for a in 0..9 {
                for b in a..9 {
                    ata[(a, b)] += wt * (r1[a] * r1[b] + r2[a] * r2[b]);
                }
            }
        }
        for a in 0..9 {
            for b in 0..a {
                ata[(a, b)] = ata[(b, a)];
            }
        }
        let Some(eig) = SymmetricEigen::try_new(ata, f64::EPSILON, 10_000) else {
            return Matrix3::from_element(f64::NAN);
        };
        let mut k = 0;
        for c in 1..9 {
            if eig.eigenvalues[c] < eig.eigenvalues[k] {
                k = c;
            }
        }
        let hv = eig.eigenvectors.column(k);
        Matrix3::from_row_slice(hv.as_slice()) / hv[8]
    }

    fn reproj_error(&self, hm: &Matrix3<f64>, i: usize) -> f64 {
        let ([x, y], [u, v]) = (self.src[i], self.dst[i]);
        let p = hm * Vector3::new(x, y, 1.0);
        ((p.x / p.z - u).powi(2) + (p.y / p.z - v).powi(2)).sqrt()
    }

    fn is_inlier(&self, hm: &Matrix3<f64>, i: usize) -> bool {
        self.reproj_error(hm, i) < REPROJ_THRESHOLD
    }

    fn score(&self, hm: &Matrix3<f64>) -> f64 {
        (0..self.src.len()).filter(|&i| self.is_inlier(hm, i)).map(|i| self.weight[i]).sum()
    }
}

/// torch.sign: −1, 0 or +1.
fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// QL decomposition A = Q·L through a QR of A·P (P = anti-diagonal permutation), with the
/// signs fixed so that diag(L) >= 0 — the reference's `ql_decomposition`.
pub fn ql_decomposition(a: &Matrix3<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    let p = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
    let qr = (a * p).qr();
    let mut q = qr.q() * p;
    let mut l = p * qr.r() * p;
    let d = [l[(0, 0)], l[(1, 1)], l[(2, 2)]];
    for (c, &dc) in d.iter().enumerate() {
        let s = sign(dc);
        q.column_mut(c).scale_mut(s);
        l.row_mut(c).scale_mut(s);
    }
    (q, l)
}
