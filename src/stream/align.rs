//! Neighbour-chunk alignment for long sequences (DA3-Streaming / VGGT-Long, `loop_utils/sim3utils.py`).
//!
//! A long sequence is reconstructed in overlapping chunks; each chunk is one network pass with its own world
//! frame and scale. Two neighbouring chunks both predict point maps of their shared overlap frames, so the pixels
//! of those frames give point pairs, and the similarity that carries one chunk's points onto the other's links
//! the two frames. The recipe is VGGT-Long's:
//! 1. keep a pixel when its confidence in both chunks is above 0.1 × the lower of the two median confidences,
//!    and weight it by √(c_a·c_b) ([`confident_pairs`], [`overlap_pairs`]);
//! 2. fit a weighted Umeyama similarity ([`weighted_umeyama`]);
//! 3. refine it with 5 IRLS iterations under Huber weights on the residual norms ([`robust_align`]).
//!
//! The [`Sim3`] group the stitching and the pose graph (`super::pose_graph`) work in is `geometry::sim3`'s.

use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Matrix3, Vector3, SVD};

pub use crate::geometry::sim3::{Sim3, Vector7};
use crate::geometry::sim3::{reflection_fix, svd_factors};
#[cfg(test)]
use crate::geometry::sim3::{so3_exp, so3_log};


/// Whether the fit may change the scale.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AlignMode {
    /// rotation, translation and scale: for models whose chunks each have their own scale
    Sim3,
    /// rotation and translation, scale held at 1: for metric models
    Se3,
}

