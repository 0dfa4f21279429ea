//! The 9-value camera encoding [t(3), q_xyzw(4), fov_h, fov_w] of `model/utils/transform.py`.

use super::rotation::{affine_inverse, compose, mat_to_quat, quat_to_mat, to_homogeneous, top_3x4};
use nalgebra::{Matrix3, Matrix3x4, Vector3};

/// Decodes a CameraDec output (spec d.1) into **w2c** extrinsics and pixel intrinsics.
///
/// The encoding describes c2w = [quat_to_mat(q) | t]; the net stores its `affine_inverse`.
/// fy = (H/2)/max(tan(fov_h/2), 1e-6), fx = (W/2)/max(tan(fov_w/2), 1e-6), cx = W/2, cy = H/2.
pub fn pose_encoding_to_extri_intri(
    enc: &[f64; 9],
    height: usize,
    width: usize,
) -> (Matrix3x4<f64>, Matrix3<f64>) {
    let r = quat_to_mat([enc[3], enc[4], enc[5], enc[6]]);
    let c2w = compose(&r, &Vector3::new(enc[0], enc[1], enc[2]));
    let w2c = top_3x4(&affine_inverse(&to_homogeneous(&c2w)));
    let (h, w) = (height as f64, width as f64);
    let fy = (h / 2.0) / (enc[7] / 2.0).tan().max(1e-6);
    let fx = (w / 2.0) / (enc[8] / 2.0).tan().max(1e-6);
    let k = Matrix3::new(fx, 0.0, w / 2.0, 0.0, fy, h / 2.0, 0.0, 0.0, 1.0);
    (w2c, k)
}

/// The encoding CameraEnc feeds to its pose branch (spec d.2 step 2), from **w2c** extrinsics.
///
/// c2w = affine_inverse(w2c); [c2w translation, mat_to_quat(c2w rotation),
/// 2·atan((H/2)/fy), 2·atan((W/2)/fx)].
pub fn extri_intri_to_pose_encoding(
    w2c: &Matrix3x4<f64>,
    k: &Matrix3<f64>,
    height: usize,
    width: usize,
) -> [f64; 9] {
    let c2w = affine_inverse(&to_homogeneous(w2c));
    let q = mat_to_quat(&c2w.fixed_view::<3, 3>(0, 0).into_owned());
    let (h, w) = (height as f64, width as f64);
    let fov_h = 2.0 * ((h / 2.0) / k[(1, 1)]).atan();
    let fov_w = 2.0 * ((w / 2.0) / k[(0, 0)]).atan();
    [c2w[(0, 3)], c2w[(1, 3)], c2w[(2, 3)], q[0], q[1], q[2], q[3], fov_h, fov_w]
}
