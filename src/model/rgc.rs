//! The Raymap-Guided Coupling Gaussians (paper §3.1): centres lifted from the predicted rays and depth
//! (`lifting`), attributes from the Gaussian head fed with the backbone's latent tokens:
//! opacity `σ(f_α)`, scale `exp(f_s)` in units of the pixel footprint `D·δ` (δ measured on the ray field), rotation
//! `normalize(f_q + [1, 0, 0, 0])` in (w, x, y, z) order, colour as SH of `sh_degree` with the higher bands damped
//! like DA3's adapter, and, for fresh heads, the pixel's own colour as the DC base (`colour_residual`).
//!
//! Every attribute is world-space already: the centre comes from world rays, and rotation and SH are predicted in the
//! world (reference-view) frame directly, so no camera estimate sits between the head and the rendered image.

use anyhow::{ensure, Context, Result};
use candle_core::{Tensor, D};

use super::dpt::GsDptOutput;
use super::gs_adapter::{sh_mask, Gaussians};
use super::lifting::{lift, pixel_footprint, upsample_rays};
use crate::config::RgcConfig;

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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn cfg(sh_degree: usize, colour_residual: bool) -> RgcConfig {
        RgcConfig { sh_degree, colour_residual, skip_channels: 0 }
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
        let ray = crate::model::lifting::rays_from_cameras(&e, &k, h, w, h, w).unwrap();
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
}