/// The median of the finite values (numpy's: the mean of the two middle ones for an even count); `None` when
/// there is no finite value.
fn finite_median(values: impl Iterator<Item = f64>) -> Option<f64> {
    let mut v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    let (mid, odd) = (v.len() / 2, v.len() % 2 == 1);
    let (lower, upper, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    let upper = *upper;
    if odd {
        return Some(upper);
    }
    let lower_max = lower.iter().copied().max_by(f64::total_cmp).unwrap_or(upper);
    Some(0.5 * (lower_max + upper))
}

/// The pixels both chunks are confident about, and their weights (VGGT-Long's rule, `factor` = 0.1 there).
///
/// A pixel counts when its confidence in both maps is above `factor × min(median(conf_a), median(conf_b))` and
/// positive; its weight is √(c_a·c_b). Medians are over the finite values of each map, and a non-finite
/// confidence never counts. Maps without any finite value give no pixel. Errors when the maps differ in length
/// or `factor` is not a finite non-negative number.
pub fn confident_pairs(conf_a: &[f32], conf_b: &[f32], factor: f64) -> Result<(Vec<usize>, Vec<f64>)> {
    ensure!(
        conf_a.len() == conf_b.len(),
        "confident_pairs: the confidence maps differ in size ({} vs {})",
        conf_a.len(),
        conf_b.len()
    );
    ensure!(factor.is_finite() && factor >= 0.0, "confident_pairs: factor {factor} is not finite and >= 0");
    let medians = (finite_median(conf_a.iter().map(|&c| c as f64)), finite_median(conf_b.iter().map(|&c| c as f64)));
    let (Some(median_a), Some(median_b)) = medians else {
        return Ok((Vec::new(), Vec::new()));
    };
    let threshold = (factor * median_a.min(median_b)).max(0.0);
    let mut pixels = Vec::new();
    let mut weights = Vec::new();
    for (i, (&a, &b)) in conf_a.iter().zip(conf_b).enumerate() {
        let (a, b) = (a as f64, b as f64);
        // NaN fails both comparisons; +inf would give an infinite weight
        if a.is_finite() && b.is_finite() && a > threshold && b > threshold {
            pixels.push(i);
            weights.push((a * b).sqrt());
        }
    }
    Ok((pixels, weights))
}

/// Matched points of the overlap frames, ready for [`robust_align`].
#[derive(Clone, Debug, Default)]
pub struct OverlapPairs {
    /// the pixel index (into the flattened overlap maps) of each pair
    pub pixels: Vec<usize>,
    pub points_a: Vec<Vector3<f64>>,
    pub points_b: Vec<Vector3<f64>>,
    pub weights: Vec<f64>,
}

/// [`confident_pairs`] on the two chunks' flattened overlap point maps, dropping the pixels whose point is not
/// finite in either map. To align chunk b onto chunk a (the edge a ← b of the pose graph), pass
/// `points_b` as `src` and `points_a` as `dst`.
pub fn overlap_pairs(
    points_a: &[[f32; 3]],
    points_b: &[[f32; 3]],
    conf_a: &[f32],
    conf_b: &[f32],
    factor: f64,
) -> Result<OverlapPairs> {
    ensure!(
        points_a.len() == conf_a.len() && points_b.len() == conf_b.len(),
        "overlap_pairs: {} / {} points but {} / {} confidences",
        points_a.len(),
        points_b.len(),
        conf_a.len(),
        conf_b.len()
    );
    let (pixels, weights) = confident_pairs(conf_a, conf_b, factor)?;
    let to_f64 = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let mut out = OverlapPairs::default();
    for (i, w) in pixels.into_iter().zip(weights) {
        let (a, b) = (to_f64(&points_a[i]), to_f64(&points_b[i]));
        if a.iter().chain(b.iter()).all(|v| v.is_finite()) {
            out.pixels.push(i);
            out.points_a.push(a);
            out.points_b.push(b);
            out.weights.push(w);
        }
    }
    Ok(out)
}

/// Lengths equal, at least 3 points, all finite, weights ≥ 0 with at least 3 positive.
fn check_inputs(src: &[Vector3<f64>], dst: &[Vector3<f64>], w: &[f64]) -> Result<()> {
    ensure!(
        src.len() == dst.len() && src.len() == w.len(),
        "alignment: {} source points, {} destination points and {} weights",
        src.len(),
        dst.len(),
        w.len()
    );
    ensure!(src.len() >= 3, "alignment needs at least 3 point pairs, got {}", src.len());
    if let Some(i) = (0..src.len()).find(|&i| !src[i].iter().chain(dst[i].iter()).all(|v| v.is_finite())) {
        bail!("alignment: point pair {i} is not finite");
    }
    if let Some(i) = w.iter().position(|&x| !(x.is_finite() && x >= 0.0)) {
        bail!("alignment: weight {i} is {} (weights must be finite and >= 0)", w[i]);
    }
    let positive = w.iter().filter(|&&x| x > 0.0).count();
    ensure!(positive > 0, "alignment: the total weight is zero");
    ensure!(positive >= 3, "alignment needs at least 3 pairs of positive weight, got {positive}");
    Ok(())
}

/// Weighted first and second moments of a point-pair set.
struct Moments {
    mean_src: Vector3<f64>,
    mean_dst: Vector3<f64>,
    /// Σ w (d − μ_d)(s − μ_s)ᵀ / Σ w
    cross: Matrix3<f64>,
    /// Σ w (s − μ_s)(s − μ_s)ᵀ / Σ w
    scatter_src: Matrix3<f64>,
}

fn moments(src: &[Vector3<f64>], dst: &[Vector3<f64>], w: &[f64]) -> Moments {
    let total: f64 = w.iter().sum();
    let weighted_mean = |pts: &[Vector3<f64>]| pts.iter().zip(w).map(|(p, &wi)| wi * p).sum::<Vector3<f64>>() / total;
    let (mean_src, mean_dst) = (weighted_mean(src), weighted_mean(dst));
    let mut cross = Matrix3::zeros();
    let mut scatter_src = Matrix3::zeros();
    for ((s, d), &wi) in src.iter().zip(dst).zip(w) {
        let (ds, dd) = (s - mean_src, d - mean_dst);
        cross += wi * dd * ds.transpose();
        scatter_src += wi * ds * ds.transpose();
    }
    Moments { mean_src, mean_dst, cross: cross / total, scatter_src: scatter_src / total }
}

/// Rejects a source set whose points coincide or lie on a line: the rotation about that line is then undefined.
/// "Zero" is relative: variance below 1e-24 × |mean|² (the points agree to ~12 digits), and a line when the
/// second principal variance is below 1e-10 of the first (a spread ratio under 1e-5).
fn check_spread(m: &Moments) -> Result<()> {
    let variance = m.scatter_src.trace();
    ensure!(
        variance > 1e-24 * m.mean_src.norm_squared() && variance > 0.0,
        "alignment: the source points all coincide (zero variance)"
    );
    let eig = SVD::try_new(m.scatter_src, false, false, f64::EPSILON, 0)
        .context("alignment: SVD of the source scatter did not converge")?
        .singular_values;
    ensure!(
        eig[1] > 1e-10 * eig[0],
        "alignment: the source points are collinear (rotation about the line is undefined)"
    );
    Ok(())
}

/// The similarity minimising Σ wᵢ‖dstᵢ − (s·R·srcᵢ + t)‖² (Umeyama 1991, with weights): R from the SVD of the
/// weighted cross-covariance with the mirror correction, s = tr(D·S)/σ²_src (1 in [`AlignMode::Se3`]), and
/// t = μ_dst − s·R·μ_src. Errors on fewer than 3 pairs (of positive weight), zero total weight, non-finite input,
/// and degenerate sets: coincident or collinear source points, or destination points too degenerate to fix a
/// rotation.
pub fn weighted_umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], w: &[f64], mode: AlignMode) -> Result<Sim3> {
    check_inputs(src, dst, w)?;
    let m = moments(src, dst, w);
    check_spread(&m)?;
    let svd = SVD::try_new(m.cross, true, true, f64::EPSILON, 0)
        .context("alignment: SVD of the cross-covariance did not converge")?;
    let d = svd.singular_values;
    ensure!(
        d[0] > 0.0 && d[1] > 1e-10 * d[0],
        "alignment: the destination points are degenerate (coincident or collinear), the rotation is undefined"
    );
    let (u, v_t) = svd_factors(svd)?;
    let fix = reflection_fix(&u, &v_t);
    let rotation = u * fix * v_t;
    let scale = match mode {
        AlignMode::Sim3 => (d[0] + d[1] + fix[(2, 2)] * d[2]) / m.scatter_src.trace(),
        AlignMode::Se3 => 1.0,
    };
    ensure!(scale.is_finite() && scale > 0.0, "alignment: the fitted scale {scale} is not positive");
    let translation = m.mean_dst - scale * (rotation * m.mean_src);
    Ok(Sim3 { rotation, translation, scale })
}

