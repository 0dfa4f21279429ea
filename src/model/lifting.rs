//! Raymap-guided lifting (paper §3.1): Gaussian centres `p = o + D·d` from the DualDPT ray map and depth.
//!
//! Conventions, those under which DA3's own geometry is exact (DA3_SPEC c.1, e):
//! - the ray map is channels-last `[V, h, w, 6]`: direction `d = R_c2w·K⁻¹[u, v, 1]` (camera-frame z = 1, no
//!   normalisation) then origin `o` = camera centre; sample (i, j) sits at the pixel centre
//!   `(u, v) = ((j + ½)·W/w, (i + ½)·H/h)` of the H×W image (DA3's NDC centres `−1 + (2j+1)/w`);
//! - depth is z-depth, so `o + D·d` is the point at depth D on the ray through the pixel centre (c + ½, r + ½):
//!   the point the rasterizer (pixel centres at +½) projects back onto that pixel.
//!
//! The ray map is predicted at 8/14 of the depth resolution. A pinhole camera's ray field is affine in (u, v), so it
//! is upsampled with half-pixel bilinear weights that extrapolate linearly past the outermost samples instead of
//! clamping: exact for any pinhole ray map, everywhere, and a fixed matrix product (differentiable).
//!
//! Everything here is tensor code: gradients reach the rays, the depth and, through `rays_from_cameras`, the camera.

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor, D};

