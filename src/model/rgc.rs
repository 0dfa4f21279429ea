//! The Raymap-Guided Coupling Gaussians (paper §3.1): centres lifted from the predicted rays and depth
//! (`lifting`), attributes from the Gaussian head fed with the backbone's latent tokens.
//!
//! Fresh heads (`rgc_gaussians`): opacity `σ(f_α)`, scale `exp(f_s)` in units of the pixel footprint `D·δ` (δ measured
//! on the ray field), rotation `normalize(f_q + [1, 0, 0, 0])` in (w, x, y, z) order, colour as SH of `sh_degree` with
//! the higher bands damped like DA3's adapter, and the pixel's own colour as the DC base (`colour_residual`). Every
//! attribute is world-space already: the centre comes from world rays, and rotation and SH are predicted in the world
//! (reference-view) frame directly, so no camera estimate sits between a fresh head and the rendered image.
//!
//! Kept heads (`kept_head_gaussians`, DA3-GIANT's own GSDPT: `RgcConfig::kept_head`) keep the GaussianAdapter's
//! parameterisation instead: that head was trained to predict rotations and SH in the camera frame, so they are turned
//! to the world frame by the predicted camera (`ViewFrames`), as tensors, so the rendering loss reaches the camera
//! head through them too. Only the centres are the RGC's.

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor, D};

use super::camera::decode_pose_encoding_tensor;
use super::dpt::GsDptOutput;
use super::gs_adapter::{sh_mask, GaussianAdapterConfig, Gaussians};
use super::lifting::{camera_tensors, lift, pixel_footprint, upsample_rays};
use super::camera::Camera;
use crate::config::RgcConfig;
use crate::geometry::rotation::mat_to_quat;

/// ImageNet statistics of the network input (to recover [0, 1] colours for the DC base).
const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];
/// Bound of the log-scale channel (e^20 ≈ 5e8 pixel footprints: far beyond any useful Gaussian).
const MAX_LOG_SCALE: f64 = 20.0;

/// The SH degree-0 constant: colour = SH·C0 + 0.5.
const SH_C0: f64 = 0.282_094_791_773_878_14;

impl RgcConfig {
    pub fn d_sh(&self) -> usize {
        (self.sh_degree + 1) * (self.sh_degree + 1)
    }

    /// Raw GSDPT channels the RGC reads, after `skip_channels`: scale (3), quaternion (4), SH (3·d_sh).
    pub fn raw_channels(&self) -> usize {
        3 + 4 + 3 * self.d_sh()
    }
}

