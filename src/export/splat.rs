//! antimatter15's `.splat` (the antimatter15 / gsplat.js web viewers, SuperSplat): no header, 32 bytes per
//! Gaussian: position 3 × f32, linear scale 3 × f32, RGBA 4 × u8 (rgb = 0.5 + C0·f_dc, a = opacity, each ·255
//! rounded and clamped), quaternion 4 × u8 in (w, x, y, z) order (q/|q|·128 + 128, clamped). Little-endian.
//! The format has DC colour only. Axes are those of gaussians.ply (the OpenCV world): viewers read a `.splat`
//! in the same frame as a 3DGS ply. The Gaussians keep gaussians.ply's order (viewers depth-sort themselves).
//!
//! Quantisation: positions and scales exact (f32); rgb and alpha 0.5/255 inside [0, 1]; quaternion components
//! 1/128 before renormalising.

use anyhow::{ensure, Result};
use splat_wgpu::{Gaussians, SH_C0};

use super::gaussians::{to_u8, unit_wxyz};

const RECORD: usize = 32;

/// Encodes Gaussians (activated opacities, linear scales, wxyz quaternions) as `.splat` records.
pub fn to_splat_bytes(g: &Gaussians) -> Result<Vec<u8>> {
    g.validate()?;
    let k = g.num_sh();
    let mut out = Vec::with_capacity(g.len() * RECORD);
    for i in 0..g.len() {
        for v in g.means[i].iter().chain(&g.scales[i]) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend(g.sh[i * k].map(|dc| to_u8((0.5 + SH_C0 as f32 * dc) * 255.0)));
        out.push(to_u8(g.opacities[i] * 255.0));
        out.extend(unit_wxyz(g.quats_wxyz[i]).map(|v| to_u8(v * 128.0 + 128.0)));
    }
    Ok(out)
}

/// Decodes `.splat` records (the inverse of [`to_splat_bytes`], SH degree 0). `name` is named in errors.
pub fn parse_splat(bytes: &[u8], name: &str) -> Result<Gaussians> {
    ensure!(bytes.len() % RECORD == 0, "{name}: {} bytes is not a whole number of 32-byte .splat records", bytes.len());
    let mut g = Gaussians::default();
    for r in bytes.chunks_exact(RECORD) {
        let f = |i: usize| f32::from_le_bytes([r[4 * i], r[4 * i + 1], r[4 * i + 2], r[4 * i + 3]]);
        g.means.push([f(0), f(1), f(2)]);
        g.scales.push([f(3), f(4), f(5)]);
        g.sh.push([0, 1, 2].map(|c| (r[24 + c] as f32 / 255.0 - 0.5) / SH_C0 as f32));
        g.opacities.push(r[27] as f32 / 255.0);
        g.quats_wxyz.push(unit_wxyz([0, 1, 2, 3].map(|c| (r[28 + c] as f32 - 128.0) / 128.0)));
    }
    Ok(g)
}
