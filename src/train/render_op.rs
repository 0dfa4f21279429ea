//! The differentiable rendering op: splat-wgpu's forward and backward as a candle op (a device-generic
//! [`custom_grad`](crate::model::custom_grad) pass-through), so a loss on rendered pixels back-propagates with
//! `loss.backward()` into the Gaussians and the cameras, from tensors on any device: the inputs are copied to the
//! host once per forward, the image and the gradients back to the inputs' device.
//!
//! Inputs: the Gaussians packed as `[N, 11 + 3K]` (mean 3, quaternion wxyz 4, linear scale 3, activated opacity 1,
//! SH [K, 3] coefficient-major) and the cameras' world-to-camera matrices `[V, 3, 4]`. Intrinsics and the image size
//! are plain numbers of the op (no gradient is computed for them, so they are not tensor inputs that could silently
//! lose one). Output `[V, H, W, 5]`: RGB, alpha and the alpha-weighted depth `Σ zᵢαᵢTᵢ`.
//!
//! Backends: the CPU reference in f64 (the oracle) or f32, and the wgpu renderer (pipelines built once per
//! `Renderer`, storage buffers pooled across steps). Each keeps its forward state (projections, tile lists, pixel
//! state; on the device for the GPU) until the backward, which therefore never re-runs the forward.
//! splat-wgpu knows nothing of candle: this file is the whole bridge.

use std::sync::{Arc, Mutex};

use anyhow::{ensure, Result};
use candle_core::{DType, Tensor};
use rayon::prelude::*;
use splat_wgpu::cpu::ForwardState;
use crate::model::custom_grad::with_backward2;
use splat_wgpu::{CameraOf, GaussiansOf, OutputGradsOf, Real, RenderOptions, Renderer};

/// Output channels per pixel: r, g, b, alpha, alpha-weighted depth.
pub const RENDER_CHANNELS: usize = 5;

/// Where the rasterizer runs.
#[derive(Clone)]
pub enum RasterBackend {
    /// splat-wgpu's CPU reference in f64 whatever the tensors' dtype (the gradient oracle).
    CpuF64,
    /// The CPU reference in f32 (mirrors the GPU's decisions).
    CpuF32,
    /// The wgpu renderer (f32), shared across steps: pipelines are built once.
    Gpu(Arc<Renderer>),
}

impl std::fmt::Debug for RasterBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RasterBackend::CpuF64 => write!(f, "cpu-f64"),
            RasterBackend::CpuF32 => write!(f, "cpu-f32"),
            RasterBackend::Gpu(r) => write!(f, "gpu ({})", r.adapter_name()),
        }
    }
}

/// Pinhole intrinsics of one view in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// A rasterizer bound to an image size and rendering rules.
#[derive(Clone, Debug)]
pub struct SplatRenderer {
    pub backend: RasterBackend,
    pub options: RenderOptions,
    pub width: usize,
    pub height: usize,
}

/// Width of one packed Gaussian row for `k` SH coefficients.
pub fn packed_width(k: usize) -> usize {
    11 + 3 * k
}

/// Packs Gaussians given as `means` [N, 3], `quats_wxyz` [N, 4], `scales` [N, 3], `opacities` [N],
/// `sh` [N, K, 3] into the op's `[N, 11 + 3K]` (differentiable: a concatenation).
pub fn pack_gaussians(means: &Tensor, quats_wxyz: &Tensor, scales: &Tensor, opacities: &Tensor, sh: &Tensor) -> Result<Tensor> {
    let n = means.dim(0)?;
    let k = sh.dim(1)?;
    ensure!(sh.dims() == [n, k, 3], "SH must be [N, K, 3], got {:?}", sh.dims());
    ensure!(quats_wxyz.dims() == [n, 4] && scales.dims() == [n, 3] && opacities.dims() == [n], "Gaussian attribute shapes disagree");
    Ok(Tensor::cat(&[means, quats_wxyz, scales, &opacities.unsqueeze(1)?, &sh.reshape((n, 3 * k))?], 1)?)
}

/// [`pack_gaussians`] of a prediction's Gaussians (`[1, N, ...]`, harmonics `[1, N, 3, K]`) with every SH band,
/// in f32: the one packing evaluation and the ground-truth replay render from.
pub fn pack_prediction_gaussians(g: &crate::prediction::Gaussians) -> Result<Tensor> {
    let n = g.means.dim(1)?;
    let f32_ = |t: &Tensor| t.to_dtype(DType::F32);
    pack_gaussians(
        &f32_(&g.means.squeeze(0)?)?,
        &f32_(&g.rotations.squeeze(0)?)?,
        &f32_(&g.scales.squeeze(0)?)?,
        &f32_(&g.opacities.reshape(n)?)?,
        &f32_(&g.harmonics.squeeze(0)?.transpose(1, 2)?.contiguous()?)?,
    )
}

