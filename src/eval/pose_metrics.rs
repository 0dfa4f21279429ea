//! Camera-pose metrics for predicted vs. true cameras (w2c 4x4, OpenCV axes), the two AUC protocols of
//! shared/design/RENDERING_AND_FORMATS.md §8 plus pair accuracies and ATE.
//!
//! Every relative-pose metric compares relative poses, so a prediction may live in any similarity frame of the
//! truth (rotation, translation and scale of the world): the rotation errors are unchanged and the translation
//! errors are angles between directions. ATE aligns the camera centres with a Sim(3) first.
//!
//! - **All pairs** (DA3 bench `compute_pose`, VGGT, AnySplat): both sets aligned to their first camera
//!   (T_i ← T_i·T_0⁻¹), every pair i < j (in `torch.combinations` order), the relative pose T_j·T_i⁻¹
//!   ([`PairConvention::Da3`], the current DA3 `se3_to_relative_pose_error`; [`PairConvention::VggtCo3d`] is the
//!   inv(T_i)·T_j of vggt's `evaluation/test_co3d.py`). Rotation error from pytorch3d-style quaternions,
//!   `arccos(1 − 2·max(1 − (q·q')², 1e-15))`; translation error `acos(sqrt(1 − max(1 − (t̂·t̂')², 1e-15)))` with
//!   t̂ = t / (‖t‖ + 1e-15), folded by `min(e, |180 − e|)` (non-finite → 1e6). AUC@τ by `calculate_auc_np`
//!   ([`histogram_auc`]) on max(rot, trans). DA3 averages the per-scene AUCs over scenes; VGGT pools the pairs
//!   of a category: pool [`PairError`]s and call [`histogram_auc`] for that.
//! - **First view** (YoNoSplat `pose_evaluator` "Method 1", NoPoSplat `compute_pose_error`): pairs (0, i); c2w
//!   poses relative to view 0 (w2c_0·inv(w2c_i)); rotation error `acos(clamp((tr(R_predᵀ R_gt) − 1)/2))`,
//!   translation error the angle between the relative translations (the camera centres in view 0's frame)
//!   folded by `min(e, 180 − e)`; per-view error max(t, R). YoNoSplat's dataset AUC is [`trapezoid_auc`]
//!   (`pose_auc`) at 5/10/20 over the **per-scene mean** errors; for one scene [`first_view_auc`] reports the mean
//!   and the trapezoid AUC over that scene's per-view errors. Where a relative translation has length zero (a
//!   camera at view 0's centre) the direction is undefined (NaN in the reference); it is taken as 90°.
//! - **Accuracies** over the all-pair errors: RRA@τ / RTA@τ = fraction of pairs with rotation / translation
//!   error < τ (PoseDiffusion / VGGT), RPA@τ = fraction with max(rot, trans) ≤ τ (E-RayZer's relative pose
//!   accuracy, reported at 5/15/30).
//! - **ATE**: evo's Umeyama Sim(3) ([`crate::geometry::umeyama::umeyama_alignment`]) of the predicted camera
//!   centres onto the true ones, then the RMSE of the aligned centres, in the truth's units. Undefined (None) for
//!   fewer than three cameras or collinear centres (rank < 2, where evo fails too).
//!
//! Products, traces, norms and dot products are written out in a fixed order (scripts/make_metric_fixtures.py
//! uses the same), which keeps even the ill-conditioned arccos near zero error reproducible bit for bit.

use anyhow::{ensure, Result};
use nalgebra::{Matrix4, Vector3};
use serde::Serialize;

use crate::geometry::rotation::mat_to_quat;
use crate::geometry::umeyama::{umeyama_alignment, Sim3};

/// Thresholds (degrees) of the all-pairs histogram AUC reported by [`pose_metrics`].
pub const ALL_PAIRS_THRESHOLDS: [u32; 5] = [3, 5, 10, 20, 30];
/// Thresholds (degrees) of YoNoSplat's trapezoid AUC.
pub const FIRST_VIEW_THRESHOLDS: [f64; 3] = [5.0, 10.0, 20.0];
/// Thresholds of the reported RRA / RTA / RPA.
pub const ACCURACY_THRESHOLDS: [f64; 3] = [5.0, 15.0, 30.0];

