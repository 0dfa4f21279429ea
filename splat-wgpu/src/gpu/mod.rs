//! The wgpu renderer.
mod context;
mod render;

pub use context::{list_adapters, normalise_pci_bus_id, AdapterChoice, RendererConfig, ADAPTER_ENV, NO_FLOAT_ATOMICS_ENV};
pub use render::GpuForward;

use crate::types::{Camera, Gaussians, Gradients, OutputGrads, RenderOptions, RenderOutput};
use anyhow::Result;

/// A headless GPU renderer (any wgpu backend; Mesa's lavapipe on CPU-only machines).
pub struct Renderer {
    ctx: context::Context,
}

impl Renderer {
    /// Picks an adapter (`SPLAT_WGPU_ADAPTER`: `#N`, `pci:ID` or a substring of its name or backend; else the best) and
    /// builds the pipelines. Fails with an installation hint when there is no adapter.
    pub fn new() -> Result<Self> {
        Self::with_config(&RendererConfig::default())
    }

    pub fn with_config(cfg: &RendererConfig) -> Result<Self> {
        Ok(Self { ctx: context::Context::new(cfg)? })
    }

    /// "name (backend)" of the adapter in use.
    pub fn adapter_name(&self) -> String {
        format!("{} ({:?}, {:?})", self.ctx.info.name, self.ctx.info.backend, self.ctx.info.device_type)
    }

    /// The adapter's PCI bus id (`DOMAIN:BUS:DEVICE.FUNCTION`), empty where the driver gives none (lavapipe).
    pub fn pci_bus_id(&self) -> String {
        self.ctx.info.device_pci_bus_id.clone()
    }

    /// Whether the device was given native float atomics. The backward no longer uses float atomics (it writes
    /// per-intersection gradients and sums them per Gaussian in a fixed order, so it is bit-deterministic).
    pub fn native_float_atomics(&self) -> bool {
        self.ctx.native_float_atomics
    }

    /// Storage buffers allocated so far: a render of the same sizes as the previous one reuses all of its
    /// fixed-size buffers (parameters, projections, images, gradients) instead of allocating them.
    pub fn buffer_allocations(&self) -> u64 {
        self.ctx.buffer_allocations()
    }

    /// (band passes, Gaussian upload chunks, tile intersections) of the latest render.
    pub fn last_stats(&self) -> (u32, u32, u64) {
        *self.ctx.last_stats.lock().unwrap()
    }

    /// The projection stage alone (means2d, conics, opacities, colours, depths, radii per Gaussian), read
    /// back from the GPU; culled Gaussians have `valid == false`.
    pub fn project(&self, g: &Gaussians, cam: &Camera, opts: &RenderOptions) -> Result<Vec<crate::cpu::project::Projected<f32>>> {
        self.ctx.project_only(g, cam, opts)
    }

    pub fn render(&self, g: &Gaussians, cam: &Camera, opts: &RenderOptions) -> Result<RenderOutput> {
        Ok(self.ctx.run(g, cam, opts, None)?.0)
    }

    /// Renders and keeps on the device what [`Renderer::backward`] needs, so a later backward (once the loss's
    /// gradient is known) does not run the forward again.
    pub fn render_keep(&self, g: &Gaussians, cam: &Camera, opts: &RenderOptions) -> Result<(RenderOutput, GpuForward)> {
        let (out, kept) = self.ctx.forward(g, cam, opts, true)?;
        Ok((out, kept.expect("kept state requested")))
    }

    /// Back-propagates `grad_out` through a kept forward.
    pub fn backward(&self, kept: &GpuForward, grad_out: &OutputGrads) -> Result<Gradients> {
        self.ctx.backward(kept, grad_out)
    }

    /// Renders and back-propagates `grad_out` (the gradient of a scalar loss with respect to the outputs).
    pub fn render_backward(&self, g: &Gaussians, cam: &Camera, opts: &RenderOptions, grad_out: &OutputGrads) -> Result<(RenderOutput, Gradients)> {
        let (out, grads) = self.ctx.run(g, cam, opts, Some(grad_out))?;
        Ok((out, grads.expect("backward requested")))
    }
}