impl SplatRenderer {
    /// Renders the packed Gaussians `[N, 11 + 3K]` from every camera (`w2c` [V, 3, 4], one `Intrinsics` each):
    /// `[V, H, W, 5]`, differentiable in both tensor inputs.
    pub fn render(&self, gaussians: &Tensor, w2c: &Tensor, intrinsics: &[Intrinsics]) -> Result<Tensor> {
        let (_, width) = gaussians.dims2()?;
        ensure!(width >= 11 && (width - 11) % 3 == 0, "packed Gaussians have {width} columns, expected 11 + 3K");
        let k = (width - 11) / 3;
        let sh_degree = match k {
            1 => 0,
            4 => 1,
            9 => 2,
            16 => 3,
            _ => anyhow::bail!("{k} SH coefficients per colour is no SH degree in 0..=3"),
        };
        let v = w2c.dim(0)?;
        ensure!(w2c.dims() == [v, 3, 4], "w2c must be [V, 3, 4], got {:?}", w2c.dims());
        ensure!(intrinsics.len() == v, "{} intrinsics for {v} cameras", intrinsics.len());
        ensure!(gaussians.dtype() == w2c.dtype(), "Gaussians ({:?}) and cameras ({:?}) differ in dtype", gaussians.dtype(), w2c.dtype());
        ensure!(self.width > 0 && self.height > 0, "empty render size");
        self.options.validate()?;
        let op = Arc::new(RenderOp { cfg: self.clone(), intrinsics: intrinsics.to_vec(), sh_degree, state: Mutex::new(None) });
        // The bridge: both inputs come to the host once (from any device), the rasterizer runs on its own backend,
        // and the image goes back to the inputs' device; the backward brings the image gradient over the same way.
        let (gaussians, w2c) = (gaussians.contiguous()?, w2c.contiguous()?);
        let packed = host_f64(&gaussians)?;
        let cams = host_f64(&w2c)?;
        let image = op.forward(packed, cams).map_err(msg)?;
        let shape = (v, self.height, self.width, RENDER_CHANNELS);
        let value = to_device(image, shape, gaussians.dtype(), gaussians.device())?;
        let backward = move |g: &Tensor, c: &Tensor, grad: &Tensor| op.backward(g, c, grad);
        Ok(with_backward2("splat-render", &gaussians, &w2c, value, Box::new(backward))?)
    }
}

/// Forward state kept between the op's forward and backward.
enum Kept {
    F64(Vec<ForwardState<f64>>),
    F32(Vec<ForwardState<f32>>),
    /// Device-side state of each view's forward.
    Gpu(Vec<splat_wgpu::GpuForward>),
}

struct RenderOp {
    cfg: SplatRenderer,
    intrinsics: Vec<Intrinsics>,
    sh_degree: u32,
    /// the forward's rasterizer state and its host copies of the packed Gaussians and the w2c matrices
    state: Mutex<Option<(Kept, Vec<f64>, Vec<f64>)>>,
}

/// A tensor's values on the host in f64: the one device-to-host copy of each rasterizer input, made in the
/// tensor's own dtype (an f32 tensor moves 4 bytes a value) and widened on the host.
fn host_f64(t: &Tensor) -> candle_core::Result<Vec<f64>> {
    let flat = t.detach().flatten_all()?;
    match t.dtype() {
        DType::F64 => flat.to_vec1::<f64>(),
        DType::F32 => Ok(flat.to_vec1::<f32>()?.into_iter().map(f64::from).collect()),
        dt => candle_core::bail!("render op: f32 or f64 inputs only, got {dt:?}"),
    }
}

/// Host values as a tensor of `dtype` on `device`: narrowed on the host, so the host-to-device copy moves the
/// tensor's own width.
fn to_device<S: Into<candle_core::Shape>>(values: Vec<f64>, shape: S, dtype: DType, device: &candle_core::Device) -> candle_core::Result<Tensor> {
    match dtype {
        DType::F32 => Tensor::from_vec(values.into_iter().map(|v| v as f32).collect::<Vec<f32>>(), shape, device),
        _ => Tensor::from_vec(values, shape, device)?.to_dtype(dtype),
    }
}