type M4 = [[f64; 4]; 4];

/// The top 3x4 block with the bottom row (0, 0, 0, 1).
fn m4(m: &Matrix4<f64>) -> M4 {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate().take(3) {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out[3][3] = 1.0;
    out
}

fn mul4(a: &M4, b: &M4) -> M4 {
    let mut out = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            let mut s = 0.0;
            for k in 0..4 {
                s += a[r][k] * b[k][c];
            }
            out[r][c] = s;
        }
    }
    out
}

/// `closed_form_inverse_se3`: [Rᵀ | −(Rᵀt)] over (0, 0, 0, 1).
fn inv_se3(m: &M4) -> M4 {
    let mut out = [[0.0; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            out[r][c] = m[c][r];
        }
        let mut s = 0.0;
        for k in 0..3 {
            s += m[k][r] * m[k][3];
        }
        out[r][3] = -s;
    }
    out[3][3] = 1.0;
    out
}

fn translation(m: &M4) -> [f64; 3] {
    [m[0][3], m[1][3], m[2][3]]
}

fn dot3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let mut s = 0.0;
    for k in 0..3 {
        s += a[k] * b[k];
    }
    s
}

fn norm3(a: &[f64; 3]) -> f64 {
    dot3(a, a).sqrt()
}

fn rotation_block(m: &M4) -> nalgebra::Matrix3<f64> {
    nalgebra::Matrix3::from_fn(|r, c| m[r][c])
}

/// DA3 / VGGT `rotation_angle` (degrees) of two rotation matrices.
fn rotation_angle_deg(r_gt: &M4, r_pred: &M4) -> f64 {
    let qp = mat_to_quat(&rotation_block(r_pred));
    let qg = mat_to_quat(&rotation_block(r_gt));
    let mut d = 0.0;
    for k in 0..4 {
        d += qp[k] * qg[k];
    }
    let loss = (1.0 - d * d).max(1e-15);
    (1.0 - 2.0 * loss).acos() * 180.0 / std::f64::consts::PI
}

/// DA3 / VGGT `translation_angle` (degrees, with `ambiguity=True`).
fn translation_angle_deg(t_gt: &[f64; 3], t: &[f64; 3]) -> f64 {
    const EPS: f64 = 1e-15;
    let (nt, ng) = (norm3(t), norm3(t_gt));
    let a = t.map(|v| v / (nt + EPS));
    let b = t_gt.map(|v| v / (ng + EPS));
    let d = dot3(&a, &b);
    let loss = (1.0 - d * d).max(EPS);
    let mut err = (1.0 - loss).sqrt().acos();
    if !err.is_finite() {
        err = 1e6;
    }
    let deg = err * 180.0 / std::f64::consts::PI;
    deg.min((180.0 - deg).abs())
}

/// The errors of one camera pair, in degrees.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PairError {
    pub i: usize,
    pub j: usize,
    pub rot_deg: f64,
    pub trans_deg: f64,
}

impl PairError {
    /// max(rotation, translation): the per-pair error both protocols integrate.
    pub fn max_deg(&self) -> f64 {
        self.rot_deg.max(self.trans_deg)
    }
}

/// Which relative pose the all-pairs protocol compares (both are frame-invariant after the first-camera
/// alignment; their values differ).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PairConvention {
    /// T_j·T_i⁻¹ (camera i → camera j): DA3 bench `se3_to_relative_pose_error`.
    #[default]
    Da3,
    /// T_i⁻¹·T_j: vggt `evaluation/test_co3d.py`.
    VggtCo3d,
}

fn check_sets(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>]) -> Result<()> {
    ensure!(pred.len() == gt.len(), "pose metrics: {} predicted vs {} true cameras", pred.len(), gt.len());
    ensure!(gt.len() >= 2, "pose metrics need at least 2 cameras, got {}", gt.len());
    for (k, m) in pred.iter().chain(gt).enumerate() {
        ensure!(
            m.iter().all(|v| v.is_finite()),
            "pose metrics: non-finite values in {} camera {}",
            if k < pred.len() { "predicted" } else { "true" },
            k % pred.len()
        );
    }
    Ok(())
}

