//! Plain-Rust reference renderer: the oracle of the GPU tests and a fallback without an adapter.
//! Generic over f32 (mirrors the GPU's decisions) and f64 (finite-difference checks).
pub mod project;
pub mod raster;

use crate::real::Real;
use crate::types::{CameraOf, GaussiansOf, GradientsOf, OutputGradsOf, RenderOptions, RenderOutputOf};
use anyhow::Result;
use project::{CamConsts, CamGrad, Projected, ProjectedGrad};

/// Projects every Gaussian (culled ones have `valid == false`).
pub fn project_all<T: Real>(g: &GaussiansOf<T>, cam: &CameraOf<T>, o: &RenderOptions) -> Result<Vec<Projected<T>>> {
    g.validate()?;
    cam.validate()?;
    o.validate()?;
    let c = CamConsts::new(cam, o);
    Ok((0..g.len()).map(|i| project::project(g, i, &c, o)).collect())
}

pub fn render<T: Real>(g: &GaussiansOf<T>, cam: &CameraOf<T>, o: &RenderOptions) -> Result<RenderOutputOf<T>> {
    let proj = project_all(g, cam, o)?;
    let bins = raster::bin(&proj, cam.width, cam.height, o);
    Ok(raster::composite(&proj, &bins, cam.width, cam.height, o).0)
}

/// Forward and backward: the rendered images and the gradients of `sum(grad_out * outputs)`.
pub fn render_backward<T: Real>(
    g: &GaussiansOf<T>,
    cam: &CameraOf<T>,
    o: &RenderOptions,
    grad_out: &OutputGradsOf<T>,
) -> Result<(RenderOutputOf<T>, GradientsOf<T>)> {
    let proj = project_all(g, cam, o)?;
    grad_out.validate((cam.width * cam.height) as usize)?;
    let bins = raster::bin(&proj, cam.width, cam.height, o);
    let (out, st) = raster::composite(&proj, &bins, cam.width, cam.height, o);
    let mut gp = vec![ProjectedGrad::default(); g.len()];
    raster::composite_vjp(&proj, &bins, &st, cam.width, cam.height, o, grad_out, &mut gp);
    let c = CamConsts::new(cam, o);
    let k = g.num_sh();
    let mut grads = GradientsOf::zeros(g.len(), k);
    let mut cg = CamGrad { w: [[T::zero(); 3]; 3], t: [T::zero(); 3] };
    for i in 0..g.len() {
        if !proj[i].valid {
            continue;
        }
        let (sh_lo, sh_hi) = (i * k, (i + 1) * k);
        project::project_vjp(
            g,
            i,
            &c,
            o,
            &gp[i],
            &mut grads.means[i],
            &mut grads.quats_wxyz[i],
            &mut grads.scales[i],
            &mut grads.opacities[i],
            &mut grads.sh[sh_lo..sh_hi],
            &mut cg,
        );
    }
    for a in 0..3 {
        for b in 0..3 {
            grads.w2c[a][b] = cg.w[a][b];
        }
        grads.w2c[a][3] = cg.t[a];
    }
    Ok((out, grads))
}