fn unpack<T: Real>(p: &[f64], sh_degree: u32) -> GaussiansOf<T> {
    let k = splat_wgpu::sh_coeffs(sh_degree);
    let width = packed_width(k);
    let c = T::from_f64;
    let rows = p.chunks_exact(width);
    GaussiansOf {
        means: rows.clone().map(|r| [c(r[0]), c(r[1]), c(r[2])]).collect(),
        quats_wxyz: rows.clone().map(|r| [c(r[3]), c(r[4]), c(r[5]), c(r[6])]).collect(),
        scales: rows.clone().map(|r| [c(r[7]), c(r[8]), c(r[9])]).collect(),
        opacities: rows.clone().map(|r| c(r[10])).collect(),
        sh: rows.flat_map(|r| (0..k).map(move |j| [c(r[11 + 3 * j]), c(r[12 + 3 * j]), c(r[13 + 3 * j])])).collect(),
        sh_degree,
    }
}

impl RenderOp {
    fn camera<T: Real>(&self, w2c: &[f64], view: usize) -> CameraOf<T> {
        let m = &w2c[view * 12..(view + 1) * 12];
        let c = T::from_f64;
        let mut rows = [[T::zero(); 4]; 4];
        for r in 0..3 {
            for col in 0..4 {
                rows[r][col] = c(m[r * 4 + col]);
            }
        }
        rows[3][3] = T::one();
        let k = self.intrinsics[view];
        CameraOf { w2c: rows, fx: c(k.fx), fy: c(k.fy), cx: c(k.cx), cy: c(k.cy), width: self.cfg.width as u32, height: self.cfg.height as u32 }
    }

    fn views(&self) -> usize {
        self.intrinsics.len()
    }

    /// Forward of every view on the CPU reference in precision T.
    fn cpu_forward<T: Real + Send + Sync>(&self, g: &GaussiansOf<T>, w2c: &[f64]) -> anyhow::Result<(Vec<f64>, Vec<ForwardState<T>>)> {
        let per_view: Vec<_> = (0..self.views())
            .into_par_iter()
            .map(|v| splat_wgpu::cpu::render_keep(g, &self.camera::<T>(w2c, v), &self.cfg.options))
            .collect::<anyhow::Result<_>>()?;
        let mut out = Vec::with_capacity(self.views() * self.cfg.width * self.cfg.height * RENDER_CHANNELS);
        let mut states = Vec::with_capacity(per_view.len());
        for (img, st) in per_view {
            write_pixels(&mut out, &img);
            states.push(st);
        }
        Ok((out, states))
    }
}

impl RenderOp {
    /// Backward of every view from its kept CPU state, accumulated into the packed gradients.
    fn cpu_backward<T: Real + Send + Sync>(
        &self,
        states: &[ForwardState<T>],
        packed: &[f64],
        cams: &[f64],
        g_out: &[f64],
        g_packed: &mut [f64],
        g_cam: &mut [f64],
    ) -> candle_core::Result<()> {
        let g = unpack::<T>(packed, self.sh_degree);
        let npix = self.cfg.width * self.cfg.height;
        let per_view: Vec<_> = states
            .par_iter()
            .enumerate()
            .map(|(v, st)| splat_wgpu::cpu::backward(&g, &self.camera(cams, v), &self.cfg.options, st, &grads_of_view(g_out, v, npix)))
            .collect::<anyhow::Result<_>>()
            .map_err(msg)?;
        for (v, gr) in per_view.iter().enumerate() {
            accumulate(g_packed, &mut g_cam[v * 12..(v + 1) * 12], gr, splat_wgpu::sh_coeffs(self.sh_degree));
        }
        Ok(())
    }
}

fn write_pixels<T: Real>(out: &mut Vec<f64>, img: &splat_wgpu::RenderOutputOf<T>) {
    for i in 0..img.rgb.len() {
        out.extend(img.rgb[i].map(|x| x.to_f64()));
        out.push(img.alpha[i].to_f64());
        out.push(img.depth[i].to_f64());
    }
}

fn grads_of_view<T: Real>(g: &[f64], view: usize, npix: usize) -> OutputGradsOf<T> {
    let c = T::from_f64;
    let px = &g[view * npix * RENDER_CHANNELS..(view + 1) * npix * RENDER_CHANNELS];
    let p = px.chunks_exact(RENDER_CHANNELS);
    OutputGradsOf { rgb: p.clone().map(|q| [c(q[0]), c(q[1]), c(q[2])]).collect(), alpha: p.clone().map(|q| c(q[3])).collect(), depth: p.map(|q| c(q[4])).collect() }
}

