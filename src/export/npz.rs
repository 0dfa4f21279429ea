//! `results.npz`: float32 depth/conf/extrinsics/intrinsics/ray/ray_conf/sky and uint8 image, as numpy reads them,
//! and, when Gaussians were predicted, every one of them as float32 `gaussians_{means,scales,rotations,harmonics,
//! opacities}`.

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use std::path::Path;

use super::write_atomically;
use crate::prediction::{Gaussians, Prediction};

fn f32_tensor(rows: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Ok(Tensor::from_vec(rows, shape, &Device::Cpu)?)
}

/// nalgebra stores column-major; numpy wants row-major.
fn row_major(col_major: &[f64], rows: usize, cols: usize) -> Vec<f32> {
    (0..rows).flat_map(|r| (0..cols).map(move |c| col_major[c * rows + r] as f32)).collect()
}

/// Every Gaussian, unpruned (gaussians.ply trims the borders and the deepest 10 %), without the batch axis of 1:
/// means [N, 3], scales [N, 3], rotations [N, 4], harmonics [N, 3, d_sh] (colour-major), opacities [N].
fn push_gaussians(arrays: &mut Vec<(&str, Tensor)>, g: &Gaussians) -> Result<()> {
    ensure!(g.means.dim(0)? == 1, "results.npz takes one batch of Gaussians, got {:?}", g.means.dims());
    let n = g.means.dim(1)?;
    let d_sh = g.harmonics.dim(3)?;
    let host = |t: Tensor| -> Result<Tensor> { Ok(t.to_dtype(DType::F32)?.to_device(&Device::Cpu)?) };
    arrays.push(("gaussians_means", host(g.means.reshape((n, 3))?)?));
    arrays.push(("gaussians_scales", host(g.scales.reshape((n, 3))?)?));
    arrays.push(("gaussians_rotations", host(g.rotations.reshape((n, 4))?)?));
    arrays.push(("gaussians_harmonics", host(g.harmonics.reshape((n, 3, d_sh))?)?));
    arrays.push(("gaussians_opacities", host(g.opacities.reshape(n)?)?));
    Ok(())
}

pub fn write_npz(pred: &Prediction, dest: &Path) -> Result<()> {
    let n = pred.names.len();
    let (h, w) = (pred.height, pred.width);
    let mut arrays: Vec<(&str, Tensor)> = vec![
        ("depth", pred.depth.to_dtype(DType::F32)?),
        ("conf", pred.conf.to_dtype(DType::F32)?),
    ];
    if let Some(ext) = &pred.extrinsics {
        let flat = ext.iter().flat_map(|m| row_major(m.as_slice(), 3, 4)).collect();
        arrays.push(("extrinsics", f32_tensor(flat, &[n, 3, 4])?));
    }
    if let Some(k) = &pred.intrinsics {
        let flat = k.iter().flat_map(|m| row_major(m.as_slice(), 3, 3)).collect();
        arrays.push(("intrinsics", f32_tensor(flat, &[n, 3, 3])?));
    }
    let pixels: Vec<u8> = pred.images.iter().flat_map(|im| im.as_raw().iter().copied()).collect();
    arrays.push(("image", Tensor::from_vec(pixels, (n, h, w, 3), &Device::Cpu)?));
    if let (Some(ray), Some(rc)) = (&pred.ray, &pred.ray_conf) {
        arrays.push(("ray", ray.to_dtype(DType::F32)?));
        arrays.push(("ray_conf", rc.to_dtype(DType::F32)?));
    }
    if let Some(sky) = &pred.sky {
        arrays.push(("sky", sky.to_dtype(DType::F32)?));
    }
    if let Some(g) = &pred.gaussians {
        push_gaussians(&mut arrays, g)?;
    }
    write_atomically(dest, |tmp| {
        let refs: Vec<(&str, &Tensor)> = arrays.iter().map(|(k, t)| (*k, t)).collect();
        Tensor::write_npz(&refs, tmp).context("npz encoding failed")
    })
}
