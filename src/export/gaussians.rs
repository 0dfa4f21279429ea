//! 3D Gaussians as an INRIA-layout `.ply` (what 3DGS viewers open), selected like the reference's
//! `gs_ply` exporter: border Gaussians trimmed (int(8/256·H) rows, int(8/256·W) columns), Gaussians deeper
//! than each view's 0.9 depth quantile pruned, SH DC band only, opacity as a logit, log scales.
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
        bail!("no Gaussians were predicted; gs_ply needs a model with a Gaussian head (DA3-GIANT, DA3NESTED)");
    };
    let host = |t: &candle_core::Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?) };
    let (means, scales, rots, opac) = (host(&g.means)?, host(&g.scales)?, host(&g.rotations)?, host(&g.opacities)?);
    let harmonics = host(&g.harmonics)?;
    let d_sh = g.harmonics.dim(candle_core::D::Minus1)?;
    let depth = host(&pred.depth)?;
    let keep = selected_indices(&depth, pred.names.len(), pred.height, pred.width, 0.9);
    let three = |v: &[f32], i: usize| [v[3 * i], v[3 * i + 1], v[3 * i + 2]];
    Ok(splat_wgpu::Gaussians {
        means: keep.iter().map(|&i| three(&means, i)).collect(),
        quats_wxyz: keep.iter().map(|&i| [rots[4 * i], rots[4 * i + 1], rots[4 * i + 2], rots[4 * i + 3]]).collect(),
        scales: keep.iter().map(|&i| three(&scales, i)).collect(),
        opacities: keep.iter().map(|&i| opac[i]).collect(),
        // DC band only, colour-major harmonics [N, 3, d_sh]
        sh: keep.iter().map(|&i| [0, 1, 2].map(|c| harmonics[(i * 3 + c) * d_sh])).collect(),
        sh_degree: 0,
    })
}
