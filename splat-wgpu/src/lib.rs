//! splat-wgpu: a differentiable tile-based 3D Gaussian rasterizer in WGSL compute shaders (wgpu), with a
//! plain-Rust reference implementation of the same maths.
//!
//! Conventions (gsplat's): OpenCV camera axes, pixel centres at +0.5, `w2c` row-major; Gaussians with
//! linear scales, activated opacities, unnormalised wxyz quaternions and SH coefficients `[N, K, 3]`.
// `!(a > b)` is deliberate throughout: it is true for NaN, which must cull. Index loops mirror the maths.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod cpu;
pub mod gpu;
pub mod math;
pub mod ply;
pub mod real;
pub mod sh;
pub mod types;

pub use real::Real;
pub use gpu::{list_adapters, normalise_pci_bus_id, AdapterChoice, GpuForward, Renderer, RendererConfig};
pub use types::*;