/// [n_out, n_in] weights of a 1-D half-pixel linear resize with linear extrapolation at both ends.
fn linear_resize_matrix(n_in: usize, n_out: usize, device: &Device) -> Result<Tensor> {
    ensure!(n_in >= 2, "cannot interpolate a ray map of width/height {n_in} (need at least 2 samples)");
    let mut m = vec![0f64; n_out * n_in];
    for o in 0..n_out {
        let src = (o as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5;
        let i0 = (src.floor().max(0.0) as usize).min(n_in - 2);
        let frac = src - i0 as f64; // outside [0, 1] at the borders: linear extrapolation
        m[o * n_in + i0] = 1.0 - frac;
        m[o * n_in + i0 + 1] = frac;
    }
    Ok(Tensor::from_vec(m, (n_out, n_in), device)?)
}

/// Upsamples a channels-last ray map `[V, h, w, C]` to `[V, H, W, C]` (see the module docs).
pub fn upsample_rays(ray: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let (v, h, w, c) = ray.dims4().context("ray map must be [V, h, w, C]")?;
    if (h, w) == (height, width) {
        return Ok(ray.clone());
    }
    let dt = ray.dtype();
    let mh = linear_resize_matrix(h, height, ray.device())?.to_dtype(dt)?; // [H, h]
    let mw = linear_resize_matrix(w, width, ray.device())?.to_dtype(dt)?; // [W, w]
    // rows: [V, h, w·C] -> [V, H, w·C]; columns: [V·H, w, C] -> [V·H, W, C]
    let rows = mh.broadcast_matmul(&ray.reshape((v, h, w * c))?)?;
    let cols = mw.broadcast_matmul(&rows.reshape((v * height, w, c))?)?;
    Ok(cols.reshape((v, height, width, c))?)
}

/// `p = o + D·d` per pixel: `ray` [V, H, W, 6] on the depth grid, `depth` [V, H, W] -> centres [V, H, W, 3].
pub fn lift(ray: &Tensor, depth: &Tensor) -> Result<Tensor> {
    let (v, h, w, c) = ray.dims4().context("ray map must be [V, H, W, 6]")?;
    ensure!(c == 6, "ray map has {c} channels, expected 6 (direction, origin)");
    ensure!(depth.dims() == [v, h, w], "depth {:?} does not match the ray grid [{v}, {h}, {w}]", depth.dims());
    let dir = ray.narrow(D::Minus1, 0, 3)?;
    let origin = ray.narrow(D::Minus1, 3, 3)?;
    Ok((origin + dir.broadcast_mul(&depth.unsqueeze(D::Minus1)?)?)?)
}

/// Ray maps `[V, h, w, 6]` of cameras given as tensors: `w2c` [V, 3, 4] (or [V, 4, 4]) and pixel intrinsics `k`
/// [V, 3, 3] of an H×W image, in DA3's convention (the targets of the ray loss). Differentiable in both.
pub fn rays_from_cameras(w2c: &Tensor, k: &Tensor, h: usize, w: usize, height: usize, width: usize) -> Result<Tensor> {
    let v = w2c.dim(0)?;
    ensure!(k.dims() == [v, 3, 3], "intrinsics {:?} do not match {v} cameras", k.dims());
    let dt = w2c.dtype();
    let dev = w2c.device();
    // contiguous copies: MKL's products take no row stride other than the row length
    let rot = w2c.narrow(1, 0, 3)?.narrow(2, 0, 3)?.contiguous()?; // [V, 3, 3] world -> camera
    let t = w2c.narrow(1, 0, 3)?.narrow(2, 3, 1)?.contiguous()?; // [V, 3, 1]
    // pixel centres of the h×w grid in image pixels, as rows [u, v, 1]
    let mut pix = Vec::with_capacity(h * w * 3);
    for i in 0..h {
        for j in 0..w {
            pix.extend([(j as f64 + 0.5) * width as f64 / w as f64, (i as f64 + 0.5) * height as f64 / h as f64, 1.0]);
        }
    }
    let pix = Tensor::from_vec(pix, (1, h * w, 3), dev)?.to_dtype(dt)?;
    // camera-frame directions with z = 1: (x - cx)/fx, (y - cy)/fy, 1 -- written out so K's gradient is exact
    let (fx, fy) = (k.narrow(1, 0, 1)?.narrow(2, 0, 1)?, k.narrow(1, 1, 1)?.narrow(2, 1, 1)?); // [V, 1, 1]
    let (cx, cy) = (k.narrow(1, 0, 1)?.narrow(2, 2, 1)?, k.narrow(1, 1, 1)?.narrow(2, 2, 1)?);
    let x = pix.narrow(2, 0, 1)?.broadcast_sub(&cx)?.broadcast_div(&fx)?;
    let y = pix.narrow(2, 1, 1)?.broadcast_sub(&cy)?.broadcast_div(&fy)?;
    let dir_cam = Tensor::cat(&[x, y, Tensor::ones((v, h * w, 1), dt, dev)?], 2)?; // [V, hw, 3]
    // world direction = Rᵀ·d_cam (rows: d_cam·R); centre = −Rᵀ·t
    let dir = dir_cam.matmul(&rot)?;
    let centre = rot.transpose(1, 2)?.matmul(&t)?.neg()?.transpose(1, 2)?; // [V, 1, 3]
    let origin = centre.broadcast_as((v, h * w, 3))?;
    Ok(Tensor::cat(&[dir, origin], 2)?.reshape((v, h, w, 6))?)
}

/// Mean world-space size of one pixel at unit depth, per view `[V]`, measured on the ray field itself: the average
/// spacing of neighbouring directions across the image. Scales are expressed relative to `D × this`, so a fresh
/// head's unit scales cover their pixel.
pub fn pixel_footprint(ray: &Tensor) -> Result<Tensor> {
    let (_, h, w, _) = ray.dims4()?;
    ensure!(h >= 2 && w >= 2, "pixel footprint needs a ray map of at least 2×2");
    let dir = ray.narrow(D::Minus1, 0, 3)?;
    // +1e-16 keeps the gradient finite where neighbouring directions coincide (a collapsed ray field)
    let norm = |t: Tensor| -> Result<Tensor> { Ok((t.sqr()?.sum(D::Minus1)? + 1e-16)?.sqrt()?) };
    let across = norm((dir.narrow(2, w - 1, 1)? - dir.narrow(2, 0, 1)?)?)?.mean_keepdim(1)?.flatten_all()?; // [V]
    let down = norm((dir.narrow(1, h - 1, 1)? - dir.narrow(1, 0, 1)?)?)?.mean_keepdim(2)?.flatten_all()?;
    Ok(((across / (w - 1) as f64)? + (down / (h - 1) as f64)?)?.affine(0.5, 0.0)?)
}

/// Casts a host camera list to the tensors `rays_from_cameras` takes (w2c [V, 3, 4], K [V, 3, 3]).
pub fn camera_tensors(cams: &[(nalgebra::Matrix3x4<f64>, nalgebra::Matrix3<f64>)], dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
    let mut e = Vec::with_capacity(cams.len() * 12);
    let mut k = Vec::with_capacity(cams.len() * 9);
    for (w2c, kk) in cams {
        e.extend((0..3).flat_map(|r| (0..4).map(move |c| w2c[(r, c)])));
        k.extend((0..3).flat_map(|r| (0..3).map(move |c| kk[(r, c)])));
    }
    Ok((
        Tensor::from_vec(e, (cams.len(), 3, 4), dev)?.to_dtype(dtype)?,
        Tensor::from_vec(k, (cams.len(), 3, 3), dev)?.to_dtype(dtype)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix3x4, Rotation3, Vector3};

    fn camera(seed: f64) -> (Matrix3x4<f64>, Matrix3<f64>) {
        let r = Rotation3::from_euler_angles(0.1 * seed, -0.2 + 0.05 * seed, 0.3).into_inner();
        let t = Vector3::new(0.3 * seed, -0.1, 0.7);
        let mut e = Matrix3x4::zeros();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        e.set_column(3, &t);
        let k = Matrix3::new(61.0 + seed, 0.0, 27.5 + seed, 0.0, 58.0, 21.0 - seed, 0.0, 0.0, 1.0);
        (e, k)
    }

    /// Rays from known cameras at ray-map resolution, upsampled and lifted with the true depth, give the
    /// unprojection of every pixel centre: `X = R_c2w·(D·K⁻¹[c+½, r+½, 1]) + C`.
    #[test]
    fn lifted_rays_reproduce_unprojected_points() {
        let (height, width, h, w) = (42, 56, 24, 32); // 8/14 of the image, as DualDPT predicts
        let cams = [camera(0.0), camera(1.0)];
        let (e, k) = camera_tensors(&cams, DType::F64, &Device::Cpu).unwrap();
        let rays = rays_from_cameras(&e, &k, h, w, height, width).unwrap();
        let dense = upsample_rays(&rays, height, width).unwrap();
        let depth: Vec<f64> = (0..2 * height * width).map(|i| 1.0 + (i % 17) as f64 * 0.37).collect();
        let depth_t = Tensor::from_vec(depth.clone(), (2, height, width), &Device::Cpu).unwrap();
        let pts = lift(&dense, &depth_t).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let mut worst = 0f64;
        for (vi, (w2c, kk)) in cams.iter().enumerate() {
            let r = w2c.fixed_view::<3, 3>(0, 0).into_owned();
            let c = -r.transpose() * w2c.column(3);
            let k_inv = kk.try_inverse().unwrap();
            for row in 0..height {
                for col in 0..width {
                    let i = (vi * height + row) * width + col;
                    let x_cam = k_inv * Vector3::new(col as f64 + 0.5, row as f64 + 0.5, 1.0) * depth[i];
                    let x = r.transpose() * x_cam + c;
                    for a in 0..3 {
                        worst = worst.max((pts[3 * i + a] - x[a]).abs() / x.norm());
                    }
                }
            }
        }
        assert!(worst < 1e-12, "lifted points differ from the unprojection by {worst:e} (relative)");
    }

    #[test]
    fn footprint_is_one_pixel_at_unit_depth() {
        let cams = [camera(0.0)];
        let (e, k) = camera_tensors(&cams, DType::F64, &Device::Cpu).unwrap();
        let rays = rays_from_cameras(&e, &k, 30, 40, 30, 40).unwrap();
        let fp = pixel_footprint(&rays).unwrap().to_vec1::<f64>().unwrap()[0];
        // x spacing 1/fx, y spacing 1/fy (rotation keeps lengths)
        let expected = 0.5 * (1.0 / 61.0 + 1.0 / 58.0);
        assert!((fp - expected).abs() < 1e-12, "footprint {fp} vs {expected}");
    }

    #[test]
    fn bad_shapes_are_errors() {
        let ray = Tensor::zeros((1, 4, 4, 5), DType::F32, &Device::Cpu).unwrap();
        assert!(lift(&ray, &Tensor::zeros((1, 4, 4), DType::F32, &Device::Cpu).unwrap()).is_err());
        let ray = Tensor::zeros((1, 1, 4, 6), DType::F32, &Device::Cpu).unwrap();
        assert!(upsample_rays(&ray, 8, 8).is_err());
    }
}

#[cfg(test)]
mod gradient_tests {
    use super::*;
    use candle_core::Var;

    /// `rays_from_cameras` is differentiable in w2c and K (the targets of the ray loss can carry camera gradients).
    #[test]
    fn rays_from_cameras_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let e = Tensor::new(&[[[0.99f64, -0.1, 0.05, 0.3], [0.1, 0.99, 0.02, -0.2], [-0.05, 0.0, 1.0, 0.5]]], &dev).unwrap();
        let k = Tensor::new(&[[[50f64, 0.0, 20.0], [0.0, 48.0, 15.0], [0.0, 0.0, 1.0]]], &dev).unwrap();
        let probe = Tensor::randn(0f64, 1.0, (1, 5, 6, 6), &dev).unwrap();
        let loss = |e: &Tensor, k: &Tensor| (rays_from_cameras(e, k, 5, 6, 30, 40).unwrap() * &probe).unwrap().sum_all().unwrap();
        let (ev, kv) = (Var::from_tensor(&e).unwrap(), Var::from_tensor(&k).unwrap());
        let grads = loss(ev.as_tensor(), kv.as_tensor()).backward().unwrap();
        for (name, base, var, other_is_k) in [("w2c", &e, &ev, false), ("K", &k, &kv, true)] {
            let g = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let flat = base.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for i in 0..flat.len() {
                let at = |d: f64| {
                    let mut v = flat.clone();
                    v[i] += d;
                    let t = Tensor::from_vec(v, base.dims(), &dev).unwrap();
                    let s = if other_is_k { loss(&e, &t) } else { loss(&t, &k) };
                    s.to_scalar::<f64>().unwrap()
                };
                let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
                assert!((g[i] - fd).abs() <= 1e-6 * (1.0 + fd.abs()), "d/d{name}[{i}]: {} vs {fd}", g[i]);
            }
        }
    }
}