/// Builds RGC Gaussians from the Gaussian head's output and the DualDPT geometry.
/// `gs`: GSDPT output (`raw_gs` [V, H, W, C], `raw_gs_conf` = σ(f_α) [V, H, W]); `ray` [V, h, w, 6]; `depth` [V, H, W];
/// `images`: the ImageNet-normalised network input [V, 3, H, W]. Returns one batch of V·H·W Gaussians (view, row,
/// column order).
pub fn rgc_gaussians(cfg: &RgcConfig, gs: &GsDptOutput, ray: &Tensor, depth: &Tensor, images: &Tensor) -> Result<Gaussians> {
    let (v, h, w) = depth.dims3().context("RGC: depth must be [V, H, W]")?;
    let c = gs.raw_gs.dim(D::Minus1)?;
    ensure!(
        gs.raw_gs.dims()[..3] == [v, h, w] && c >= cfg.skip_channels + cfg.raw_channels(),
        "RGC: Gaussian head output {:?} cannot hold {} skipped + {} RGC channels for [{v}, {h}, {w}]",
        gs.raw_gs.dims(),
        cfg.skip_channels,
        cfg.raw_channels()
    );
    let dt = depth.dtype();
    let dev = depth.device();
    let n = v * h * w;
    let raw = gs.raw_gs.to_dtype(dt)?;
    let take = |off: usize, len: usize| raw.narrow(D::Minus1, cfg.skip_channels + off, len);

    let dense = upsample_rays(&ray.to_dtype(dt)?, h, w)?;
    let means = lift(&dense, depth)?.reshape((1, n, 3))?;

    let footprint = pixel_footprint(&dense)?.reshape((v, 1, 1, 1))?;
    // The exponent is bounded so a runaway head cannot overflow exp: an infinite scale would be culled by the
    // rasterizer (zero gradient) and 0·exp'(∞) is NaN, poisoning every weight through the backward.
    let scales = take(0, 3)?.clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE)?.exp()?.broadcast_mul(&depth.unsqueeze(D::Minus1)?)?.broadcast_mul(&footprint)?;

    let identity = Tensor::new(&[1f64, 0.0, 0.0, 0.0], dev)?.to_dtype(dt)?;
    let q = take(3, 4)?.broadcast_add(&identity)?;
    let rotations = q.broadcast_div(&(q.sqr()?.sum_keepdim(D::Minus1)?.sqrt()? + 1e-8)?)?;

    // colour-major raw SH [3, d_sh] per pixel, as DA3's head lays it out
    let d_sh = cfg.d_sh();
    let mask = Tensor::from_vec(sh_mask(cfg.sh_degree), (1, 1, d_sh), dev)?.to_dtype(dt)?;
    let mut sh = take(7, 3 * d_sh)?.reshape((n, 3, d_sh))?.broadcast_mul(&mask)?;
    if cfg.colour_residual {
        let mean = Tensor::new(&IMAGENET_MEAN, dev)?.to_dtype(images.dtype())?.reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&IMAGENET_STD, dev)?.to_dtype(images.dtype())?.reshape((1, 3, 1, 1))?;
        let rgb = images.broadcast_mul(&std)?.broadcast_add(&mean)?.to_dtype(dt)?; // [V, 3, H, W] in [0, 1]
        let dc = ((rgb.permute((0, 2, 3, 1))?.reshape((n, 3, 1))? - 0.5)? / SH_C0)?;
        let dc = if d_sh > 1 { Tensor::cat(&[dc, Tensor::zeros((n, 3, d_sh - 1), dt, dev)?], 2)? } else { dc };
        sh = (sh + dc)?;
    }
    Ok(Gaussians {
        means,
        scales: scales.reshape((1, n, 3))?,
        rotations: rotations.reshape((1, n, 4))?,
        harmonics: sh.reshape((1, n, 3, d_sh))?,
        opacities: gs.raw_gs_conf.to_dtype(dt)?.reshape((1, n))?,
    })
}

/// Output channels a fresh RGC Gaussian head needs (the GSDPT adds one for the opacity logit).
pub fn fresh_head_output_dim(cfg: &RgcConfig) -> usize {
    cfg.raw_channels() + 1
}

/// The predicted cameras, as the per-view tensors a kept head's Gaussians are turned to the world frame with.
pub struct ViewFrames {
    /// [V, 4] unit c2w rotation quaternion (x, y, z, w), either sign
    pub quat: Tensor,
    /// [V, 3, 3] c2w rotation
    pub rot: Tensor,
    /// [V, 1, 1] the adapter's scale multiplier 0.1·Σ(K_n[:2,:2]⁻¹·(1/W, 1/H))
    pub scale_mult: Tensor,
}

impl ViewFrames {
    /// From the camera decoder's pose encodings [V, 9] of an H×W input. Differentiable: the rendering loss reaches
    /// the camera head through the Gaussians' rotations, SH and scales too. The encoding's quaternion is the c2w
    /// rotation in (x, y, z, w); `decode_pose_encoding_tensor` builds the same R (and K) from it.
    pub fn from_pose_encoding(pose_enc: &Tensor, height: usize, width: usize) -> Result<Self> {
        let (w2c, k) = decode_pose_encoding_tensor(pose_enc, height, width)?;
        let q = pose_enc.narrow(1, 3, 4)?;
        let quat = q.broadcast_div(&q.sqr()?.sum_keepdim(1)?.sqrt()?)?;
        Ok(Self { quat, rot: c2w_rotation(&w2c)?, scale_mult: scale_multiplier(&k)? })
    }

