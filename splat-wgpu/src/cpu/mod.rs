//! Plain-Rust reference renderer: the oracle of the GPU tests and a fallback without an adapter.
//! Generic over f32 (mirrors the GPU's decisions) and f64 (finite-difference checks).
pub mod project;
pub mod raster;

use crate::real::Real;
use crate::types::{CameraOf, GaussiansOf, GradientsOf, OutputGradsOf, RenderOptions, RenderOutputOf};
use anyhow::Result;
use rayon::prelude::*;
use project::{CamConsts, CamGrad, Projected, ProjectedGrad};

/// Projects every Gaussian (culled ones have `valid == false`).
pub fn project_all<T: Real>(g: &GaussiansOf<T>, cam: &CameraOf<T>, o: &RenderOptions) -> Result<Vec<Projected<T>>> {
    g.validate()?;
    cam.validate()?;
    o.validate()?;
    let c = CamConsts::new(cam, o);
    Ok((0..g.len()).into_par_iter().with_min_len(raster::GAUSSIANS_PER_TASK).map(|i| project::project(g, i, &c, o)).collect())
}

pub fn render<T: Real>(g: &GaussiansOf<T>, cam: &CameraOf<T>, o: &RenderOptions) -> Result<RenderOutputOf<T>> {
    let proj = project_all(g, cam, o)?;
    let bins = raster::bin(&proj, cam.width, cam.height, o);
    Ok(raster::composite(&proj, &bins, cam.width, cam.height, o).0)
}

/// What a forward keeps so that its backward does not run it again: projections, tile lists, per-pixel state.
pub struct ForwardState<T> {
    proj: Vec<Projected<T>>,
    bins: raster::Bins,
    pixels: raster::PixelState<T>,
}

/// Forward pass that also returns the state [`backward`] needs.
pub fn render_keep<T: Real>(g: &GaussiansOf<T>, cam: &CameraOf<T>, o: &RenderOptions) -> Result<(RenderOutputOf<T>, ForwardState<T>)> {
    let proj = project_all(g, cam, o)?;
    let bins = raster::bin(&proj, cam.width, cam.height, o);
    let (out, pixels) = raster::composite(&proj, &bins, cam.width, cam.height, o);
    Ok((out, ForwardState { proj, bins, pixels }))
}

/// Gradients of `sum(grad_out * outputs)` from a kept forward state (same Gaussians, camera and options).
pub fn backward<T: Real>(
    g: &GaussiansOf<T>,
    cam: &CameraOf<T>,
    o: &RenderOptions,
    state: &ForwardState<T>,
    grad_out: &OutputGradsOf<T>,
) -> Result<GradientsOf<T>> {
    grad_out.validate((cam.width * cam.height) as usize)?;
    anyhow::ensure!(state.proj.len() == g.len(), "backward: the forward state holds {} Gaussians, got {}", state.proj.len(), g.len());
    let proj = &state.proj;
    let mut gp = vec![ProjectedGrad::default(); g.len()];
    raster::composite_vjp(proj, &state.bins, &state.pixels, cam.width, cam.height, o, grad_out, &mut gp);
    let c = CamConsts::new(cam, o);
    let k = g.num_sh();
    let mut grads = GradientsOf::zeros(g.len(), k);
    // Fixed chunks of Gaussians, each with its own camera accumulator, summed in chunk order: the camera
    // gradient does not depend on the number of threads.
    let n = raster::GAUSSIANS_PER_TASK;
    let chunk_grads: Vec<CamGrad<T>> = grads
        .means
        .par_chunks_mut(n)
        .zip(grads.quats_wxyz.par_chunks_mut(n))
        .zip(grads.scales.par_chunks_mut(n))
        .zip(grads.opacities.par_chunks_mut(n))
        .zip(grads.sh.par_chunks_mut(n * k))
        .enumerate()
        .map(|(ci, ((((means, quats), scales), opacities), sh))| {
            let mut cg = CamGrad { w: [[T::zero(); 3]; 3], t: [T::zero(); 3] };
            for l in 0..means.len() {
                let i = ci * n + l;
                if !proj[i].valid {
                    continue;
                }
                project::project_vjp(g, i, &c, o, &gp[i], &mut means[l], &mut quats[l], &mut scales[l], &mut opacities[l], &mut sh[l * k..(l + 1) * k], &mut cg);
            }
            cg
        })
        .collect();
    let mut cg = CamGrad { w: [[T::zero(); 3]; 3], t: [T::zero(); 3] };
    for part in &chunk_grads {
        for a in 0..3 {
            for b in 0..3 {
                cg.w[a][b] += part.w[a][b];
            }
            cg.t[a] += part.t[a];
        }
    }
    for a in 0..3 {
        for b in 0..3 {
            grads.w2c[a][b] = cg.w[a][b];
        }
        grads.w2c[a][3] = cg.t[a];
    }
    Ok(grads)
}

/// Forward and backward: the rendered images and the gradients of `sum(grad_out * outputs)`.
pub fn render_backward<T: Real>(
    g: &GaussiansOf<T>,
    cam: &CameraOf<T>,
    o: &RenderOptions,
    grad_out: &OutputGradsOf<T>,
) -> Result<(RenderOutputOf<T>, GradientsOf<T>)> {
    let (out, state) = render_keep(g, cam, o)?;
    let grads = backward(g, cam, o, &state, grad_out)?;
    Ok((out, grads))
}
