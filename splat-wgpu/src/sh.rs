//! Real spherical harmonics up to degree 3 in the INRIA / gsplat basis order (Sloan's constants).
use crate::real::Real;

const C0: f64 = 0.282_094_791_773_878_14;
const C1: f64 = 0.488_602_511_902_919_9;
const C2A: f64 = 1.092_548_430_592_079_2;
const C2C: f64 = 0.315_391_565_252_520_05;
const C2E: f64 = 0.546_274_215_296_039_6;
const C30: f64 = -0.590_043_589_926_643_5;
const C31: f64 = 2.890_611_442_640_554;
const C32: f64 = -0.457_045_799_464_465_8;
const C33: f64 = 0.373_176_332_590_115_4;
const C35: f64 = 1.445_305_721_320_277;

/// Basis values at the unit direction `d` and their derivatives with respect to `d` (16 entries, the
/// first `(degree+1)^2` of which are meaningful).
pub fn basis<T: Real>(d: [T; 3], degree: u32, with_grad: bool) -> ([T; 16], [[T; 3]; 16]) {
    let c = T::from_f64;
    let [x, y, z] = d;
    let mut b = [T::zero(); 16];
    let mut g = [[T::zero(); 3]; 16];
    b[0] = c(C0);
    if degree >= 1 {
        b[1] = -c(C1) * y;
        b[2] = c(C1) * z;
        b[3] = -c(C1) * x;
        if with_grad {
            g[1] = [T::zero(), -c(C1), T::zero()];
            g[2] = [T::zero(), T::zero(), c(C1)];
            g[3] = [-c(C1), T::zero(), T::zero()];
        }
    }
    let (xx, yy, zz) = (x * x, y * y, z * z);
    if degree >= 2 {
        b[4] = c(C2A) * x * y;
        b[5] = -c(C2A) * y * z;
        b[6] = c(C2C) * (c(2.0) * zz - xx - yy);
        b[7] = -c(C2A) * x * z;
        b[8] = c(C2E) * (xx - yy);
        if with_grad {
            g[4] = [c(C2A) * y, c(C2A) * x, T::zero()];
            g[5] = [T::zero(), -c(C2A) * z, -c(C2A) * y];
            g[6] = [c(-2.0 * C2C) * x, c(-2.0 * C2C) * y, c(4.0 * C2C) * z];
            g[7] = [-c(C2A) * z, T::zero(), -c(C2A) * x];
            g[8] = [c(2.0 * C2E) * x, c(-2.0 * C2E) * y, T::zero()];
        }
    }
    if degree >= 3 {
        b[9] = c(C30) * y * (c(3.0) * xx - yy);
        b[10] = c(C31) * x * y * z;
        b[11] = c(C32) * y * (c(4.0) * zz - xx - yy);
        b[12] = c(C33) * z * (c(2.0) * zz - c(3.0) * xx - c(3.0) * yy);
        b[13] = c(C32) * x * (c(4.0) * zz - xx - yy);
        b[14] = c(C35) * z * (xx - yy);
        b[15] = c(C30) * x * (xx - c(3.0) * yy);
        if with_grad {
            g[9] = [c(6.0 * C30) * x * y, c(3.0 * C30) * (xx - yy), T::zero()];
            g[10] = [c(C31) * y * z, c(C31) * x * z, c(C31) * x * y];
            g[11] = [c(-2.0 * C32) * x * y, c(C32) * (c(4.0) * zz - xx - c(3.0) * yy), c(8.0 * C32) * y * z];
            g[12] = [c(-6.0 * C33) * x * z, c(-6.0 * C33) * y * z, c(C33) * (c(6.0) * zz - c(3.0) * xx - c(3.0) * yy)];
            g[13] = [c(C32) * (c(4.0) * zz - c(3.0) * xx - yy), c(-2.0 * C32) * x * y, c(8.0 * C32) * x * z];
            g[14] = [c(2.0 * C35) * x * z, c(-2.0 * C35) * y * z, c(C35) * (xx - yy)];
            g[15] = [c(3.0 * C30) * (xx - yy), c(-6.0 * C30) * x * y, T::zero()];
        }
    }
    (b, g)
}

/// Normalised view direction and its length; a zero vector gives a zero direction (as torch's normalize).
pub fn normalize<T: Real>(v: [T; 3]) -> ([T; 3], T) {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if !(n > T::from_f64(1e-12)) {
        return ([T::zero(); 3], n);
    }
    ([v[0] / n, v[1] / n, v[2] / n], n)
}

/// Colour (SH + 0.5, before the clamp at 0) for one Gaussian seen along the unnormalised direction `v`.
pub fn eval<T: Real>(coeffs: &[[T; 3]], degree: u32, v: [T; 3]) -> [T; 3] {
    let (d, _) = normalize(v);
    let (b, _) = basis(d, degree, false);
    let mut out = [T::from_f64(0.5); 3];
    for (k, ck) in coeffs.iter().enumerate() {
        for ch in 0..3 {
            out[ch] += b[k] * ck[ch];
        }
    }
    out
}

/// VJP of [`eval`]: adds d/dcoeffs into `g_coeffs` and returns d/dv.
pub fn eval_vjp<T: Real>(coeffs: &[[T; 3]], degree: u32, v: [T; 3], g_color: [T; 3], g_coeffs: &mut [[T; 3]]) -> [T; 3] {
    let (d, n) = normalize(v);
    let (b, db) = basis(d, degree, true);
    let mut g_d = [T::zero(); 3];
    for k in 0..coeffs.len() {
        let mut dot = T::zero();
        for ch in 0..3 {
            g_coeffs[k][ch] += b[k] * g_color[ch];
            dot += coeffs[k][ch] * g_color[ch];
        }
        for a in 0..3 {
            g_d[a] += db[k][a] * dot;
        }
    }
    if !(n > T::from_f64(1e-12)) {
        return [T::zero(); 3];
    }
    // d = v/|v|: dL/dv = (g_d - d (d . g_d)) / |v|.
    let dd = d[0] * g_d[0] + d[1] * g_d[1] + d[2] * g_d[2];
    [(g_d[0] - d[0] * dd) / n, (g_d[1] - d[1] * dd) / n, (g_d[2] - d[2] * dd) / n]
}