    /// From host cameras (w2c, pixel K), e.g. the ray-pose solver's: constants of the step, as in the adapter.
    pub fn from_cameras(cams: &[Camera], dtype: DType, dev: &Device) -> Result<Self> {
        let (w2c, k) = camera_tensors(cams, dtype, dev)?;
        let quat: Vec<f64> = cams.iter().flat_map(|(e, _)| mat_to_quat(&e.fixed_view::<3, 3>(0, 0).transpose())).collect();
        Ok(Self {
            quat: Tensor::from_vec(quat, (cams.len(), 4), dev)?.to_dtype(dtype)?,
            rot: c2w_rotation(&w2c)?,
            scale_mult: scale_multiplier(&k)?,
        })
    }
}

/// [V, 3, 3] c2w rotations of rigid w2c [V, 3, 4]: the transposed rotation block.
fn c2w_rotation(w2c: &Tensor) -> Result<Tensor> {
    Ok(w2c.narrow(2, 0, 3)?.transpose(1, 2)?.contiguous()?)
}

/// The adapter's scale multiplier [V, 1, 1] from pixel intrinsics [V, 3, 3] with K[1][0] = 0 (every camera here):
/// K_n[:2,:2] = [[fx/W, s/W], [0, fy/H]], so 0.1·Σ(K_n[:2,:2]⁻¹·(1/W, 1/H)) = 0.1·(1/fx + 1/fy − s/(fx·fy)).
fn scale_multiplier(k: &Tensor) -> Result<Tensor> {
    let at = |r: usize, c: usize| -> candle_core::Result<Tensor> { k.narrow(1, r, 1)?.narrow(2, c, 1) };
    let (fx, fy, skew) = (at(0, 0)?, at(1, 1)?, at(0, 1)?);
    let m = ((fx.recip()? + fy.recip()?)? - (skew / (&fx * &fy)?)?)?;
    Ok((m * 0.1)?)
}

/// q_c2w ⊗ q (Hamilton product, both (x, y, z, w)): `a` [V, 4] per view, `q` [V, N, 4] -> [V, N, 4]. The 4×4 is the
/// transpose of the adapter's `q_c2w ⊗` matrix (a row times Lᵀ is L times the column).
fn quat_left_mul(a: &Tensor, q: &Tensor) -> Result<Tensor> {
    let v = a.dim(0)?;
    let c = |i: usize| a.narrow(1, i, 1); // [V, 1]
    let (x, y, z, w) = (c(0)?, c(1)?, c(2)?, c(3)?);
    let (nx, ny, nz) = (x.neg()?, y.neg()?, z.neg()?);
    #[rustfmt::skip]
    let lt = Tensor::cat(&[&w, &z, &ny, &nx,
                           &nz, &w, &x, &ny,
                           &y, &nx, &w, &nz,
                           &x, &y, &z, &w], 1)?.reshape((v, 4, 4))?;
    Ok(q.contiguous()?.matmul(&lt)?)
}

