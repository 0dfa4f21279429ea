//! Test-time refinement of a target camera (NoPoSplat's evaluation route): with the Gaussians frozen, the target's
//! w2c is optimised photometrically through the rasterizer's camera gradient.
//!
//! The pose is updated on its tangent: each iteration renders `w2c(ξ) = (I + [ω]×)·[R₀ | t₀] + [0 | v]` at ξ = 0
//! (first order is exact for the gradient there), takes an Adam step on ξ = (ω, v), then folds the step into the
//! pose exactly (`R₀ ← Rodrigues(ω)·R₀`, `t₀ ← Rodrigues(ω)·t₀ + v`) and resets ξ. Loss: MSE of the rendered RGB.

use anyhow::{ensure, Result};
use candle_core::{DType, Device, Tensor, Var};
use nalgebra::{Matrix4, Rotation3, Vector3};

use crate::train::optimizer::{named_gradients, AdamW, Group};
use crate::train::render_op::{Intrinsics, SplatRenderer};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineOptions {
    pub iterations: usize,
    /// Adam learning rate on the tangent (radians and scene units)
    pub lr: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self { iterations: 100, lr: 5e-3 }
    }
}

/// What refinement did: the pose and the loss before and after.
#[derive(Clone, Debug)]
pub struct Refined {
    pub w2c: Matrix4<f64>,
    pub initial_mse: f64,
    pub final_mse: f64,
}

/// The so(3) generators as rows of a [3, 9] matrix: ω·G is the row-major skew matrix [ω]×.
fn generators(dev: &Device) -> Result<Tensor> {
    #[rustfmt::skip]
    let g = [
        0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, // ω_x
        0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, // ω_y
        0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, // ω_z
    ];
    Ok(Tensor::from_vec(g.to_vec(), (3, 9), dev)?.to_dtype(DType::F32)?)
}

/// Refines `w2c` so that `gaussians` (packed, frozen) rendered with `intrinsics` match `target` [H, W, 3].
pub fn refine_pose(
    renderer: &SplatRenderer,
    gaussians: &Tensor,
    w2c: &Matrix4<f64>,
    intrinsics: Intrinsics,
    target: &Tensor,
    opts: &RefineOptions,
) -> Result<Refined> {
    let (h, w, _) = target.dims3()?;
    ensure!(renderer.width == w && renderer.height == h, "renderer is {}x{}, the target {w}x{h}", renderer.width, renderer.height);
    let dev = gaussians.device().clone();
    let gaussians = gaussians.to_dtype(DType::F32)?.detach();
    let target = target.to_device(&dev)?.to_dtype(DType::F32)?.unsqueeze(0)?;
    let gens = generators(&dev)?;
    let xi = Var::zeros(6, DType::F32, &dev)?;
    let mut opt = AdamW::new(vec![("xi".into(), xi.clone(), 0)], vec![Group { name: "pose".into(), lr: opts.lr, weight_decay: 0.0 }])?;
    let mut pose = *w2c;
    let mse_of = |pose: &Matrix4<f64>, track: bool| -> Result<(f64, Option<Tensor>)> {
        let base: Vec<f32> = (0..3).flat_map(|r| (0..4).map(move |c| (r, c))).map(|(r, c)| pose[(r, c)] as f32).collect();
        let base = Tensor::from_vec(base, (3, 4), &dev)?;
        let x = if track { xi.as_tensor().clone() } else { xi.as_tensor().detach() };
        let skew = x.narrow(0, 0, 3)?.unsqueeze(0)?.matmul(&gens)?.reshape((3, 3))?;
        let v = x.narrow(0, 3, 3)?.reshape((3, 1))?;
        let moved = (&base + skew.matmul(&base)?)?;
        let t = (moved.narrow(1, 3, 1)? + v)?;
        let cam = Tensor::cat(&[moved.narrow(1, 0, 3)?, t], 1)?.unsqueeze(0)?;
        let rendered = renderer.render(&gaussians, &cam, &[intrinsics])?.narrow(3, 0, 3)?;
        let loss = (rendered - &target)?.sqr()?.mean_all()?;
        let value = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok((value, track.then_some(loss)))
    };
    let (initial_mse, _) = mse_of(&pose, false)?;
    for _ in 0..opts.iterations {
        let (_, loss) = mse_of(&pose, true)?;
        let grads = named_gradients(&loss.expect("tracked").backward()?, &opt.params());
        opt.step(&grads, 1.0, 1.0, None)?;
        let step = xi.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let r = Rotation3::from_scaled_axis(Vector3::new(step[0], step[1], step[2]));
        let mut t = Matrix4::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        t.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(step[3], step[4], step[5]));
        pose = t * pose;
        xi.set(&Tensor::zeros(6, DType::F32, &dev)?)?;
    }
    let (final_mse, _) = mse_of(&pose, false)?;
    Ok(Refined { w2c: pose, initial_mse, final_mse })
}
