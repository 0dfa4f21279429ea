//! `results.npz`: float32 depth/conf/extrinsics/intrinsics/ray/ray_conf and uint8 image, as numpy reads them.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use std::path::Path;

use super::write_atomically;
use crate::prediction::Prediction;

fn f32_tensor(rows: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Ok(Tensor::from_vec(rows, shape, &Device::Cpu)?)
}

/// nalgebra stores column-major; numpy wants row-major.
fn row_major(col_major: &[f64], rows: usize, cols: usize) -> Vec<f32> {
    (0..rows).flat_map(|r| (0..cols).map(move |c| col_major[c * rows + r] as f32)).collect()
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
    write_atomically(dest, |tmp| {
        let refs: Vec<(&str, &Tensor)> = arrays.iter().map(|(k, t)| (*k, t)).collect();
        Tensor::write_npz(&refs, tmp).context("npz encoding failed")
    })
}
