//! Extrinsics normalisation (API input side) and depth → world points (export side).

use super::rotation::{affine_inverse, to_homogeneous};
use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

/// `DepthAnything3._normalize_extrinsics` for one batch of w2c matrices.
///
/// E'_i = E_i · affine_inverse(E_0) (view 0 becomes the identity); then every translation
/// column is divided by max(median_i ‖C_i‖, 0.1), C_i being the camera centres of E'.
/// `torch.median` is the *lower* median for an even count, and so is this one.
pub fn normalize_extrinsics(w2c: &[Matrix4<f64>]) -> Result<Vec<Matrix4<f64>>> {
    ensure!(!w2c.is_empty(), "normalize_extrinsics: no extrinsics given");
    let to_first = affine_inverse(&w2c[0]);
    let mut out: Vec<Matrix4<f64>> = w2c.iter().map(|e| e * to_first).collect();
    let mut dists: Vec<f64> = out
        .iter()
        .map(|e| affine_inverse(e).fixed_view::<3, 1>(0, 3).norm())
        .collect();
    ensure!(
        dists.iter().all(|d| d.is_finite()),
        "normalize_extrinsics: non-finite camera centre"
    );
    dists.sort_by(|a, b| a.total_cmp(b));
    let median = dists[(dists.len() - 1) / 2].max(0.1);
    for e in &mut out {
        for r in 0..3 {
            e[(r, 3)] /= median;
        }
    }
    Ok(out)
}

/// World points of one depth map, as `utils/export/glb.py` computes them.
///
/// Integer pixel coordinates (u = column, v = row, no +0.5), z-depth:
/// X_world = inv(w2c) · [K⁻¹·(u, v, 1)·depth; 1], with full matrix inverses in f64 and the
/// result rounded to f32 like the reference. `depth` is row-major [height·width]; the output
/// follows the same order. Every pixel is converted; filtering (finite, > 0, confidence) is
/// the caller's choice.
pub fn depth_to_world_points(
    depth: &[f32],
    w2c: &Matrix3x4<f64>,
    k: &Matrix3<f64>,
    height: usize,
    width: usize,
) -> Result<Vec<[f32; 3]>> {
    if depth.len() != height * width {
        bail!(
            "depth_to_world_points: depth has {} values, expected {height}x{width}",
            depth.len()
        );
    }
    let k_inv = k
        .try_inverse()
        .context("depth_to_world_points: intrinsics are not invertible")?;
    let c2w = to_homogeneous(w2c)
        .try_inverse()
        .context("depth_to_world_points: extrinsics are not invertible")?;
    let mut out = Vec::with_capacity(depth.len());
    for v in 0..height {
        for u in 0..width {
            let d = depth[v * width + u] as f64;
            let cam = k_inv * Vector3::new(u as f64, v as f64, 1.0) * d;
            let world = c2w * Vector4::new(cam.x, cam.y, cam.z, 1.0);
            out.push([world.x as f32, world.y as f32, world.z as f32]);
        }
    }
    Ok(out)
}