/// e3nn's real-SH rotation as the reference's `rotate_sh` applies it (DA3_SPEC d.3 step 7, `geometry::sh_rotation`)
/// for c2w rotations `rot` [V, 3, 3], in closed form so that it is differentiable in the camera:
/// D¹ = Q·R·Qᵀ with Q = [[0,1,0],[0,0,−1],[1,0,0]]; D²_ab = ⅔·⟨E_a, R·E_b·Rᵀ⟩ = ⅔·(E·(R⊗R)·Eᵀ)_ab over the
/// symmetric traceless basis E below (‖E_a‖² = 3/2). Returns (D¹ᵀ, D²ᵀ), [V, 3, 3] and [V, 5, 5], to right-multiply
/// coefficient rows.
pub(crate) fn sh_rotation_t(rot: &Tensor) -> Result<(Tensor, Tensor)> {
    let (v, dt, dev) = (rot.dim(0)?, rot.dtype(), rot.device());
    // constants broadcast to [V, r, c] and made contiguous: candle's CPU matmul rejects some stride-0 batch layouts
    // and MKL takes no row stride but the row length
    let konst = |data: &[f64], r: usize, c: usize| -> Result<Tensor> {
        Ok(Tensor::from_slice(data, (r, c), dev)?.to_dtype(dt)?.unsqueeze(0)?.broadcast_as((v, r, c))?.contiguous()?)
    };
    let r = rot.contiguous()?;
    let rt = r.transpose(1, 2)?.contiguous()?;
    let q = konst(&[0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0], 3, 3)?;
    let qt = q.transpose(1, 2)?.contiguous()?;
    let d1t = q.matmul(&rt)?.matmul(&qt)?; // (Q·R·Qᵀ)ᵀ = Q·Rᵀ·Qᵀ
    let h = 3f64.sqrt() / 2.0;
    #[rustfmt::skip]
    let e = [
        0.0, h, 0.0,    h, 0.0, 0.0,    0.0, 0.0, 0.0,   // √3/2·(xy + yx)
        0.0, 0.0, 0.0,  0.0, 0.0, -h,   0.0, -h, 0.0,    // −√3/2·(yz + zy)
        -0.5, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0,   // zz − (xx + yy)/2
        0.0, 0.0, -h,   0.0, 0.0, 0.0,  -h, 0.0, 0.0,    // −√3/2·(xz + zx)
        h, 0.0, 0.0,    0.0, -h, 0.0,   0.0, 0.0, 0.0,   // √3/2·(xx − yy)
    ];
    let ef = konst(&e, 5, 9)?;
    let eft = ef.transpose(1, 2)?.contiguous()?;
    // (R⊗R)[(i,j),(k,l)] = R[i,k]·R[j,l]  (row-major vec: vec(R·S·Rᵀ) = (R⊗R)·vec(S))
    let kron = r.reshape((v, 3, 1, 3, 1))?.broadcast_mul(&r.reshape((v, 1, 3, 1, 3))?)?.reshape((v, 9, 9))?;
    let d2 = (ef.matmul(&kron)?.matmul(&eft)? * (2.0 / 3.0))?;
    Ok((d1t, d2.transpose(1, 2)?.contiguous()?))
}

