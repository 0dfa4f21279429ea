//! Quaternions and rigid transforms, in the reference's conventions.
//!
//! Quaternions are stored **(x, y, z, w)**, scalar last, exactly as
//! `model/utils/transform.py` (`quat_to_mat`, `mat_to_quat`) reads and writes them.

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};

/// Rotation matrix of a (not necessarily unit) quaternion (x, y, z, w).
///
/// Normalisation is implicit: `two_s = 2 / |q|²`, as in the reference, so any non-zero
/// scaling of `q` gives the same matrix. A zero quaternion gives non-finite entries
/// (the reference divides by zero too).
pub fn quat_to_mat(q: [f64; 4]) -> Matrix3<f64> {
    let [i, j, k, r] = q;
    let two_s = 2.0 / (i * i + j * j + k * k + r * r);
    Matrix3::new(
        1.0 - two_s * (j * j + k * k),
        two_s * (i * j - k * r),
        two_s * (i * k + j * r),
        two_s * (i * j + k * r),
        1.0 - two_s * (i * i + k * k),
        two_s * (j * k - i * r),
        two_s * (i * k - j * r),
        two_s * (j * k + i * r),
        1.0 - two_s * (i * i + j * j),
    )
}

/// Quaternion (x, y, z, w) of a rotation matrix, standardised to w >= 0.
///
/// pytorch3d's method: of the four candidates (one per |r|,|i|,|j|,|k| estimate) the
/// best-conditioned one (largest estimate, first on ties) is picked; denominators are
/// floored at 0.1. Deterministic for any input, including non-orthonormal matrices.
pub fn mat_to_quat(m: &Matrix3<f64>) -> [f64; 4] {
    let (m00, m01, m02) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (m10, m11, m12) = (m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let (m20, m21, m22) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    let sqrt_pos = |x: f64| if x > 0.0 { x.sqrt() } else { 0.0 };
    let q_abs = [
        sqrt_pos(1.0 + m00 + m11 + m22),
        sqrt_pos(1.0 + m00 - m11 - m22),
        sqrt_pos(1.0 - m00 + m11 - m22),
        sqrt_pos(1.0 - m00 - m11 + m22),
    ];
    // Rows: the quaternion (r, i, j, k) multiplied by r, i, j and k respectively.
    let by_rijk = [
        [q_abs[0] * q_abs[0], m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, q_abs[1] * q_abs[1], m10 + m01, m02 + m20],
        [m02 - m20, m10 + m01, q_abs[2] * q_abs[2], m12 + m21],
        [m10 - m01, m20 + m02, m21 + m12, q_abs[3] * q_abs[3]],
    ];
    // torch.argmax: first maximal entry.
    let mut best = 0;
    for c in 1..4 {
        if q_abs[c] > q_abs[best] {
            best = c;
        }
    }
    let denom = 2.0 * q_abs[best].max(0.1);
    let rijk = by_rijk[best].map(|v| v / denom);
    let xyzw = [rijk[1], rijk[2], rijk[3], rijk[0]];
    if xyzw[3] < 0.0 {
        xyzw.map(|v| -v)
    } else {
        xyzw
    }
}

/// COLMAP's `qvec` (w, x, y, z; scalar first, w >= 0) of a rotation matrix.
pub fn colmap_qvec(r: &Matrix3<f64>) -> [f64; 4] {
    let [x, y, z, w] = mat_to_quat(r);
    [w, x, y, z]
}

/// diag(1, -1, -1, 1): flips a camera's y and z axes, OpenCV (x right, y down, z forward) <-> OpenGL/nerfstudio
/// (x right, y up, z back). Its own inverse; right-multiply a camera-to-world matrix by it to switch conventions.
pub fn cv_gl_flip() -> Matrix4<f64> {
    Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0))
}

/// World-space Gaussian rotation as `GaussianAdapter` produces it (spec d.3 step 6).
///
/// `raw` are the four raw quaternion channels of the GS head. They are normalised by
/// `|raw| + 1e-8`, reordered (p3, p0, p1, p2) and then read by `quat_to_mat` as (x, y, z, w)
/// — so the camera rotation is the quaternion w = p2, x = p3, y = p0, z = p1. The result
/// `mat_to_quat(R_c2w · R_cam)` is in **(x, y, z, w)** order with w >= 0, even though the
/// reference calls it "wxyz". Reproduced as is: the released weights were trained through it.
pub fn gs_world_quaternion(raw: [f64; 4], c2w_rotation: &Matrix3<f64>) -> [f64; 4] {
    let norm = raw.iter().map(|v| v * v).sum::<f64>().sqrt() + 1e-8;
    let p = raw.map(|v| v / norm);
    let cam = quat_to_mat([p[3], p[0], p[1], p[2]]);
    mat_to_quat(&(c2w_rotation * cam))
}

/// `affine_inverse` of the reference: [Rᵀ | −Rᵀt] with the bottom row copied.
/// Exact for rigid transforms only (it does not invert a general 4x4).
pub fn affine_inverse(a: &Matrix4<f64>) -> Matrix4<f64> {
    let r = a.fixed_view::<3, 3>(0, 0).transpose();
    let t = a.fixed_view::<3, 1>(0, 3).into_owned();
    let mut out = *a;
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(r * t)));
    out
}

/// [R | t] padded with the row (0, 0, 0, 1).
pub fn to_homogeneous(e: &Matrix3x4<f64>) -> Matrix4<f64> {
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 4>(0, 0).copy_from(e);
    out
}

/// The top 3x4 block of a 4x4 transform.
pub fn top_3x4(e: &Matrix4<f64>) -> Matrix3x4<f64> {
    e.fixed_view::<3, 4>(0, 0).into_owned()
}

/// Builds [R | t] (3x4).
pub fn compose(r: &Matrix3<f64>, t: &Vector3<f64>) -> Matrix3x4<f64> {
    let mut out = Matrix3x4::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    out
}

/// Nearest rotation (det +1) to `m`, as `sh_helpers.project_to_so3_strict` computes it:
/// U·diag(1, 1, ±1)·Vᵀ from an SVD, then scaled by det^(−1/3).
/// A non-finite input gives a NaN matrix (nalgebra's SVD would panic on it).
pub fn project_to_so3(m: &Matrix3<f64>) -> Matrix3<f64> {
    if !m.iter().all(|v| v.is_finite()) {
        return Matrix3::from_element(f64::NAN);
    }
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.expect("requested U"), svd.v_t.expect("requested Vt"));
    let mut u_fixed = u;
    if u.determinant() * v_t.transpose().determinant() < 0.0 {
        u_fixed.column_mut(2).neg_mut();
    }
    let r = u_fixed * v_t;
    r * r.determinant().powf(-1.0 / 3.0)
}
