//! Similarity transforms p ↦ s·R·p + t: the group that point alignment (evo's Umeyama, `umeyama`), chunk stitching
//! and the chunks' pose graph (`stream`) work in, with a chart on 7-vectors for the pose graph's updates.

use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Matrix3, Matrix4, SVector, Vector3, SVD};

/// A Sim(3) tangent-space vector: `[ω₀, ω₁, ω₂, t₀, t₁, t₂, σ]` (see [`Sim3::log`]).
pub type Vector7 = SVector<f64, 7>;

/// A similarity transform p ↦ scale · rotation · p + translation.
///
/// `rotation` is orthonormal with determinant +1 and `scale` is positive; [`Sim3::check`] says whether a value
/// read from elsewhere is one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3 {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    pub scale: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    pub fn identity() -> Self {
        Sim3 { rotation: Matrix3::identity(), translation: Vector3::zeros(), scale: 1.0 }
    }

    /// s·R·p + t.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// self ∘ other: first `other`, then `self`.
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            rotation: self.rotation * other.rotation,
            translation: self.scale * (self.rotation * other.translation) + self.translation,
            scale: self.scale * other.scale,
        }
    }

    /// The inverse: p ↦ (1/s)·Rᵀ·(p − t).
    pub fn inverse(&self) -> Sim3 {
        let rotation = self.rotation.transpose();
        let inv_scale = 1.0 / self.scale;
        Sim3 { rotation, translation: -inv_scale * (rotation * self.translation), scale: inv_scale }
    }

    /// The homogeneous matrix [s·R | t; 0 0 0 1].
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.scale * self.rotation));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Reads [s·R | t; 0 0 0 1] back: s = ∛det, R = the nearest rotation to the block / s. Fails when the matrix is
    /// not finite, its last row is not (0, 0, 0, 1), or its 3×3 block is no positive multiple of a rotation
    /// (within 1e-6), so that a shear or a mirror in a file is reported rather than silently projected away.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Sim3> {
        ensure!(m.iter().all(|v| v.is_finite()), "Sim3::from_matrix4: non-finite matrix");
        let last = m.fixed_view::<1, 4>(3, 0);
        ensure!(
            (last - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)).amax() <= 1e-9,
            "Sim3::from_matrix4: last row is {last}, not (0, 0, 0, 1)"
        );
        let block: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let det = block.determinant();
        ensure!(det > 0.0, "Sim3::from_matrix4: the 3x3 block has determinant {det} (a mirror or singular)");
        let scale = det.cbrt();
        let rotation = nearest_rotation(&(block / scale))?;
        let off = (block / scale - rotation).amax();
        ensure!(off <= 1e-6, "Sim3::from_matrix4: the 3x3 block is not a scaled rotation (off by {off:e})");
        Ok(Sim3 { rotation, translation: m.fixed_view::<3, 1>(0, 3).into_owned(), scale })
    }

    /// The chart used everywhere in the stream code: `[ω, t, σ]` with ω the rotation vector of R (|ω| ≤ π), t the
    /// plain translation and σ = ln s.
    ///
    /// This is the product chart SO(3) × R³ × R⁺, not the group exponential of Sim(3) (whose translation part is
    /// V(ω, σ)⁻¹·t). It is what the pose graph needs, a smooth local parameterisation with log(identity) = 0,
    /// and it keeps the translation residual readable: it is in the units of the chunk the residual lives in.
    /// `exp(log(T)) == T` for any valid T, and `log(exp(ξ)) == ξ` when |ω| < π.
    pub fn log(&self) -> Vector7 {
        let w = so3_log(&self.rotation);
        let t = self.translation;
        Vector7::from_column_slice(&[w.x, w.y, w.z, t.x, t.y, t.z, self.scale.ln()])
    }

    /// The inverse of [`Sim3::log`]: R = Exp(ω) (Rodrigues), t, s = e^σ.
    pub fn exp(xi: &Vector7) -> Sim3 {
        Sim3 {
            rotation: so3_exp(&xi.fixed_rows::<3>(0).into_owned()),
            translation: xi.fixed_rows::<3>(3).into_owned(),
            scale: xi[6].exp(),
        }
    }

    /// Moves a camera-to-world pose [R_c | c] into the frame this transform maps to: [R·R_c | s·R·c + t]. The
    /// rotation block stays a rotation (the camera is not scaled, only where it stands); this matches
    /// `geometry::umeyama::Sim3::apply_to_c2w`. The last row is kept.
    pub fn apply_to_c2w(&self, c2w: &Matrix4<f64>) -> Matrix4<f64> {
        let mut out = *c2w;
        let r = self.rotation * c2w.fixed_view::<3, 3>(0, 0);
        let c = self.apply(&c2w.fixed_view::<3, 1>(0, 3).into_owned());
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        out.fixed_view_mut::<3, 1>(0, 3).copy_from(&c);
        out
    }

    /// Whether this is a usable similarity: finite, scale > 0, rotation orthonormal with det +1 (within 1e-6).
    pub fn check(&self) -> Result<()> {
        ensure!(
            self.scale.is_finite() && self.scale > 0.0,
            "Sim3: scale {} is not a positive finite number",
            self.scale
        );
        ensure!(
            self.rotation.iter().chain(self.translation.iter()).all(|v| v.is_finite()),
            "Sim3: non-finite rotation or translation"
        );
        let off = (self.rotation.transpose() * self.rotation - Matrix3::identity()).amax();
        ensure!(off <= 1e-6, "Sim3: rotation is not orthonormal (RᵀR − I off by {off:e})");
        let det = self.rotation.determinant();
        ensure!(det > 0.0, "Sim3: rotation has determinant {det} (a mirror)");
        Ok(())
    }
}

