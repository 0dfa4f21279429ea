//! GaussianAdapter (spec d.3): turns the GSDPT's per-pixel raw channels, the predicted depth and the predicted
//! cameras into world-space 3D Gaussians. Per-pixel work is done with (differentiable) tensor ops; per-view camera
//! quantities (K⁻¹, c2w, SH rotation matrices) are computed in f64 on the host by `crate::geometry`.
//!
//! Raw channel layout (sh_degree 2, offsets on): [0:2] xy offset, [2:5] scale, [5:9] quaternion, [9:36] SH
//! (colour-major), [36] depth offset.

use anyhow::{ensure, Context};
use candle_core::{DType, Device, Tensor, D};
use nalgebra::{Matrix3, Matrix3x4, Matrix4};

use crate::geometry::rotation::{affine_inverse, mat_to_quat, to_homogeneous};
use crate::geometry::sh_rotation::sh_rotation_matrices;

/// Settings of the reference `GaussianAdapter` (giant: sh_degree 2, offsets on, scales in [1e-5, 30]).
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianAdapterConfig {
    pub sh_degree: usize,
    pub pred_offset_xy: bool,
    pub pred_offset_depth: bool,
    pub scale_min: f64,
    pub scale_max: f64,
}

impl Default for GaussianAdapterConfig {
    fn default() -> Self {
        Self { sh_degree: 2, pred_offset_xy: true, pred_offset_depth: true, scale_min: 1e-5, scale_max: 30.0 }
    }
}

impl GaussianAdapterConfig {
    /// Coefficients per colour, (sh_degree + 1)².
    pub fn d_sh(&self) -> usize {
        (self.sh_degree + 1) * (self.sh_degree + 1)
    }

    /// Raw channels the adapter consumes (the GSDPT output_dim is this + 1 for the opacity logit).
    pub fn raw_channels(&self) -> usize {
        2 * self.pred_offset_xy as usize + 3 + 4 + 3 * self.d_sh() + self.pred_offset_depth as usize
    }
}

/// World-space Gaussians, flattened over views, then rows, then columns (N = S·H·W per batch element).
#[derive(Clone, Debug)]
pub struct Gaussians {
    /// [B, N, 3]
    pub means: Tensor,
    /// [B, N, 3]
    pub scales: Tensor,
    /// [B, N, 4]: the quaternion the rasterizer and the PLY read as (w, x, y, z). Fresh RGC heads fill it in that order.
    /// DA3-GIANT's adapter, and RGC models that keep its head (`RgcConfig::kept_head`), store the adapter's
    /// (x, y, z, w) array (w ≥ 0) here unchanged, as the reference feeds it to gsplat (spec d.3 step 6), so they
    /// render as DA3 rendered them.
    pub rotations: Tensor,
    /// [B, N, 3, d_sh]
    pub harmonics: Tensor,
    /// [B, N]
    pub opacities: Tensor,
}

/// Spec d.3; holds no weights (the SH mask is a constant of the config).
#[derive(Clone, Debug)]
pub struct GaussianAdapter {
    cfg: GaussianAdapterConfig,
}

/// Per-view camera quantities in f32, ready to broadcast over pixels.
struct ViewTensors {
    /// [V, 3, 3]: (K_n⁻¹)ᵀ, maps [x, y, 1] rows to camera ray directions.
    k_inv_t: Tensor,
    /// [V, 3, 3]: R_c2wᵀ.
    rot_t: Tensor,
    /// [V, 1, 3]: camera centres (scaled by the pose scale).
    origin: Tensor,
    /// [V, 1, 1]: 0.1·Σ(K_n[:2,:2]⁻¹·(1/W, 1/H)).
    scale_mult: Tensor,
    /// [V, 4, 4]: right-multiplication matrix of the quaternion product q_c2w ⊗ q.
    quat_left_t: Tensor,
    /// [V, d_sh, d_sh]: transposed block-diagonal SH rotation.
    sh_rot_t: Tensor,
    /// [V, 1, 1]: the pose scale multiplying gs_depth.
    depth_scale: Tensor,
}

