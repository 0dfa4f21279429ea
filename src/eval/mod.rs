//! Evaluation metrics: image quality of rendered views and accuracy of predicted cameras.
//!
//! - [`image_metrics`]: PSNR, SSIM (scikit-image's settings of the pixelSplat-family evaluations) and LPIPS
//!   (VGG / AlexNet via [`crate::lpips`]), f64 on RGB images in [0,1].
//! - [`pose_metrics`]: the DA3/VGGT all-pairs histogram AUC, the YoNoSplat/NoPoSplat first-view trapezoid AUC,
//!   RRA/RTA/RPA and ATE after a Sim(3) alignment, on w2c 4x4 cameras.
//! - [`metrics_cmd`]: the `nodrift3r metrics` command (folders of images and/or two cameras.json files).
pub mod benchmark;
pub mod drift_plot;
pub mod image_metrics;
pub mod metrics_cmd;
pub mod pose_metrics;
pub mod refine;
pub mod results;

pub use image_metrics::{psnr, ssim, ImageEvaluator, ImageMetrics, LpipsMetric, RgbImageF64};
pub use pose_metrics::{
    all_pairs_auc, all_pairs_errors, ate, first_view_auc, first_view_errors, histogram_auc, pose_metrics,
    trapezoid_auc, PairError, PoseMetrics,
};