/// Gaussians of a kept DA3-GIANT head (`RgcConfig::kept_head`). Centres are `o + D·d` from the ray map and depth;
/// every other attribute uses the GaussianAdapter's parameterisation (DA3_SPEC d.3 steps 5-7) with the predicted
/// camera `frames`. So at step 0 they are DA3-GIANT's own Gaussians except for the centres:
/// - scale `(min + (max − min)·σ(f_s))·(D + δD)·m` (δD: the head's depth offset; m: `ViewFrames::scale_mult`);
/// - rotation `q_c2w ⊗ q_cam`, with q_cam = normalize(f_q) reordered (p3, p0, p1, p2) and read as (x, y, z, w), unit,
///   w ≥ 0, stored in (x, y, z, w) order. That is the array DA3 fed gsplat (which reads it as w, x, y, z) and wrote to
///   its PLY; the rasterizer and the exports here read it the same way, so the splats render as DA3's did;
/// - SH `mask·f_sh` rotated by the real-SH blocks of R_c2w (`sh_rotation_t`), colour-major;
/// - opacity `σ(f_α)`.
///
/// No images are read: the kept SH carry the colour (no colour residual). Unlike the adapter under `--cameras`, no
/// Sim(3) pose scale multiplies the depth: the centres come from the rays.
pub fn kept_head_gaussians(
    cfg: &RgcConfig,
    adapter: &GaussianAdapterConfig,
    gs: &GsDptOutput,
    ray: &Tensor,
    depth: &Tensor,
    frames: &ViewFrames,
) -> Result<Gaussians> {
    let (v, h, w) = depth.dims3().context("RGC: depth must be [V, H, W]")?;
    let c = adapter.raw_channels();
    ensure!(gs.raw_gs.dims() == [v, h, w, c], "RGC (kept head): Gaussian head output {:?}, expected [{v}, {h}, {w}, {c}]", gs.raw_gs.dims());
    ensure!(
        cfg.sh_degree == adapter.sh_degree && adapter.sh_degree <= 2 && cfg.skip_channels == 2 * adapter.pred_offset_xy as usize,
        "RGC (kept head): {cfg:?} does not match the Gaussian adapter {adapter:?}"
    );
    ensure!(frames.quat.dims() == [v, 4], "RGC (kept head): camera quaternions {:?} for {v} views", frames.quat.dims());
    let (dt, dev) = (depth.dtype(), depth.device());
    let (hw, n, d_sh) = (h * w, v * h * w, cfg.d_sh());
    let raw = gs.raw_gs.to_dtype(dt)?.reshape((v, hw, c))?;
    let take = |off: usize, len: usize| raw.narrow(2, cfg.skip_channels + off, len);

    // centres: the rays, not the adapter's unprojection through the camera (its xy offsets are ignored)
    let dense = upsample_rays(&ray.to_dtype(dt)?, h, w)?;
    let means = lift(&dense, depth)?.reshape((1, n, 3))?;

    // scales: the adapter's, with its depth offset
    let mut gs_depth = depth.reshape((v, hw, 1))?;
    if adapter.pred_offset_depth {
        gs_depth = (gs_depth + take(3 + 4 + 3 * d_sh, 1)?)?;
    }
    let s = ((candle_nn::ops::sigmoid(&take(0, 3)?)? * (adapter.scale_max - adapter.scale_min))? + adapter.scale_min)?;
    let scales = s.broadcast_mul(&gs_depth)?.broadcast_mul(&frames.scale_mult.to_dtype(dt)?)?;

    // rotations: q_c2w ⊗ (p3, p0, p1, p2), unit, w ≥ 0 (a piecewise-constant sign, as in the adapter), (x, y, z, w)
    let q = take(3, 4)?;
    let q = q.broadcast_div(&(q.sqr()?.sum_keepdim(D::Minus1)?.sqrt()? + 1e-8)?)?;
    let q_cam = Tensor::cat(&[q.narrow(2, 3, 1)?, q.narrow(2, 0, 3)?], 2)?;
    let q_world = quat_left_mul(&frames.quat.to_dtype(dt)?, &q_cam)?;
    let q_world = q_world.broadcast_div(&q_world.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?)?;
    let sign = ((q_world.narrow(2, 3, 1)?.ge(0.0)?.to_dtype(dt)? * 2.0)? - 1.0)?;
    let rotations = q_world.broadcast_mul(&sign)?;

    // SH: damped bands, each rotated to the world by its block
    let mask = Tensor::from_vec(sh_mask(cfg.sh_degree), (1, 1, d_sh), dev)?.to_dtype(dt)?;
    let sh = take(7, 3 * d_sh)?.reshape((v, hw * 3, d_sh))?.broadcast_mul(&mask)?;
    let harmonics = if cfg.sh_degree == 0 {
        sh
    } else {
        let (d1t, d2t) = sh_rotation_t(&frames.rot.to_dtype(dt)?)?;
        let mut bands = vec![sh.narrow(2, 0, 1)?, sh.narrow(2, 1, 3)?.contiguous()?.matmul(&d1t)?];
        if cfg.sh_degree == 2 {
            bands.push(sh.narrow(2, 4, 5)?.contiguous()?.matmul(&d2t)?);
        }
        Tensor::cat(&bands, 2)?
    };
    Ok(Gaussians {
        means,
        scales: scales.reshape((1, n, 3))?,
        rotations: rotations.reshape((1, n, 4))?,
        harmonics: harmonics.reshape((1, n, 3, d_sh))?,
        opacities: gs.raw_gs_conf.to_dtype(dt)?.reshape((1, n))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::{gs_world_quaternion, quat_to_mat};
    use crate::geometry::sh_rotation::sh_rotation_matrices;
    use crate::model::gs_adapter::GaussianAdapter;
    use crate::model::lifting::rays_from_cameras;
    use candle_core::Var;
    use nalgebra::{Matrix3, Matrix3x4, Rotation3, Vector3};

    fn cfg(sh_degree: usize, colour_residual: bool) -> RgcConfig {
        RgcConfig { sh_degree, colour_residual, skip_channels: 0, kept_head: false }
    }

    /// A fresh head (zero raw output) gives unit quaternions (1, 0, 0, 0), scales of one pixel footprint at the
    /// pixel's depth, the image colour as DC and centres on the rays.
    #[test]
    fn fresh_head_starts_with_pixel_sized_image_coloured_gaussians() {
        let dev = Device::Cpu;
        let c = cfg(1, true);
        let (v, h, w) = (1, 6, 8);
        let raw = Tensor::zeros((v, h, w, c.raw_channels()), DType::F64, &dev).unwrap();
        let conf = Tensor::full(0.5f64, (v, h, w), &dev).unwrap();
        let gs = GsDptOutput { raw_gs: raw, raw_gs_conf: conf };
        let k = Tensor::new(&[[[40f64, 0.0, 4.0], [0.0, 40.0, 3.0], [0.0, 0.0, 1.0]]], &dev).unwrap();
        let e = Tensor::new(&[[[1f64, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]], &dev).unwrap();
        let ray = rays_from_cameras(&e, &k, h, w, h, w).unwrap();
        let depth = Tensor::full(2f64, (v, h, w), &dev).unwrap();
        let rgb = 0.8f64;
        let norm: Vec<f64> = (0..3).flat_map(|ch| std::iter::repeat_n((rgb - IMAGENET_MEAN[ch]) / IMAGENET_STD[ch], h * w)).collect();
        let images = Tensor::from_vec(norm, (v, 3, h, w), &dev).unwrap();
        let g = rgc_gaussians(&c, &gs, &ray, &depth, &images).unwrap();
        let q = g.rotations.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert!((q[0] - 1.0).abs() < 1e-7 && q[1].abs() < 1e-12);
        let s = g.scales.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert!((s[0] - 2.0 / 40.0).abs() < 1e-12, "scale {} vs 2/40", s[0]);
        let sh = g.harmonics.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert!((sh[0] * SH_C0 + 0.5 - rgb).abs() < 1e-12 && sh[1] == 0.0);
        // first pixel centre (0.5, 0.5) at z = 2: x = 2·(0.5 − 4)/40 − 0.5 (camera centre at x = −0.5)
        let m = g.means.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert!((m[0] - (2.0 * (0.5 - 4.0) / 40.0 - 0.5)).abs() < 1e-12 && (m[2] - 2.0).abs() < 1e-12);
    }

    /// DA3-GIANT's layout (SH degree 2, xy and depth offsets), as `rgc-init` keeps it.
    fn kept_cfg() -> RgcConfig {
        RgcConfig { sh_degree: 2, colour_residual: false, skip_channels: 2, kept_head: true }
    }

    fn flat(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
    }

    /// A camera (w2c, pixel K) with a little skew: the scale multiplier's closed form must keep K[0][1]'s term.
    fn camera(seed: f64) -> Camera {
        let r = Rotation3::from_euler_angles(0.4 * seed, -0.7 + 0.3 * seed, 1.1 - seed).into_inner();
        let mut e = Matrix3x4::zeros();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        e.set_column(3, &Vector3::new(0.3 * seed, -0.1, 0.7));
        (e, Matrix3::new(41.0 + seed, 0.7, 19.5, 0.0, 37.0 - seed, 14.0, 0.0, 0.0, 1.0))
    }

    /// Random raw channels and opacities of a Gaussian head, f64.
    fn random_head(views: usize, h: usize, w: usize, channels: usize) -> GsDptOutput {
        let raw_gs = Tensor::randn(0f64, 1.0, (views, h, w, channels), &Device::Cpu).unwrap();
        let raw_gs_conf = Tensor::rand(0.05f64, 0.95, (views, h, w), &Device::Cpu).unwrap();
        GsDptOutput { raw_gs, raw_gs_conf }
    }

    /// The closed-form SH blocks are e3nn's (the host route through Euler angles and matrix exponentials). No
    /// rotation here is near β = 0 or π, where the host route's `acos` loses √ε.
    #[test]
    fn closed_form_sh_rotation_is_e3nns() {
        let qs = [[0.1, -0.3, 0.2, 0.9], [0.7, 0.1, -0.6, 0.2], [-0.2, 0.9, 0.3, -0.1], [0.4, 0.4, -0.5, 0.6]];
        let rots: Vec<Matrix3<f64>> = qs.iter().map(|q| quat_to_mat(*q)).collect();
        let rows: Vec<f64> = rots.iter().flat_map(|r| r.transpose().as_slice().to_vec()).collect();
        let (d1t, d2t) = sh_rotation_t(&Tensor::from_vec(rows, (rots.len(), 3, 3), &Device::Cpu).unwrap()).unwrap();
        let (d1t, d2t) = (d1t.to_vec3::<f64>().unwrap(), d2t.to_vec3::<f64>().unwrap());
        for (v, r) in rots.iter().enumerate() {
            let d = sh_rotation_matrices(r);
            for (l, dt) in [(1, &d1t[v]), (2, &d2t[v])] {
                for i in 0..2 * l + 1 {
                    for j in 0..2 * l + 1 {
                        assert!((dt[j][i] - d[l][(i, j)]).abs() < 1e-10, "D{l}[{v}]({i},{j}): {} vs {}", dt[j][i], d[l][(i, j)]);
                    }
                }
            }
        }
    }

    /// On host cameras, a kept head's scales, rotations, SH and opacities are the GaussianAdapter's (f32) on the same
    /// raw channels, and its rotations exactly the host formula of spec d.3 step 6 (`gs_world_quaternion`, (x, y, z,
    /// w) with w ≥ 0).
    #[test]
    fn kept_head_attributes_are_the_adapters() {
        let dev = Device::Cpu;
        let (h, w) = (3, 4);
        let cams = [camera(0.3), camera(-1.1)];
        let adapter = GaussianAdapterConfig::default();
        let c = adapter.raw_channels();
        let gs = random_head(cams.len(), h, w, c);
        let depth = Tensor::rand(1f64, 3.0, (cams.len(), h, w), &dev).unwrap();
        let (e, k) = camera_tensors(&cams, DType::F64, &dev).unwrap();
        let ray = rays_from_cameras(&e, &k, h, w, h, w).unwrap();
        let frames = ViewFrames::from_cameras(&cams, DType::F64, &dev).unwrap();
        let ours = kept_head_gaussians(&kept_cfg(), &adapter, &gs, &ray, &depth, &frames).unwrap();
        let theirs = GaussianAdapter::new(adapter).unwrap().forward(&cams, &depth, &gs.raw_gs, &gs.raw_gs_conf, 1, None).unwrap();
        for (name, a, b) in [
            ("scales", &ours.scales, &theirs.scales),
            ("rotations", &ours.rotations, &theirs.rotations),
            ("harmonics", &ours.harmonics, &theirs.harmonics),
            ("opacities", &ours.opacities, &theirs.opacities),
        ] {
            assert_eq!(a.dims(), b.dims(), "{name}");
            let worst = flat(a).iter().zip(flat(b)).fold(0f64, |m, (x, y)| m.max((x - y).abs()));
            assert!(worst < 1e-5, "{name}: {worst:e} from the adapter's");
        }
        let raw = flat(&gs.raw_gs);
        for (i, q) in flat(&ours.rotations).chunks(4).enumerate() {
            let c2w = cams[i / (h * w)].0.fixed_view::<3, 3>(0, 0).transpose();
            let p = &raw[i * c + 5..i * c + 9];
            let expected = gs_world_quaternion([p[0], p[1], p[2], p[3]], &c2w);
            assert!(q.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-10), "rotation {i}: {q:?} vs {expected:?}");
        }
    }

    /// The rendering loss reaches the camera head through a kept head's rotations, SH and scales: their gradient in
    /// the pose encoding is the finite-difference one, and not zero.
    #[test]
    fn kept_head_gaussians_are_differentiable_in_the_pose_encoding() {
        let dev = Device::Cpu;
        let (v, h, w) = (2, 3, 4);
        let n = v * h * w;
        let enc = Tensor::new(&[[0.3f64, -0.2, 1.1, 0.1, -0.3, 0.2, 0.9, 0.8, 1.0], [-0.5, 0.4, 0.0, -0.6, 0.1, 0.5, 0.7, 1.2, 0.6]], &dev).unwrap();
        let adapter = GaussianAdapterConfig::default();
        let gs = random_head(v, h, w, adapter.raw_channels());
        let depth = Tensor::rand(1f64, 3.0, (v, h, w), &dev).unwrap();
        let (e, k) = decode_pose_encoding_tensor(&enc, h, w).unwrap();
        let ray = rays_from_cameras(&e, &k, h, w, h, w).unwrap(); // fixed: only the attributes are probed
        let probe_q = Tensor::randn(0f64, 1.0, (1, n, 4), &dev).unwrap();
        let probe_h = Tensor::randn(0f64, 1.0, (1, n, 3, 9), &dev).unwrap();
        let probe_s = Tensor::randn(0f64, 1.0, (1, n, 3), &dev).unwrap();
        let loss = |x: &Tensor| {
            let frames = ViewFrames::from_pose_encoding(x, h, w).unwrap();
            let g = kept_head_gaussians(&kept_cfg(), &adapter, &gs, &ray, &depth, &frames).unwrap();
            let dot = |a: &Tensor, b: &Tensor| (a * b).unwrap().sum_all().unwrap();
            ((dot(&g.rotations, &probe_q) + dot(&g.harmonics, &probe_h)).unwrap() + dot(&g.scales, &probe_s)).unwrap()
        };
        let var = Var::from_tensor(&enc).unwrap();
        let g = flat(&loss(var.as_tensor()).backward().unwrap().get(var.as_tensor()).unwrap());
        let base = flat(&enc);
        for i in 0..base.len() {
            let at = |d: f64| {
                let mut p = base.clone();
                p[i] += d;
                loss(&Tensor::from_vec(p, (v, 9), &dev).unwrap()).to_scalar::<f64>().unwrap()
            };
            let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
            assert!((g[i] - fd).abs() <= 1e-6 * (1.0 + fd.abs()), "d/d enc[{i}]: {} vs {fd}", g[i]);
        }
        for view in 0..v {
            let (quat, fov) = (&g[9 * view + 3..9 * view + 7], &g[9 * view + 7..9 * view + 9]);
            assert!(quat.iter().any(|d| d.abs() > 1e-6) && fov.iter().all(|d| d.abs() > 1e-9), "view {view}: {:?}", &g[9 * view..9 * view + 9]);
        }
    }
}