impl GaussianAdapter {
    pub fn new(cfg: GaussianAdapterConfig) -> anyhow::Result<Self> {
        ensure!(cfg.sh_degree <= 2, "GaussianAdapter: SH rotation is implemented up to degree 2, got {}", cfg.sh_degree);
        ensure!(cfg.scale_max > cfg.scale_min, "GaussianAdapter: empty scale range");
        Ok(Self { cfg })
    }

    pub fn config(&self) -> &GaussianAdapterConfig {
        &self.cfg
    }

    /// `cameras`: per view (B·S of them) the predicted **w2c** and pixel K. `depth` [B·S, H, W]; `raw_gs`
    /// [B·S, H, W, raw_channels]; `opacity` [B·S, H, W] (the GSDPT's sigmoid confidence: `map_pdf_to_opacity` is the
    /// identity at inference). `pose_scales`: optional per-batch Sim(3) scale from aligning GT to predicted poses
    /// (clamped to [1/3, 3] here, as the reference does).
    pub fn forward(
        &self,
        cameras: &[(Matrix3x4<f64>, Matrix3<f64>)],
        depth: &Tensor,
        raw_gs: &Tensor,
        opacity: &Tensor,
        batch: usize,
        pose_scales: Option<&[f64]>,
    ) -> anyhow::Result<Gaussians> {
        let (v, h, w) = depth.dims3().context("GaussianAdapter: depth must be [B·S, H, W]")?;
        let c = self.cfg.raw_channels();
        ensure!(raw_gs.dims() == [v, h, w, c], "GaussianAdapter: raw_gs has shape {:?}, expected [{v}, {h}, {w}, {c}]", raw_gs.dims());
        ensure!(opacity.dims() == [v, h, w], "GaussianAdapter: opacity has shape {:?}, expected [{v}, {h}, {w}]", opacity.dims());
        ensure!(cameras.len() == v, "GaussianAdapter: {} cameras for {v} views", cameras.len());
        ensure!(batch > 0 && v % batch == 0, "GaussianAdapter: {v} views do not split into {batch} batch elements");
        if let Some(s) = pose_scales {
            ensure!(s.len() == batch, "GaussianAdapter: {} pose scales for batch {batch}", s.len());
        }
        let dev = depth.device();
        let vt = self.view_tensors(cameras, h, w, batch, pose_scales, dev)?;
        let hw = h * w;
        let raw = raw_gs.to_dtype(DType::F32)?.reshape((v, hw, c))?;
        let mut off = 0;
        let mut take = |n: usize| -> candle_core::Result<Tensor> {
            let t = raw.narrow(2, off, n);
            off += n;
            t
        };
        let offset_xy = if self.cfg.pred_offset_xy { Some(take(2)?) } else { None };
        let raw_scale = take(3)?;
        let raw_quat = take(4)?;
        let raw_sh = take(3 * self.cfg.d_sh())?;

        // 1. Depth (+ offset, × pose scale) and pixel centres in [0,1]² (+ sub-pixel offsets).
        let mut gs_depth = depth.to_dtype(DType::F32)?.reshape((v, hw, 1))?;
        if self.cfg.pred_offset_depth {
            gs_depth = (gs_depth + take(1)?)?;
        }
        let gs_depth = gs_depth.broadcast_mul(&vt.depth_scale)?;
        let mut xy = pixel_centres(h, w, dev)?.unsqueeze(0)?.broadcast_as((v, hw, 2))?.contiguous()?;
        if let Some(o) = offset_xy {
            let pixel = Tensor::from_vec(vec![1.0 / w as f32, 1.0 / h as f32], (1, 1, 2), dev)?;
            xy = (xy + o.broadcast_mul(&pixel)?)?;
        }
        let ones = Tensor::ones((v, hw, 1), DType::F32, dev)?;
        let pix = Tensor::cat(&[xy, ones], 2)?;

        // 2. Means: unit camera direction K_n⁻¹[x,y,1] / |·|, rotated to world, times the z-depth (a quirk).
        let dir = pix.matmul(&vt.k_inv_t)?;
        let dir = dir.broadcast_div(&dir.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?)?;
        let dir_world = dir.matmul(&vt.rot_t)?;
        let means = dir_world.broadcast_mul(&gs_depth)?.broadcast_add(&vt.origin)?;

        // 3. Scales: (min + (max−min)·σ(s))·gs_depth·multiplier.
        let s = ((candle_nn::ops::sigmoid(&raw_scale)? * (self.cfg.scale_max - self.cfg.scale_min))? + self.cfg.scale_min)?;
        let scales = s.broadcast_mul(&gs_depth)?.broadcast_mul(&vt.scale_mult)?;

        // 4. Rotations: normalise, reorder (p3, p0, p1, p2) read as (x, y, z, w), rotate by q_c2w, w ≥ 0.
        let q = raw_quat.broadcast_div(&(raw_quat.sqr()?.sum_keepdim(D::Minus1)?.sqrt()? + 1e-8)?)?;
        let q_cam = Tensor::cat(&[q.narrow(2, 3, 1)?, q.narrow(2, 0, 3)?], 2)?;
        let q_world = q_cam.matmul(&vt.quat_left_t)?;
        let q_world = q_world.broadcast_div(&q_world.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?)?;
        let sign = ((q_world.narrow(2, 3, 1)?.ge(0.0)?.to_dtype(DType::F32)? * 2.0)? - 1.0)?;
        let rotations = q_world.broadcast_mul(&sign)?;

        // 5. SH: [3 colours, d_sh] × mask, rotated to world by the per-view Wigner D blocks.
        let d_sh = self.cfg.d_sh();
        let mask = Tensor::from_vec(sh_mask(self.cfg.sh_degree), (1, 1, d_sh), dev)?;
        let sh = raw_sh.reshape((v, hw * 3, d_sh))?.broadcast_mul(&mask)?;
        let harmonics = if self.cfg.sh_degree == 0 { sh } else { sh.matmul(&vt.sh_rot_t)? };

        let n = (v / batch) * hw;
        Ok(Gaussians {
            means: means.reshape((batch, n, 3))?,
            scales: scales.reshape((batch, n, 3))?,
            rotations: rotations.reshape((batch, n, 4))?,
            harmonics: harmonics.reshape((batch, n, 3, d_sh))?,
            opacities: opacity.to_dtype(DType::F32)?.reshape((batch, n))?,
        })
    }

