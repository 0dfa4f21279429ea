//! The loss terms of the paper (§3.2 and the appendix "More details on loss function"):
//! `L = L_rgb + λ_cam·L_cam + λ_ray·L_ray`, `L_rgb = λ_mse·MSE + λ_lpips·LPIPS`, `L_cam` = Huber on the pose
//! encoding, `L_ray = MSE(origins) + MSE(directions)`. All are means, so their scale does not depend on the number of
//! views or pixels.

use anyhow::{ensure, Result};
use candle_core::{Tensor, D};

/// Huber threshold of the camera loss (torch's `huber_loss` default δ = 1).
pub const HUBER_DELTA: f64 = 1.0;

/// The paper's weights (appendix): λ_cam = 0.5, λ_ray = 1.0; MSE and LPIPS weighted 1.0 and 0.05 (the LPIPS weight of
/// pixelSplat / MVSplat / NoPoSplat, whose RGB loss this is).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossWeights {
    pub mse: f64,
    pub lpips: f64,
    pub cam: f64,
    pub ray: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { mse: 1.0, lpips: 0.05, cam: 0.5, ray: 1.0 }
    }
}

/// Mean squared error over all elements.
pub fn mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    ensure!(pred.dims() == target.dims(), "MSE of {:?} against {:?}", pred.dims(), target.dims());
    Ok((pred - target)?.sqr()?.mean_all()?)
}

/// Mean Huber loss: ½x² for |x| ≤ δ, δ(|x| − ½δ) beyond (written with `minimum` so it is differentiable everywhere).
pub fn huber(pred: &Tensor, target: &Tensor, delta: f64) -> Result<Tensor> {
    ensure!(pred.dims() == target.dims(), "Huber of {:?} against {:?}", pred.dims(), target.dims());
    let a = (pred - target)?.abs()?;
    let quad = a.minimum(delta)?;
    let lin = (&a - &quad)?;
    Ok(((quad.sqr()? * 0.5)? + (lin * delta)?)?.mean_all()?)
}

/// Camera loss: Huber between predicted and true pose encodings `[V, 9]` (t, q_xyzw, fov_h, fov_w), with each true
/// quaternion's sign chosen to agree with the prediction (q and −q are the same rotation).
pub fn camera_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let (v, k) = pred.dims2()?;
    ensure!(k == 9 && target.dims() == [v, 9], "camera loss needs [V, 9] encodings, got {:?} and {:?}", pred.dims(), target.dims());
    // on the tensors' device (no host round trip): +1 where the quaternions agree (dot >= 0), else -1; a constant
    let dot = (pred.narrow(1, 3, 4)? * target.narrow(1, 3, 4)?)?.sum_keepdim(1)?.detach();
    let q_sign = (dot.ge(0f64)?.to_dtype(pred.dtype())? * 2.0)?.affine(1.0, -1.0)?;
    let ones = |n: usize| Tensor::ones((v, n), pred.dtype(), pred.device());
    let sign = Tensor::cat(&[ones(3)?, q_sign.broadcast_as((v, 4))?.contiguous()?, ones(2)?], 1)?;
    huber(pred, &(target * sign)?, HUBER_DELTA)
}

/// Ray loss (appendix): mean over pixels of ‖o − ô‖² plus mean of ‖d − d̂‖², for ray maps `[V, h, w, 6]`.
pub fn ray_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    ensure!(pred.dims() == target.dims() && pred.dim(D::Minus1)? == 6, "ray loss of {:?} against {:?}", pred.dims(), target.dims());
    let per_pixel = |off: usize| -> Result<Tensor> {
        Ok((pred.narrow(D::Minus1, off, 3)? - target.narrow(D::Minus1, off, 3)?)?.sqr()?.sum(D::Minus1)?.mean_all()?)
    };
    Ok((per_pixel(3)? + per_pixel(0)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn huber_values_and_gradient() {
        let dev = Device::Cpu;
        let p = Tensor::new(&[0.5f64, -3.0, 1.0], &dev).unwrap();
        let t = Tensor::zeros(3, candle_core::DType::F64, &dev).unwrap();
        // 0.125, 2.5, 0.5 -> mean
        let l = huber(&p, &t, 1.0).unwrap().to_scalar::<f64>().unwrap();
        assert!((l - (0.125 + 2.5 + 0.5) / 3.0).abs() < 1e-12);
        let v = Var::from_tensor(&p).unwrap();
        let g = huber(v.as_tensor(), &t, 1.0).unwrap().backward().unwrap().get(v.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        let expected = [0.5 / 3.0, -1.0 / 3.0, 1.0 / 3.0];
        for (a, b) in g.iter().zip(expected) {
            assert!((a - b).abs() < 1e-12, "{g:?}");
        }
    }

    #[test]
    fn camera_loss_folds_the_quaternion_sign() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[0.1f64, 0.2, 0.3, 0.1, 0.2, 0.3, 0.9, 1.0, 1.1]], &dev).unwrap();
        let mut flipped = a.to_vec2::<f64>().unwrap();
        for q in &mut flipped[0][3..7] {
            *q = -*q;
        }
        let b = Tensor::new(flipped, &dev).unwrap();
        assert!(camera_loss(&a, &b).unwrap().to_scalar::<f64>().unwrap() < 1e-15);
        assert!(huber(&a, &b, 1.0).unwrap().to_scalar::<f64>().unwrap() > 0.1);
    }

    #[test]
    fn ray_loss_sums_components_and_averages_pixels() {
        let dev = Device::Cpu;
        let p = Tensor::zeros((1, 2, 2, 6), candle_core::DType::F64, &dev).unwrap();
        let t = Tensor::ones((1, 2, 2, 6), candle_core::DType::F64, &dev).unwrap();
        assert!((ray_loss(&p, &t).unwrap().to_scalar::<f64>().unwrap() - 6.0).abs() < 1e-12);
    }
}
