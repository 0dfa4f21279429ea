//! Real spherical-harmonic rotation for degree <= 2, as `utils/sh_helpers.py: rotate_sh`
//! does it with e3nn (`matrix_to_angles`, `wigner_D`), computed in f64.
//!
//! For a camera-to-world rotation R:
//! 1. R' = P⁻¹·R·P with P = [[0,0,1],[1,0,0],[0,1,0]] (e3nn's Y-up axis order);
//! 2. R' is projected onto SO(3) (SVD, then det^(−1/3));
//! 3. (α, β, γ) = e3nn `matrix_to_angles(R')` (Y-X-Y Euler angles);
//! 4. D^l = expm(α·X_y)·expm(−β·X_x)·expm(γ·X_y) with e3nn's real `so3_generators(l)`
//!    (note the **−β** of the reference), applied as coeffs[l²..(l+1)²] ← D^l·coeffs.

use super::rotation::project_to_so3;
use nalgebra::{Complex, DMatrix, Matrix3, Vector3};

/// e3nn `su2_generators(l)` (x, z, −y), complex (2l+1)².
fn su2_generators(l: usize) -> [DMatrix<Complex<f64>>; 3] {
    let n = 2 * l + 1;
    let j = l as f64;
    let mut raising = DMatrix::<Complex<f64>>::zeros(n, n);
    let mut lowering = DMatrix::<Complex<f64>>::zeros(n, n);
    for k in 0..n - 1 {
        // raising: sub-diagonal (k+1, k), m = −j + k; lowering: super-diagonal (k, k+1), m = −j + 1 + k.
        let m = -j + k as f64;
        raising[(k + 1, k)] = Complex::new(-(j * (j + 1.0) - m * (m + 1.0)).sqrt(), 0.0);
        let m = -j + 1.0 + k as f64;
        lowering[(k, k + 1)] = Complex::new((j * (j + 1.0) - m * (m - 1.0)).sqrt(), 0.0);
    }
    let x = (&raising + &lowering) * Complex::new(0.5, 0.0);
    let z = DMatrix::from_fn(n, n, |r, c| if r == c { Complex::new(0.0, -j + r as f64) } else { Complex::new(0.0, 0.0) });
    let y = (&raising - &lowering) * Complex::new(0.0, -0.5);
    [x, z, y]
}

/// e3nn `change_basis_real_to_complex(l)`.
fn real_to_complex(l: usize) -> DMatrix<Complex<f64>> {
    let n = 2 * l + 1;
    let li = l as i64;
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let mut q = DMatrix::<Complex<f64>>::zeros(n, n);
    for m in -li..0 {
        let (r, a) = ((li + m) as usize, m.unsigned_abs() as usize);
        q[(r, l + a)] = Complex::new(h, 0.0);
        q[(r, l - a)] = Complex::new(0.0, -h);
    }
    q[(l, l)] = Complex::new(1.0, 0.0);
    for m in 1..=li {
        let (r, a) = ((li + m) as usize, m as usize);
        let sgn = if m % 2 == 0 { 1.0 } else { -1.0 };
        q[(r, l + a)] = Complex::new(sgn * h, 0.0);
        q[(r, l - a)] = Complex::new(0.0, sgn * h);
    }
    // (−i)^l
    let phase = match l % 4 {
        0 => Complex::new(1.0, 0.0),
        1 => Complex::new(0.0, -1.0),
        2 => Complex::new(-1.0, 0.0),
        _ => Complex::new(0.0, 1.0),
    };
    q * phase
}

/// e3nn `so3_generators(l)`: real (2l+1)² generators (X_x, X_y, X_z) = Qᴴ·X·Q.
pub fn so3_generators(l: usize) -> [DMatrix<f64>; 3] {
    let q = real_to_complex(l);
    let qh = q.adjoint();
    su2_generators(l).map(|x| (&qh * x * &q).map(|c| c.re))
}

/// e3nn `matrix_to_angles(R)` (Y-X-Y Euler angles α, β, γ with R = Y(α)·X(β)·Y(γ)).
pub fn matrix_to_angles(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let col = r * Vector3::new(0.0, 1.0, 0.0);
    let len = col.norm().max(1e-12);
    let v = (col / len).map(|c| c.clamp(-1.0, 1.0));
    let beta = v.y.acos();
    let alpha = v.x.atan2(v.z);
    let back = (matrix_y(alpha) * matrix_x(beta)).transpose() * r;
    let gamma = back[(0, 2)].atan2(back[(0, 0)]);
    (alpha, beta, gamma)
}

fn matrix_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

fn matrix_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// e3nn `wigner_D(l, α, β, γ)` = expm(α·X_y)·expm(β·X_x)·expm(γ·X_y) (angles taken mod 2π).
pub fn wigner_d(l: usize, alpha: f64, beta: f64, gamma: f64) -> DMatrix<f64> {
    let [xx, xy, _] = so3_generators(l);
    let tau = std::f64::consts::TAU;
    let (a, b, g) = (alpha.rem_euclid(tau), beta.rem_euclid(tau), gamma.rem_euclid(tau));
    (&xy * a).exp() * (&xx * b).exp() * (&xy * g).exp()
}

/// The per-degree SH rotation matrices D⁰ (1x1), D¹ (3x3), D² (5x5) that `rotate_sh` applies
/// for the camera-to-world rotation `c2w_rotation`. A non-finite rotation gives NaN matrices.
pub fn sh_rotation_matrices(c2w_rotation: &Matrix3<f64>) -> [DMatrix<f64>; 3] {
    if !c2w_rotation.iter().all(|v| v.is_finite()) {
        return [0, 1, 2].map(|l| DMatrix::from_element(2 * l + 1, 2 * l + 1, f64::NAN));
    }
    let p = Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    // P is a permutation: P⁻¹ = Pᵀ.
    let permuted = project_to_so3(&(p.transpose() * c2w_rotation * p));
    let (alpha, beta, gamma) = matrix_to_angles(&permuted);
    [0, 1, 2].map(|l| wigner_d(l, alpha, -beta, gamma))
}

/// Rotates one colour's 9 SH coefficients (degree 2, e3nn/reference order) in place.
pub fn rotate_sh9(coeffs: &mut [f64; 9], d: &[DMatrix<f64>; 3]) {
    let src = *coeffs;
    for (l, dl) in d.iter().enumerate() {
        let off = l * l;
        let n = 2 * l + 1;
        for i in 0..n {
            coeffs[off + i] = (0..n).map(|j| dl[(i, j)] * src[off + j]).sum();
        }
    }
}
