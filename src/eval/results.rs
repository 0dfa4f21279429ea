//! What `nodrift3r eval` measures and how it averages it: one scene at one view count ([`SceneResult`]), a
//! model's results by view count ([`ModelResult`]) and the means over scenes of one (model, view count)
//! ([`Summary`], [`summarise`]). `benchmark` fills them, `drift_plot` draws them; both stand above this module.

use std::collections::BTreeMap;

use super::image_metrics::{mean_metrics, ImageMetrics};
use super::pose_metrics::{trapezoid_auc, PoseMetrics};
use nalgebra::Matrix4;

/// Depth accuracy after per-view median scaling (the prediction is up to scale): AbsRel and δ < 1.25 over pixels
/// with true depth > 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthMetrics {
    pub abs_rel: f64,
    pub delta_1_25: f64,
}

/// One scene at one view count.
#[derive(Clone, Debug)]
pub struct SceneResult {
    pub scene: String,
    pub context: Vec<usize>,
    pub targets: Vec<usize>,
    pub pose: PoseMetrics,
    pub images: Vec<(String, ImageMetrics)>,
    /// the w2c each target was rendered from (in the predicted frame, after refinement on that route), in
    /// `targets` order; empty when nothing was rendered
    pub target_cameras: Vec<Matrix4<f64>>,
    pub depth: Option<DepthMetrics>,
    pub seconds: f64,
}

/// A model's results: view count -> scenes.
#[derive(Clone, Debug)]
pub struct ModelResult {
    pub model: String,
    pub label: String,
    pub by_views: BTreeMap<usize, Vec<SceneResult>>,
}

/// The figures of one (model, view count): means over scenes.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub psnr: Option<f64>,
    pub ssim: Option<f64>,
    pub lpips: Option<f64>,
    pub first_view_auc: [f64; 3],
    pub first_view_error: f64,
    pub all_pairs_auc: Vec<(u32, f64)>,
    pub rra5: f64,
    pub rta5: f64,
    pub ate: Option<f64>,
    pub abs_rel: Option<f64>,
    pub delta: Option<f64>,
    pub scenes: usize,
}

pub fn summarise(rows: &[SceneResult]) -> Summary {
    let n = rows.len().max(1) as f64;
    let mean = |f: &dyn Fn(&SceneResult) -> f64| rows.iter().map(f).sum::<f64>() / n;
    let mean_opt = |f: &dyn Fn(&SceneResult) -> Option<f64>| {
        let v: Vec<f64> = rows.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let img = |r: &SceneResult| mean_metrics(&r.images.iter().map(|(_, m)| m.clone()).collect::<Vec<_>>());
    let thresholds: Vec<u32> = rows.first().map(|r| r.pose.all_pairs_auc.iter().map(|x| x.0).collect()).unwrap_or_default();
    Summary {
        psnr: mean_opt(&|r| img(r).map(|m| m.psnr)),
        ssim: mean_opt(&|r| img(r).and_then(|m| m.ssim)),
        lpips: mean_opt(&|r| img(r).and_then(|m| m.lpips_vgg)),
        // YoNoSplat's dataset figure: the trapezoid AUC over the scenes' mean errors (one scene: over its views)
        first_view_auc: {
            let a = if rows.len() == 1 {
                rows[0].pose.first_view.auc.clone()
            } else {
                trapezoid_auc(&rows.iter().map(|r| r.pose.first_view.mean_error_deg).collect::<Vec<_>>(), &[5.0, 10.0, 20.0])
            };
            [a[0], a[1], a[2]]
        },
        first_view_error: mean(&|r| r.pose.first_view.mean_error_deg),
        all_pairs_auc: thresholds.iter().enumerate().map(|(k, &t)| (t, mean(&|r| r.pose.all_pairs_auc[k].1))).collect(),
        rra5: mean(&|r| accuracy_at(&r.pose, 5.0).0),
        rta5: mean(&|r| accuracy_at(&r.pose, 5.0).1),
        ate: mean_opt(&|r| r.pose.ate.as_ref().map(|a| a.rmse)),
        abs_rel: mean_opt(&|r| r.depth.map(|d| d.abs_rel)),
        delta: mean_opt(&|r| r.depth.map(|d| d.delta_1_25)),
        scenes: rows.len(),
    }
}

/// (RRA, RTA) at `tau` degrees.
fn accuracy_at(p: &PoseMetrics, tau: f64) -> (f64, f64) {
    p.accuracy.iter().find(|a| a.0 == tau).map(|a| (a.1, a.2)).unwrap_or((f64::NAN, f64::NAN))
}