/// IRLS settings of [`robust_align`]; the default is VGGT-Long's (5 iterations, δ = 0.1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IrlsOptions {
    /// reweighting rounds after the first Umeyama fit
    pub iterations: usize,
    /// Huber δ, RELATIVE to the destination cloud's spread (see [`robust_align`])
    pub huber_delta: f64,
}

impl Default for IrlsOptions {
    fn default() -> Self {
        IrlsOptions { iterations: 5, huber_delta: 0.1 }
    }
}

/// The result of [`robust_align`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Alignment {
    /// dst ≈ transform.apply(src)
    pub transform: Sim3,
    /// confidence-weighted RMS residual over the inliers (over all points when there is none)
    pub rms_residual: f64,
    /// median residual over all points of positive weight
    pub median_residual: f64,
    /// points of positive weight whose residual is within δ (Huber's quadratic zone)
    pub inliers: usize,
    /// points of positive weight
    pub points: usize,
    /// the absolute Huber δ used: `huber_delta` × the destination spread
    pub delta: f64,
}

/// The destination cloud's spread: the median distance of its points (of positive weight) to their
/// coordinate-wise median. Both medians ignore up to half of the points, so gross outliers do not inflate it.
fn robust_spread(dst: &[Vector3<f64>], w: &[f64]) -> Result<f64> {
    let kept: Vec<&Vector3<f64>> = dst.iter().zip(w).filter(|(_, &wi)| wi > 0.0).map(|(p, _)| p).collect();
    let axis_median = |k: usize| finite_median(kept.iter().map(|p| p[k]));
    let (Some(x), Some(y), Some(z)) = (axis_median(0), axis_median(1), axis_median(2)) else {
        bail!("alignment: no destination point of positive weight");
    };
    let centre = Vector3::new(x, y, z);
    let spread = finite_median(kept.iter().map(|p| (*p - centre).norm())).unwrap_or(0.0);
    ensure!(spread > 0.0, "alignment: more than half of the destination points coincide (zero spread)");
    Ok(spread)
}