/// All-pairs errors with the DA3 convention ([`PairConvention::Da3`]).
pub fn all_pairs_errors(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>]) -> Result<Vec<PairError>> {
    all_pairs_errors_with(pred, gt, PairConvention::Da3)
}

/// Errors of every pair i < j (`torch.combinations` order) after aligning both sets to their first camera.
pub fn all_pairs_errors_with(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], conv: PairConvention) -> Result<Vec<PairError>> {
    check_sets(pred, gt)?;
    let align = |poses: &[Matrix4<f64>]| -> Vec<M4> {
        let first_inv = inv_se3(&m4(&poses[0]));
        poses.iter().map(|p| mul4(&m4(p), &first_inv)).collect()
    };
    let (p, g) = (align(pred), align(gt));
    let n = p.len();
    let mut out = Vec::with_capacity(n * (n - 1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            let (rg, rp) = match conv {
                PairConvention::Da3 => (mul4(&g[j], &inv_se3(&g[i])), mul4(&p[j], &inv_se3(&p[i]))),
                PairConvention::VggtCo3d => (mul4(&inv_se3(&g[i]), &g[j]), mul4(&inv_se3(&p[i]), &p[j])),
            };
            out.push(PairError {
                i,
                j,
                rot_deg: rotation_angle_deg(&rg, &rp),
                trans_deg: translation_angle_deg(&translation(&rg), &translation(&rp)),
            });
        }
    }
    Ok(out)
}

/// `calculate_auc_np`: 1° bins `np.histogram(errors, bins=np.arange(τ + 1))` (the last bin closed, errors above
/// τ dropped), normalised by the number of **all** errors, cumulated and averaged over the τ bins.
/// 0 for an empty list.
pub fn histogram_auc(max_errors: &[f64], max_threshold: u32) -> f64 {
    if max_errors.is_empty() || max_threshold == 0 {
        return 0.0;
    }
    let t = max_threshold as usize;
    let mut hist = vec![0usize; t];
    for &e in max_errors {
        if e >= 0.0 && e <= t as f64 {
            hist[(e.floor() as usize).min(t - 1)] += 1;
        }
    }
    let n = max_errors.len() as f64;
    let mut cum = Vec::with_capacity(t);
    let mut acc = 0.0;
    for h in hist {
        acc += h as f64 / n;
        cum.push(acc);
    }
    crate::eval::image_metrics::numpy_pairwise_sum(&cum) / t as f64
}

/// All-pairs histogram AUC at each threshold (DA3 convention).
pub fn all_pairs_auc(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], thresholds: &[u32]) -> Result<Vec<f64>> {
    let errs: Vec<f64> = all_pairs_errors(pred, gt)?.iter().map(PairError::max_deg).collect();
    Ok(thresholds.iter().map(|&t| histogram_auc(&errs, t)).collect())
}

/// First-view errors: one [`PairError`] (0, i) per view i ≥ 1, YoNoSplat / NoPoSplat formulas.
pub fn first_view_errors(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>]) -> Result<Vec<PairError>> {
    check_sets(pred, gt)?;
    let rel = |poses: &[Matrix4<f64>]| -> Vec<M4> {
        let w2c0 = m4(&poses[0]);
        poses.iter().map(|p| mul4(&w2c0, &inv_se3(&m4(p)))).collect()
    };
    let (p, g) = (rel(pred), rel(gt));
    let rad2deg = 180.0 / std::f64::consts::PI;
    Ok((1..p.len())
        .map(|i| {
            let (t, tg) = (translation(&p[i]), translation(&g[i]));
            let n = norm3(&t) * norm3(&tg);
            let trans_deg = if n == 0.0 {
                90.0
            } else {
                let e = (dot3(&t, &tg) / n).clamp(-1.0, 1.0).acos() * rad2deg;
                e.min(180.0 - e)
            };
            let mut tr = 0.0;
            for a in 0..3 {
                let mut s = 0.0;
                for k in 0..3 {
                    s += p[i][k][a] * g[i][k][a];
                }
                tr += s;
            }
            let rot_deg = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().abs() * rad2deg;
            PairError { i: 0, j: i, rot_deg, trans_deg }
        })
        .collect())
}

