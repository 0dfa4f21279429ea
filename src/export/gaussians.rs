//! 3D Gaussians as an INRIA-layout `.ply` (what 3DGS viewers open), selected like the reference's
//! `gs_ply` exporter: border Gaussians trimmed (int(8/256·H) rows, int(8/256·W) columns), Gaussians deeper
//! than each view's 0.9 depth quantile pruned, opacity as a logit, log scales. Unlike the reference (DC only) every
//! SH band the head predicts is kept: `f_rest_*` in the INRIA channel-major order (splat-wgpu's writer).
//!
//! Rotations are written as the adapter emits them; gsplat reads that array as wxyz, and so do viewers,
//! so a viewer shows what DA3's renderer showed during training (DA3_SPEC d.3 step 6).

use anyhow::{bail, Result};
use crate::geometry::quantile::quantile;
use crate::prediction::Prediction;

/// Flat indices (view, row, column order) of the Gaussians the reference exporter keeps.
pub fn selected_indices(depth: &[f32], views: usize, h: usize, w: usize, depth_quantile: f64) -> Vec<usize> {
    // The reference's slice `t:-t` is empty for t = 0 (images under 32 px); no trim is the sensible reading.
    let (th, tw) = ((8 * h) / 256, (8 * w) / 256);
    let mut keep = Vec::new();
    for v in 0..views {
        let d = &depth[v * h * w..(v + 1) * h * w];
        // torch.quantile in f32 of one view's depths; a NaN depth keeps nothing of that view
        let Ok(limit) = quantile(d, depth_quantile) else { continue };
        for r in th..h - th {
            for c in tw..w - tw {
                if d[r * w + c] <= limit {
                    keep.push(v * h * w + r * w + c);
                }
            }
        }
    }
    keep
}

pub fn to_splats(pred: &Prediction) -> Result<splat_wgpu::Gaussians> {
    let Some(g) = &pred.gaussians else {
        bail!("no Gaussians were predicted; gs_ply, spz and splat need a model with a Gaussian head (DA3-GIANT, DA3NESTED)");
    };
    let host = |t: &candle_core::Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?) };
    let (means, scales, rots, opac) = (host(&g.means)?, host(&g.scales)?, host(&g.rotations)?, host(&g.opacities)?);
    let harmonics = host(&g.harmonics)?;
    let sh = &harmonics;
    let d_sh = g.harmonics.dim(candle_core::D::Minus1)?;
    let degree = ((d_sh as f64).sqrt() as u32).saturating_sub(1);
    if splat_wgpu::types::sh_coeffs(degree) != d_sh || degree > 3 {
        bail!("the Gaussian head predicts {d_sh} SH coefficients per channel; the exports take (degree+1)^2 with degree 0-3");
    }
    let depth = host(&pred.depth)?;
    let keep = selected_indices(&depth, pred.names.len(), pred.height, pred.width, 0.9);
    let three = |v: &[f32], i: usize| [v[3 * i], v[3 * i + 1], v[3 * i + 2]];
    Ok(splat_wgpu::Gaussians {
        means: keep.iter().map(|&i| three(&means, i)).collect(),
        quats_wxyz: keep.iter().map(|&i| [rots[4 * i], rots[4 * i + 1], rots[4 * i + 2], rots[4 * i + 3]]).collect(),
        scales: keep.iter().map(|&i| three(&scales, i)).collect(),
        opacities: keep.iter().map(|&i| opac[i]).collect(),
        // colour-major harmonics [N, 3, d_sh] to coefficient-major [N·d_sh][rgb]
        sh: keep.iter().flat_map(|&i| (0..d_sh).map(move |k| [0, 1, 2].map(|c| sh[(i * 3 + c) * d_sh + k]))).collect(),
        sh_degree: degree,
    })
}

/// Rounds and clamps to a byte (NaN to 0): the quantiser of the 8-bit web formats.
pub(crate) fn to_u8(x: f32) -> u8 {
    x.round().clamp(0.0, 255.0) as u8
}

/// The unit (w, x, y, z) quaternion of `q`; identity for a zero or non-finite one.
pub(crate) fn unit_wxyz(q: [f32; 4]) -> [f32; 4] {
    let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > 0.0 && n.is_finite() { q.map(|v| v / n) } else { [1.0, 0.0, 0.0, 0.0] }
}