/// Huber's IRLS weight for a residual norm r: 1 inside δ, δ/r outside.
fn huber_weight(r: f64, delta: f64) -> f64 {
    if r <= delta {
        1.0
    } else {
        delta / r
    }
}

fn residuals(t: &Sim3, src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Vec<f64> {
    src.iter().zip(dst).map(|(s, d)| (d - t.apply(s)).norm()).collect()
}

/// [`weighted_umeyama`], then `opts.iterations` rounds of iteratively reweighted least squares: each pair's weight
/// becomes its confidence weight × the Huber weight of its current residual norm, and the fit is redone.
///
/// δ is relative: `opts.huber_delta` × the destination cloud's robust spread ([`robust_spread`]). VGGT-Long uses an
/// absolute 0.1, which suits its unit-ish scenes but not chunks whose scale is arbitrary (a metric model's
/// KITTI chunk spans tens of metres, where 0.1 would treat every pixel as an outlier, and a normalised chunk can
/// be smaller than δ, where nothing would be). Relative to the spread, the same δ means the same thing whatever
/// the chunk's unit, and 0.1 × spread is about VGGT-Long's δ on a unit-sized scene.
pub fn robust_align(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    w: &[f64],
    mode: AlignMode,
    opts: &IrlsOptions,
) -> Result<Alignment> {
    ensure!(
        opts.huber_delta.is_finite() && opts.huber_delta > 0.0,
        "robust_align: huber_delta {} is not a positive finite number",
        opts.huber_delta
    );
    let mut transform = weighted_umeyama(src, dst, w, mode)?;
    let delta = opts.huber_delta * robust_spread(dst, w)?;
    let mut irls = w.to_vec();
    for _ in 0..opts.iterations {
        for ((wi, &w0), r) in irls.iter_mut().zip(w).zip(residuals(&transform, src, dst)) {
            *wi = w0 * huber_weight(r, delta);
        }
        transform = weighted_umeyama(src, dst, &irls, mode)?;
    }
    Ok(summarise(transform, src, dst, w, delta))
}

fn summarise(transform: Sim3, src: &[Vector3<f64>], dst: &[Vector3<f64>], w: &[f64], delta: f64) -> Alignment {
    let res: Vec<(f64, f64)> =
        residuals(&transform, src, dst).into_iter().zip(w.iter().copied()).filter(|&(_, wi)| wi > 0.0).collect();
    let weighted_rms = |pairs: &mut dyn Iterator<Item = &(f64, f64)>| {
        let (num, den) = pairs.fold((0.0, 0.0), |(n, d), &(r, wi)| (n + wi * r * r, d + wi));
        (num / den).sqrt()
    };
    let inliers = res.iter().filter(|(r, _)| *r <= delta).count();
    let rms_residual = if inliers > 0 {
        weighted_rms(&mut res.iter().filter(|(r, _)| *r <= delta))
    } else {
        weighted_rms(&mut res.iter())
    };
    Alignment {
        transform,
        rms_residual,
        median_residual: finite_median(res.iter().map(|(r, _)| *r)).unwrap_or(0.0),
        inliers,
        points: res.len(),
        delta,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;

    use crate::stream::test_rng::TestRng;

    fn known() -> Sim3 {
        Sim3 { rotation: so3_exp(&Vector3::new(0.3, -1.1, 0.7)), translation: Vector3::new(2.0, -0.5, 4.0), scale: 2.7 }
    }

    fn cloud(rng: &mut TestRng, n: usize) -> Vec<Vector3<f64>> {
        (0..n).map(|_| rng.box3(1.0) + Vector3::new(0.2, 0.1, 3.0)).collect()
    }

    /// ‖log(a⁻¹ ∘ b)‖∞: rotation (rad), translation and log-scale difference at once.
    fn distance(a: &Sim3, b: &Sim3) -> f64 {
        a.inverse().compose(b).log().amax()
    }

    #[test]
    fn sim3_group_laws_and_chart() {
        let a = known();
        let b = Sim3::exp(&Vector7::from_column_slice(&[-0.2, 0.4, 2.5, 1.0, 0.0, -3.0, -0.4]));
        let p = Vector3::new(0.3, -2.0, 1.5);
        assert!((a.compose(&b).apply(&p) - a.apply(&b.apply(&p))).amax() < 1e-12);
        assert!((a.inverse().apply(&a.apply(&p)) - p).amax() < 1e-12);
        assert!((a.compose(&b).to_matrix4() - a.to_matrix4() * b.to_matrix4()).amax() < 1e-12);
        assert!(distance(&Sim3::exp(&a.log()), &a) < 1e-12);
        let xi = b.log();
        assert!((Sim3::exp(&xi).log() - xi).amax() < 1e-12);
        assert!(Sim3::identity().log().amax() == 0.0);
        // near a half turn and near zero the chart stays exact
        for angle in [std::f64::consts::PI - 1e-9, 1e-9, 1e-13, 0.0] {
            let w = Vector3::new(1.0, 2.0, -2.0) / 3.0 * angle;
            assert!((so3_log(&so3_exp(&w)) - w).amax() < 1e-12, "angle {angle}");
        }
        let back = Sim3::from_matrix4(&a.to_matrix4()).unwrap();
        assert!(distance(&back, &a) < 1e-12);
        a.check().unwrap();
    }

    #[test]
    fn from_matrix4_rejects_shear_and_mirror() {
        let mut shear = known().to_matrix4();
        shear[(0, 1)] += 0.1;
        assert!(format!("{}", Sim3::from_matrix4(&shear).unwrap_err()).contains("not a scaled rotation"));
        let mirror = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, 1.0, -1.0, 1.0));
        assert!(format!("{}", Sim3::from_matrix4(&mirror).unwrap_err()).contains("mirror"));
        let mut bad_row = Matrix4::identity();
        bad_row[(3, 0)] = 1.0;
        assert!(Sim3::from_matrix4(&bad_row).is_err());
    }

    #[test]
    fn apply_to_c2w_moves_the_camera_rigidly() {
        let t = known();
        let cam = Sim3 {
            rotation: so3_exp(&Vector3::new(0.1, 0.2, -0.3)),
            translation: Vector3::new(1.0, 2.0, 3.0),
            scale: 1.0,
        };
        let out = t.apply_to_c2w(&cam.to_matrix4());
        let r_out: Matrix3<f64> = out.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r_out - t.rotation * cam.rotation).amax() < 1e-12);
        assert!((out.fixed_view::<3, 1>(0, 3) - t.apply(&cam.translation)).amax() < 1e-12);
        assert!((r_out.determinant() - 1.0).abs() < 1e-12);
        // a point seen by the camera lands where the transform puts it: R·R_c·x_cam scaled through s
        let x_cam = Vector3::new(0.5, -0.2, 2.0);
        let world_before = cam.apply(&x_cam);
        let world_after = r_out * (t.scale * x_cam) + out.fixed_view::<3, 1>(0, 3);
        assert!((world_after - t.apply(&world_before)).amax() < 1e-12);
    }

    #[test]
    fn umeyama_recovers_a_known_sim3_exactly() {
        let mut rng = TestRng::new(1);
        let src = cloud(&mut rng, 200);
        let truth = known();
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let w: Vec<f64> = (0..src.len()).map(|_| 0.1 + rng.uniform()).collect();
        let fit = weighted_umeyama(&src, &dst, &w, AlignMode::Sim3).unwrap();
        assert!(distance(&fit, &truth) < 1e-9, "{}", distance(&fit, &truth));
        assert!((fit.scale - truth.scale).abs() < 1e-9);
        let robust = robust_align(&src, &dst, &w, AlignMode::Sim3, &IrlsOptions::default()).unwrap();
        assert!(distance(&robust.transform, &truth) < 1e-9);
        assert_eq!((robust.inliers, robust.points), (200, 200));
        assert!(robust.rms_residual < 1e-9 && robust.median_residual < 1e-9);
    }

    #[test]
    fn se3_mode_keeps_scale_one() {
        let mut rng = TestRng::new(2);
        let src = cloud(&mut rng, 100);
        let rigid = Sim3 { scale: 1.0, ..known() };
        let w = vec![1.0; src.len()];
        let dst: Vec<_> = src.iter().map(|p| rigid.apply(p)).collect();
        let fit = weighted_umeyama(&src, &dst, &w, AlignMode::Se3).unwrap();
        assert!(distance(&fit, &rigid) < 1e-9);
        // scaled data: SE3 still reports scale 1 and the same rotation as the Sim3 fit
        let scaled: Vec<_> = src.iter().map(|p| known().apply(p)).collect();
        let se3 = weighted_umeyama(&src, &scaled, &w, AlignMode::Se3).unwrap();
        assert_eq!(se3.scale, 1.0);
        assert!((se3.rotation - known().rotation).amax() < 1e-9);
        let robust = robust_align(&src, &scaled, &w, AlignMode::Se3, &IrlsOptions::default()).unwrap();
        assert_eq!(robust.transform.scale, 1.0);
    }

    /// RMS over `src` of ‖a(x) − b(x)‖: how far two fits put the same points apart.
    fn displacement(a: &Sim3, b: &Sim3, src: &[Vector3<f64>]) -> f64 {
        (src.iter().map(|x| (a.apply(x) - b.apply(x)).norm_squared()).sum::<f64>() / src.len() as f64).sqrt()
    }

    /// 30 % of the destination points replaced by points anywhere in a box ~3× the scene, the rest with noise σ
    /// at δ/3.5 (Huber's δ is meant to sit a few σ out). Huber's influence is bounded but not zero, so the fit
    /// keeps a bias (the outliers pull the scale down a little); it stays within the noise, while plain Umeyama
    /// is off by the scene's size.
    #[test]
    fn irls_survives_thirty_percent_gross_outliers() {
        let mut rng = TestRng::new(3);
        let truth = known();
        let src = cloud(&mut rng, 2000);
        let sigma = 0.05; // per axis; the residual norm is about σ·√3
        let mut dst: Vec<_> = src.iter().map(|p| truth.apply(p) + rng.vec3(sigma)).collect();
        let centre = truth.apply(&Vector3::new(0.2, 0.1, 3.0));
        for p in dst.iter_mut().take(600) {
            *p = centre + rng.box3(8.0);
        }
        let w = vec![1.0; src.len()];
        let plain = weighted_umeyama(&src, &dst, &w, AlignMode::Sim3).unwrap();
        let robust = robust_align(&src, &dst, &w, AlignMode::Sim3, &IrlsOptions::default()).unwrap();
        let noise = sigma * 3f64.sqrt();
        let d_plain = displacement(&plain, &truth, &src);
        let d_robust = displacement(&robust.transform, &truth, &src);
        eprintln!(
            "displacement: plain {d_plain:.4}, robust {d_robust:.4}, noise {noise:.4}, delta {:.4}",
            robust.delta
        );
        assert!(d_robust < 0.5 * noise, "robust fit off by {d_robust}, noise {noise}");
        assert!(d_plain > 5.0 * noise && d_plain > 15.0 * d_robust, "plain Umeyama should fail: {d_plain}");
        assert!((robust.transform.scale / truth.scale - 1.0).abs() < 0.02);
        assert!(so3_log(&(truth.rotation.transpose() * robust.transform.rotation)).norm() < 0.005);
        assert!(robust.inliers >= 1390 && robust.inliers <= 1420, "inliers {}", robust.inliers);
        assert!(robust.rms_residual < 1.2 * noise, "rms {}", robust.rms_residual);
        assert!(robust.median_residual < 1.5 * noise, "median {}", robust.median_residual);
    }

    #[test]
    fn mirrored_points_give_a_proper_rotation() {
        let mut rng = TestRng::new(4);
        let mirror = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        // a planar cloud (z = 0) mirrored in the x-z plane is a half turn about x: fitted exactly, det +1
        let planar: Vec<_> = (0..50).map(|_| Vector3::new(rng.normal(), rng.normal(), 0.0)).collect();
        let flip_y = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
        let dst: Vec<_> = planar.iter().map(|p| 1.5 * (flip_y * p)).collect();
        let w = vec![1.0; planar.len()];
        let fit = weighted_umeyama(&planar, &dst, &w, AlignMode::Sim3).unwrap();
        assert!((fit.rotation.determinant() - 1.0).abs() < 1e-12);
        assert!(planar.iter().zip(&dst).all(|(s, d)| (fit.apply(s) - d).norm() < 1e-9));
        // a solid cloud mirrored cannot be fitted, but the answer is still a rotation, not the mirror
        let solid = cloud(&mut rng, 100);
        let dst: Vec<_> = solid.iter().map(|p| mirror * p).collect();
        let fit = weighted_umeyama(&solid, &dst, &vec![1.0; 100], AlignMode::Sim3).unwrap();
        fit.check().unwrap();
        assert!((fit.rotation - mirror).amax() > 0.5);
    }

    fn err(src: &[Vector3<f64>], dst: &[Vector3<f64>], w: &[f64]) -> String {
        format!("{:#}", weighted_umeyama(src, dst, w, AlignMode::Sim3).unwrap_err())
    }

    #[test]
    fn degenerate_inputs_give_clear_errors() {
        let p = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        let tri = vec![p(0.0, 0.0, 0.0), p(1.0, 0.0, 0.0), p(0.0, 1.0, 0.0)];
        assert!(err(&tri[..2], &tri[..2], &[1.0, 1.0]).contains("at least 3"));
        assert!(err(&tri, &tri, &[0.0, 0.0, 0.0]).contains("total weight is zero"));
        assert!(err(&tri, &tri, &[1.0, 1.0, 0.0]).contains("at least 3 pairs of positive weight"));
        assert!(err(&tri, &tri, &[1.0, -1.0, 1.0]).contains("weight 1"));
        assert!(err(&tri, &tri[..2], &[1.0, 1.0, 1.0]).contains("3 source points, 2 destination"));
        let line: Vec<_> = (0..10).map(|i| p(i as f64, 2.0 * i as f64, 1.0)).collect();
        assert!(err(&line, &line, &[1.0; 10]).contains("collinear"));
        let same = vec![p(1.0, 2.0, 3.0); 5];
        assert!(err(&same, &same, &[1.0; 5]).contains("zero variance"));
        assert!(err(&tri, &[p(5.0, 5.0, 5.0); 3], &[1.0; 3]).contains("destination points are degenerate"));
        let mut nan = tri.clone();
        nan[2].z = f64::NAN;
        assert!(err(&tri, &nan, &[1.0; 3]).contains("pair 2 is not finite"));
        let opts = IrlsOptions { huber_delta: 0.0, ..Default::default() };
        assert!(robust_align(&tri, &tri, &[1.0; 3], AlignMode::Sim3, &opts).is_err());
    }

    #[test]
    fn confident_pairs_follows_the_vggt_long_rule() {
        // medians over the finite values: a = 4 (0.2 1 2 4 5 8 10), b = 2 (0.3 1 2 2 4 5 9);
        // threshold = 0.5 × min(4, 2) = 1
        let a = [0.2, 1.0, 2.0, 4.0, 8.0, 10.0, f32::NAN, 5.0];
        let b = [9.0, 5.0, 2.0, 2.0, 1.0, 0.3, 4.0, f32::INFINITY];
        let (idx, w) = confident_pairs(&a, &b, 0.5).unwrap();
        // pixel 0: a 0.2 ≤ 1; 1: b 5 but a 1.0 not > 1; 4: b 1.0 not > 1; 5: b 0.3; 6: NaN; 7: inf
        assert_eq!(idx, vec![2, 3]);
        assert!((w[0] - 2.0).abs() < 1e-12 && (w[1] - 8f64.sqrt()).abs() < 1e-12);
        assert!(confident_pairs(&a, &b[..3], 0.1).is_err());
        assert!(confident_pairs(&a, &b, f64::NAN).is_err());
        assert_eq!(confident_pairs(&[f32::NAN], &[1.0], 0.1).unwrap().0, Vec::<usize>::new());
        // overlap_pairs drops non-finite points
        let pts = [[0.0f32, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, f32::NAN, 1.0], [0.0, 1.0, 1.0]];
        let pairs = overlap_pairs(&pts, &pts, &[1.0; 4], &[1.0; 4], 0.1).unwrap();
        assert_eq!(pairs.pixels, vec![0, 1, 3]);
    }

    #[test]
    fn finite_median_matches_numpy() {
        assert_eq!(finite_median([3.0, 1.0, 2.0].into_iter()), Some(2.0));
        assert_eq!(finite_median([4.0, 1.0, 3.0, 2.0].into_iter()), Some(2.5));
        assert_eq!(finite_median([f64::NAN, 7.0].into_iter()), Some(7.0));
        assert_eq!(finite_median(std::iter::empty()), None);
    }
}