/// NoPoSplat / YoNoSplat `pose_auc`: recall-vs-error curve from (0, 0) through the sorted errors, integrated with
/// the trapezoid rule up to each threshold and divided by it. 0 for an empty list.
pub fn trapezoid_auc(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    if errors.is_empty() {
        return vec![0.0; thresholds.len()];
    }
    let mut e: Vec<f64> = errors.to_vec();
    e.sort_by(|a, b| a.total_cmp(b));
    let n = e.len();
    let mut errs = Vec::with_capacity(n + 1);
    let mut recall = Vec::with_capacity(n + 1);
    errs.push(0.0);
    recall.push(0.0);
    for (k, v) in e.into_iter().enumerate() {
        errs.push(v);
        recall.push((k + 1) as f64 / n as f64);
    }
    thresholds
        .iter()
        .map(|&t| {
            // np.searchsorted(errors, t, side='left')
            let last = errs.partition_point(|&v| v < t);
            let mut r: Vec<f64> = recall[..last].to_vec();
            r.push(recall[last.max(1) - 1]);
            let mut x: Vec<f64> = errs[..last].to_vec();
            x.push(t);
            // np.trapz(r, x): (diff(x) * (r[1:] + r[:-1]) / 2).sum()
            let terms: Vec<f64> = (0..r.len() - 1).map(|k| (x[k + 1] - x[k]) * (r[k + 1] + r[k]) / 2.0).collect();
            crate::eval::image_metrics::numpy_pairwise_sum(&terms) / t
        })
        .collect()
}

/// One scene under the first-view protocol.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FirstViewSummary {
    /// mean over views of max(rot, trans): the number YoNoSplat collects per scene
    pub mean_error_deg: f64,
    pub mean_rot_deg: f64,
    pub mean_trans_deg: f64,
    /// [`trapezoid_auc`] of this scene's per-view errors, one per threshold
    pub auc: Vec<f64>,
    pub errors: Vec<PairError>,
}

pub fn first_view_auc(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], thresholds: &[f64]) -> Result<FirstViewSummary> {
    let errors = first_view_errors(pred, gt)?;
    let n = errors.len() as f64;
    let max: Vec<f64> = errors.iter().map(PairError::max_deg).collect();
    Ok(FirstViewSummary {
        mean_error_deg: max.iter().sum::<f64>() / n,
        mean_rot_deg: errors.iter().map(|e| e.rot_deg).sum::<f64>() / n,
        mean_trans_deg: errors.iter().map(|e| e.trans_deg).sum::<f64>() / n,
        auc: trapezoid_auc(&max, thresholds),
        errors,
    })
}

/// Fraction of `values` strictly below `tau` (RRA / RTA).
pub fn fraction_below(values: &[f64], tau: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.iter().filter(|&&v| v < tau).count() as f64 / values.len() as f64
}

/// Fraction of `values` at most `tau` (E-RayZer's RPA).
pub fn fraction_at_most(values: &[f64], tau: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.iter().filter(|&&v| v <= tau).count() as f64 / values.len() as f64
}

/// Camera centre −Rᵀt of a w2c pose.
pub fn camera_centre(w2c: &Matrix4<f64>) -> Vector3<f64> {
    let r = w2c.fixed_view::<3, 3>(0, 0);
    let t = w2c.fixed_view::<3, 1>(0, 3);
    -(r.transpose() * t)
}

/// ATE after a Sim(3) alignment of the camera centres.
#[derive(Clone, Debug, PartialEq)]
pub struct Ate {
    /// RMSE of ‖s·R·c_pred + t − c_gt‖ over the cameras, in the truth's units
    pub rmse: f64,
    /// the alignment (predicted centres → true centres)
    pub sim3: Sim3,
}

/// [`Ate`]; an error when the alignment is degenerate (fewer than 3 cameras, collinear centres).
pub fn ate(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>]) -> Result<Ate> {
    check_sets(pred, gt)?;
    let x: Vec<Vector3<f64>> = pred.iter().map(camera_centre).collect();
    let y: Vec<Vector3<f64>> = gt.iter().map(camera_centre).collect();
    let sim3 = umeyama_alignment(&x, &y)?;
    let sq: f64 = x
        .iter()
        .zip(&y)
        .map(|(p, g)| (sim3.rotation * p * sim3.scale + sim3.translation - g).norm_squared())
        .sum();
    Ok(Ate { rmse: (sq / x.len() as f64).sqrt(), sim3 })
}

