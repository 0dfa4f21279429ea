//! What a reconstruction produces, independent of how it is exported.

use candle_core::Tensor;
use image::RgbImage;
use nalgebra::{Matrix3, Matrix3x4};

pub use crate::model::gs_adapter::Gaussians;

#[derive(Debug, Clone)]
pub struct Prediction {
    /// view names (file stems), in input order
    pub names: Vec<String>,
    /// processed size (multiples of 14)
    pub height: usize,
    pub width: usize,
    /// the processed input images, [H, W] each
    pub images: Vec<RgbImage>,
    /// [N, H, W] depth (z along the optical axis)
    pub depth: Tensor,
    /// [N, H, W] depth confidence (>= 1 for any-view models)
    pub conf: Tensor,
    /// [N, h, w, 6] ray map (direction xyz, origin xyz) at 8/14 of the resolution
    pub ray: Option<Tensor>,
    /// [N, h, w]
    pub ray_conf: Option<Tensor>,
    /// [N, H, W] sky score (DPT models)
    pub sky: Option<Tensor>,
    /// world-to-camera [R | t] per view (OpenCV axes); absent for models without a camera head
    pub extrinsics: Option<Vec<Matrix3x4<f64>>>,
    /// pixel intrinsics of the processed size
    pub intrinsics: Option<Vec<Matrix3<f64>>>,
    /// world-space Gaussians ([1, N, ...] tensors, see `model::gs_adapter`)
    pub gaussians: Option<Gaussians>,
    /// index (input order) of the view whose camera frame is the world frame
    pub reference_view: usize,
    /// metres (nested models) or relative scale
    pub is_metric: bool,
}