/// Rodrigues' formula, with Taylor coefficients near zero so tiny rotations (finite-difference steps) stay exact.
pub(crate) fn so3_exp(w: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = w.norm_squared();
    let (a, b) = if theta2 < 1e-10 {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        let theta = theta2.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    let k = w.cross_matrix();
    Matrix3::identity() + a * k + b * (k * k)
}

/// The rotation vector of R, through the unit quaternion (Shepperd's method in nalgebra), which stays accurate
/// both near the identity and near a half turn, where the trace formula loses its digits.
pub(crate) fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(*r));
    let (w, v) = if q.w < 0.0 { (-q.w, -q.imag()) } else { (q.w, q.imag()) };
    let n = v.norm();
    let factor = if n > 1e-8 { 2.0 * n.atan2(w) / n } else { 2.0 / w };
    v * factor
}

/// The rotation nearest to `m` in the Frobenius norm (U·diag(1, 1, ±1)·Vᵀ of its SVD).
pub(crate) fn nearest_rotation(m: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    let svd = SVD::try_new(*m, true, true, f64::EPSILON, 0).context("SVD did not converge")?;
    let (u, v_t) = svd_factors(svd)?;
    Ok(u * reflection_fix(&u, &v_t) * v_t)
}

pub(crate) fn svd_factors(svd: SVD<f64, nalgebra::U3, nalgebra::U3>) -> Result<(Matrix3<f64>, Matrix3<f64>)> {
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => Ok((u, v_t)),
        _ => bail!("SVD returned no singular vectors"),
    }
}


/// diag(1, 1, det(U)·det(Vᵀ)): flips the axis of the smallest singular value when U·Vᵀ would be a mirror
/// (Umeyama 1991, eq. 39–43). Needs the singular values sorted in descending order (`SVD::try_new` does).
pub(crate) fn reflection_fix(u: &Matrix3<f64>, v_t: &Matrix3<f64>) -> Matrix3<f64> {
    let sign = if u.determinant() * v_t.determinant() < 0.0 { -1.0 } else { 1.0 };
    Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign))
}