    fn view_tensors(
        &self,
        cameras: &[(Matrix3x4<f64>, Matrix3<f64>)],
        h: usize,
        w: usize,
        batch: usize,
        pose_scales: Option<&[f64]>,
        dev: &Device,
    ) -> anyhow::Result<ViewTensors> {
        let views_per_batch = cameras.len() / batch;
        let d_sh = self.cfg.d_sh();
        let (mut k_inv_t, mut rot_t, mut origin, mut mult, mut quat, mut sh_rot, mut dscale) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        for (i, (w2c, k)) in cameras.iter().enumerate() {
            let scale = pose_scales.map_or(1.0, |s| s[i / views_per_batch].clamp(1.0 / 3.0, 3.0));
            let c2w: Matrix4<f64> = affine_inverse(&to_homogeneous(w2c));
            let r = c2w.fixed_view::<3, 3>(0, 0).into_owned();
            let mut kn = *k;
            for j in 0..3 {
                kn[(0, j)] /= w as f64;
                kn[(1, j)] /= h as f64;
            }
            let kn_inv = kn.try_inverse().with_context(|| format!("GaussianAdapter: intrinsics of view {i} are singular"))?;
            push_transposed(&mut k_inv_t, &kn_inv);
            push_transposed(&mut rot_t, &r);
            origin.extend((0..3).map(|j| (c2w[(j, 3)] * scale) as f32));
            let k2_inv = kn.fixed_view::<2, 2>(0, 0).into_owned().try_inverse().context("GaussianAdapter: singular K[:2,:2]")?;
            let m = k2_inv * nalgebra::Vector2::new(1.0 / w as f64, 1.0 / h as f64);
            mult.push((0.1 * (m[0] + m[1])) as f32);
            dscale.push(scale as f32);
            // q_c2w ⊗ q as a linear map of q = (x, y, z, w): rows give (x, y, z, w) of the product.
            let [ax, ay, az, aw] = mat_to_quat(&r);
            let left = Matrix4::new(aw, -az, ay, ax, az, aw, -ax, ay, -ay, ax, aw, az, -ax, -ay, -az, aw);
            push_transposed(&mut quat, &left);
            sh_rot.extend(sh_block_transposed(&r, self.cfg.sh_degree, d_sh));
        }
        let v = cameras.len();
        Ok(ViewTensors {
            k_inv_t: Tensor::from_vec(k_inv_t, (v, 3, 3), dev)?,
            rot_t: Tensor::from_vec(rot_t, (v, 3, 3), dev)?,
            origin: Tensor::from_vec(origin, (v, 1, 3), dev)?,
            scale_mult: Tensor::from_vec(mult, (v, 1, 1), dev)?,
            quat_left_t: Tensor::from_vec(quat, (v, 4, 4), dev)?,
            sh_rot_t: Tensor::from_vec(sh_rot, (v, d_sh, d_sh), dev)?,
            depth_scale: Tensor::from_vec(dscale, (v, 1, 1), dev)?,
        })
    }
}