/// Adds one view's Gaussian gradients into the packed layout and its w2c gradient into `cam`.
fn accumulate<T: Real>(packed: &mut [f64], cam: &mut [f64], gr: &splat_wgpu::GradientsOf<T>, k: usize) {
    let width = packed_width(k);
    for (i, row) in packed.chunks_exact_mut(width).enumerate() {
        let f = |x: T| x.to_f64();
        for a in 0..3 {
            row[a] += f(gr.means[i][a]);
            row[7 + a] += f(gr.scales[i][a]);
        }
        for a in 0..4 {
            row[3 + a] += f(gr.quats_wxyz[i][a]);
        }
        row[10] += f(gr.opacities[i]);
        for j in 0..k {
            for ch in 0..3 {
                row[11 + 3 * j + ch] += f(gr.sh[i * k + j][ch]);
            }
        }
    }
    for r in 0..3 {
        for c in 0..4 {
            cam[r * 4 + c] += gr.w2c[r][c].to_f64();
        }
    }
}

fn msg(e: anyhow::Error) -> candle_core::Error {
    candle_core::Error::Msg(format!("render op: {e:#}"))
}

impl RenderOp {
    /// Renders every view from host copies of the inputs: the pixels, view-major [V, H, W, 5]; keeps the state.
    fn forward(&self, packed: Vec<f64>, w2c: Vec<f64>) -> anyhow::Result<Vec<f64>> {
        let (out, kept) = match &self.cfg.backend {
            RasterBackend::CpuF64 => {
                let (o, st) = self.cpu_forward(&unpack::<f64>(&packed, self.sh_degree), &w2c)?;
                (o, Kept::F64(st))
            }
            RasterBackend::CpuF32 => {
                let (o, st) = self.cpu_forward(&unpack::<f32>(&packed, self.sh_degree), &w2c)?;
                (o, Kept::F32(st))
            }
            RasterBackend::Gpu(r) => {
                let g = unpack::<f32>(&packed, self.sh_degree);
                let mut out = Vec::new();
                let mut kept = Vec::with_capacity(self.views());
                for v in 0..self.views() {
                    let (img, st) = r.render_keep(&g, &self.camera::<f32>(&w2c, v), &self.cfg.options)?;
                    write_pixels(&mut out, &img);
                    kept.push(st);
                }
                (out, Kept::Gpu(kept))
            }
        };
        *self.state.lock().unwrap_or_else(|e| e.into_inner()) = Some((kept, packed, w2c));
        Ok(out)
    }

    fn backward(&self, gaussians: &Tensor, w2c: &Tensor, grad_res: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let g_out = host_f64(grad_res)?;
        let k = splat_wgpu::sh_coeffs(self.sh_degree);
        let npix = self.cfg.width * self.cfg.height;
        let taken = self.state.lock().unwrap_or_else(|e| e.into_inner()).take();
        let (kept, packed, cams) = taken.ok_or_else(|| candle_core::Error::Msg("render op: backward without forward state".into()))?;
        let mut g_packed = vec![0f64; packed.len()];
        let mut g_cam = vec![0f64; cams.len()];
        match kept {
            Kept::F64(states) => self.cpu_backward(&states, &packed, &cams, &g_out, &mut g_packed, &mut g_cam)?,
            Kept::F32(states) => self.cpu_backward(&states, &packed, &cams, &g_out, &mut g_packed, &mut g_cam)?,
            Kept::Gpu(states) => {
                let RasterBackend::Gpu(r) = &self.cfg.backend else { unreachable!("GPU state from a CPU backend") };
                for (v, st) in states.iter().enumerate() {
                    let gr = r.backward(st, &grads_of_view(&g_out, v, npix)).map_err(msg)?;
                    accumulate(&mut g_packed, &mut g_cam[v * 12..(v + 1) * 12], &gr, k);
                }
            }
        }
        // The rasterizer must not turn finite image gradients into non-finite parameter gradients: say where it did.
        if g_out.iter().all(|v| v.is_finite()) {
            let width = packed.len() / gaussians.dim(0)?.max(1);
            if let Some(i) = g_packed.iter().position(|v| !v.is_finite()) {
                let n = i / width;
                let bad = g_packed.chunks(width).filter(|c| c.iter().any(|v| !v.is_finite())).count();
                candle_core::bail!(
                    "render op: non-finite gradient for {bad} Gaussian(s); the first, #{n}, is {:?}",
                    &packed[n * width..(n * width + 11).min((n + 1) * width)]
                );
            }
            if g_cam.iter().any(|v| !v.is_finite()) {
                candle_core::bail!("render op: non-finite camera gradient {g_cam:?}");
            }
        }
        // the gradients go back to the inputs' device (the bridge's host-to-device copy)
        let dt = gaussians.dtype();
        let dev = gaussians.device();
        let gg = to_device(g_packed, gaussians.dims(), dt, dev)?;
        let gc = to_device(g_cam, w2c.dims(), dt, dev)?;
        Ok((Some(gg), Some(gc)))
    }
}