/// Everything [`pose_metrics`] reports for one scene.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseMetrics {
    pub cameras: usize,
    pub pairs: Vec<PairError>,
    /// (threshold, histogram AUC) over all pairs
    pub all_pairs_auc: Vec<(u32, f64)>,
    pub first_view: FirstViewSummary,
    pub first_view_thresholds: Vec<f64>,
    /// (τ, RRA@τ, RTA@τ, RPA@τ)
    pub accuracy: Vec<(f64, f64, f64, f64)>,
    /// None when the Sim(3) alignment is degenerate (the reason in `ate_note`)
    pub ate: Option<Ate>,
    pub ate_note: Option<String>,
}

/// All metrics of one scene with the default thresholds.
pub fn pose_metrics(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>]) -> Result<PoseMetrics> {
    let pairs = all_pairs_errors(pred, gt)?;
    let max: Vec<f64> = pairs.iter().map(PairError::max_deg).collect();
    let rot: Vec<f64> = pairs.iter().map(|p| p.rot_deg).collect();
    let trans: Vec<f64> = pairs.iter().map(|p| p.trans_deg).collect();
    let (ate, ate_note) = match ate(pred, gt) {
        Ok(a) => (Some(a), None),
        Err(e) => (None, Some(format!("{e:#}"))),
    };
    Ok(PoseMetrics {
        cameras: gt.len(),
        all_pairs_auc: ALL_PAIRS_THRESHOLDS.iter().map(|&t| (t, histogram_auc(&max, t))).collect(),
        first_view: first_view_auc(pred, gt, &FIRST_VIEW_THRESHOLDS)?,
        first_view_thresholds: FIRST_VIEW_THRESHOLDS.to_vec(),
        accuracy: ACCURACY_THRESHOLDS
            .iter()
            .map(|&t| (t, fraction_below(&rot, t), fraction_below(&trans, t), fraction_at_most(&max, t)))
            .collect(),
        ate,
        ate_note,
        pairs,
    })
}

fn key(prefix: &str, t: f64) -> String {
    if t.fract() == 0.0 {
        format!("{prefix}@{}", t as i64)
    } else {
        format!("{prefix}@{t}")
    }
}

impl PoseMetrics {
    /// `{"cameras", "all_pairs": {"pairs", "auc@3", ...}, "first_view": {"views", "mean_error_deg",
    /// "mean_rot_deg", "mean_trans_deg", "auc@5", ...}, "rra@5", "rta@5", "rpa@5", ... (also @15, @30),
    /// "ate", "ate_scale"}`; `ate` / `ate_scale` are null when undefined.
    pub fn to_json(&self) -> serde_json::Map<String, serde_json::Value> {
        use serde_json::{json, Map, Value};
        let mut all = Map::new();
        all.insert("pairs".into(), json!(self.pairs.len()));
        for &(t, v) in &self.all_pairs_auc {
            all.insert(key("auc", t as f64), json!(v));
        }
        let mut fv = Map::new();
        fv.insert("views".into(), json!(self.first_view.errors.len()));
        fv.insert("mean_error_deg".into(), json!(self.first_view.mean_error_deg));
        fv.insert("mean_rot_deg".into(), json!(self.first_view.mean_rot_deg));
        fv.insert("mean_trans_deg".into(), json!(self.first_view.mean_trans_deg));
        for (t, v) in self.first_view_thresholds.iter().zip(&self.first_view.auc) {
            fv.insert(key("auc", *t), json!(v));
        }
        let mut out = Map::new();
        out.insert("cameras".into(), json!(self.cameras));
        out.insert("all_pairs".into(), Value::Object(all));
        out.insert("first_view".into(), Value::Object(fv));
        for &(t, rra, rta, rpa) in &self.accuracy {
            out.insert(key("rra", t), json!(rra));
            out.insert(key("rta", t), json!(rta));
            out.insert(key("rpa", t), json!(rpa));
        }
        out.insert("ate".into(), self.ate.as_ref().map_or(Value::Null, |a| json!(a.rmse)));
        out.insert("ate_scale".into(), self.ate.as_ref().map_or(Value::Null, |a| json!(a.sim3.scale)));
        out
    }
}