/// Appends Mᵀ in candle's row-major order (nalgebra's column-major iteration of M is exactly that).
fn push_transposed<const N: usize>(out: &mut Vec<f32>, m: &nalgebra::SMatrix<f64, N, N>) {
    out.extend(m.iter().map(|&x| x as f32));
}

/// Block-diagonal SH rotation (degrees 0..=sh_degree) transposed, row-major, for `sh · Dᵀ`.
fn sh_block_transposed(c2w_rot: &Matrix3<f64>, sh_degree: usize, d_sh: usize) -> Vec<f32> {
    let mut full = vec![0f32; d_sh * d_sh];
    if sh_degree == 0 {
        full[0] = 1.0;
        return full;
    }
    let blocks = sh_rotation_matrices(c2w_rot);
    for (l, dl) in blocks.iter().enumerate().take(sh_degree + 1) {
        let off = l * l;
        for i in 0..2 * l + 1 {
            for j in 0..2 * l + 1 {
                // Dᵀ[j][i] = D[i][j]
                full[(off + j) * d_sh + off + i] = dl[(i, j)] as f32;
            }
        }
    }
    full
}

/// SH mask: 1 for degree 0, 0.1·0.25^l for degree l.
pub(crate) fn sh_mask(sh_degree: usize) -> Vec<f32> {
    (0..=sh_degree)
        .flat_map(|l| std::iter::repeat_n(if l == 0 { 1.0 } else { (0.1 * 0.25f64.powi(l as i32)) as f32 }, 2 * l + 1))
        .collect()
}

/// Pixel centres ((c+0.5)/W, (r+0.5)/H) as [H·W, 2], rows then columns.
fn pixel_centres(h: usize, w: usize, dev: &Device) -> candle_core::Result<Tensor> {
    let mut v = Vec::with_capacity(h * w * 2);
    for r in 0..h {
        let y = (r as f32 + 0.5) / h as f32;
        for c in 0..w {
            v.push((c as f32 + 0.5) / w as f32);
            v.push(y);
        }
    }
    Tensor::from_vec(v, (h * w, 2), dev)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_channel_count_of_giant() {
        assert_eq!(GaussianAdapterConfig::default().raw_channels(), 37);
        assert_eq!(sh_mask(2), vec![1.0, 0.025, 0.025, 0.025, 0.00625, 0.00625, 0.00625, 0.00625, 0.00625]);
    }
}
