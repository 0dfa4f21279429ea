//! Building blocks shared by the three DPT heads: UV embedding, bilinear upsample, the per-stage projection/resize
//! stack, the RefineNet fusion chain, the output convolutions and the chunking over views.

use anyhow::{ensure, Context};
use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;

use super::{DptConfig, UpsampleMode, HEAD_HIDDEN, HEAD_LN_EPS, POS_EMBED_OMEGA0, POS_EMBED_RATIO};
use crate::model::ops::{Conv2d, LayerNorm, PatchConvTranspose2d};
use crate::model::{Recorder, Trace};

/// Bilinear resize with `align_corners=True` of an NCHW map to h×w: the single place that upsamples.
pub fn upsample_bilinear_ac(x: &Tensor, h: usize, w: usize, mode: UpsampleMode) -> candle_core::Result<Tensor> {
    let cpu_f32 = crate::model::dispatch::cpu_kernels(x.device()) && x.dtype() == candle_core::DType::F32;
    if x.track_op() && cpu_f32 {
        // one node whose backward is the resize's adjoint: the matmul form's five nodes carried full-size
        // gradients of their reshapes and of the constant interpolation matrices
        return x.contiguous()?.apply_op1(ParallelBilinear { h, w });
    }
    // candle's own op has no backward: elsewhere a tracked input takes the differentiable form
    let mode = if x.track_op() { UpsampleMode::Matmul } else { mode };
    match mode {
        UpsampleMode::Native if cpu_f32 => x.contiguous()?.apply_op1_no_bwd(&ParallelBilinear { h, w }),
        // candle's identity shortcut copies the raw buffer, so hand it a contiguous tensor.
        UpsampleMode::Native => x.contiguous()?.upsample_bilinear2d(h, w, true),
        UpsampleMode::Matmul => upsample_matmul(x, h, w),
    }
}

/// The differentiable form of the resize, `Mh·X·Mwᵀ` with the fixed interpolation matrices (every device).
fn upsample_matmul(x: &Tensor, h: usize, w: usize) -> candle_core::Result<Tensor> {
    let (n, c, hi, wi) = x.dims4()?;
    let mw_t = bilinear_matrix(wi, w, x.device())?.t()?.to_dtype(x.dtype())?; // [wi, w]
    let mh = bilinear_matrix(hi, h, x.device())?.to_dtype(x.dtype())?; // [h, hi]
    let y = x.reshape((n * c * hi, wi))?.matmul(&mw_t)?.reshape((n * c, hi, w))?;
    mh.broadcast_matmul(&y)?.reshape((n, c, h, w))
}

/// candle's align_corners bilinear resize (the same f64 arithmetic, so the same bits), parallel over the N·C planes:
/// candle's runs on one thread, and the head's upsamples of 128-256-channel maps took most of a second at 6 views.
struct ParallelBilinear {
    h: usize,
    w: usize,
}

/// For each output index along one axis: the two source indices and the weight of the second (align_corners).
fn bilinear_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f64)> {
    let scale = if n_out > 1 { (n_in - 1) as f64 / (n_out - 1) as f64 } else { 0.0 };
    (0..n_out)
        .map(|o| {
            let src = (scale * o as f64).max(0.0);
            let i0 = (src.floor() as usize).min(n_in - 1);
            (i0, (i0 + 1).min(n_in - 1), (src - i0 as f64).clamp(0.0, 1.0))
        })
        .collect()
}

impl candle_core::CustomOp1 for ParallelBilinear {
    fn name(&self) -> &'static str {
        "parallel-bilinear-align-corners"
    }

    fn cpu_fwd(&self, s: &candle_core::CpuStorage, l: &candle_core::Layout) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        crate::model::dispatch::enter_cpu_kernel("parallel-bilinear-align-corners")?;
        let src = crate::model::ops::contiguous_slice::<f32>(s, l, "bilinear upsample")?;
        let (n, c, hi, wi) = l.shape().dims4()?;
        let (h, w) = (self.h, self.w);
        let shape = candle_core::Shape::from((n, c, h, w));
        if (hi, wi) == (h, w) {
            return Ok((candle_core::CpuStorage::F32(src.to_vec()), shape));
        }
        if hi == 0 || wi == 0 {
            candle_core::bail!("bilinear upsample: empty {hi}x{wi} input");
        }
        let (rows, cols) = (bilinear_taps(hi, h), bilinear_taps(wi, w));
        let mut dst = vec![0f32; n * c * h * w];
        if !dst.is_empty() {
            dst.par_chunks_mut(h * w).zip(src.par_chunks(hi * wi)).for_each(|(out, plane)| {
                for (out_row, &(r0, r1, wh)) in out.chunks_exact_mut(w).zip(&rows) {
                    let (top, bottom) = (&plane[r0 * wi..(r0 + 1) * wi], &plane[r1 * wi..(r1 + 1) * wi]);
                    for (o, &(c0, c1, ww)) in out_row.iter_mut().zip(&cols) {
                        let v_top = top[c0] as f64 * (1.0 - ww) + top[c1] as f64 * ww;
                        let v_bottom = bottom[c0] as f64 * (1.0 - ww) + bottom[c1] as f64 * ww;
                        *o = (v_top * (1.0 - wh) + v_bottom * wh) as f32;
                    }
                }
            });
        }
        Ok((candle_core::CpuStorage::F32(dst), shape))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (_, _, hi, wi) = arg.dims4()?;
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&BilinearAdjoint { hi, wi })?))
    }
}

/// The adjoint of [`ParallelBilinear`] (its input gradient): each output pixel's gradient goes back to its four
/// source pixels with the forward's weights, accumulated in f64 per plane, parallel over the N·C planes.
struct BilinearAdjoint {
    hi: usize,
    wi: usize,
}

impl candle_core::CustomOp1 for BilinearAdjoint {
    fn name(&self) -> &'static str {
        "bilinear-upsample-backward"
    }

    fn cpu_fwd(&self, s: &candle_core::CpuStorage, l: &candle_core::Layout) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        crate::model::dispatch::enter_cpu_kernel("bilinear-upsample-backward")?;
        let grad = crate::model::ops::contiguous_slice::<f32>(s, l, "bilinear upsample backward")?;
        let (n, c, h, w) = l.shape().dims4()?;
        let (hi, wi) = (self.hi, self.wi);
        let shape = candle_core::Shape::from((n, c, hi, wi));
        if hi == 0 || wi == 0 || h == 0 || w == 0 {
            candle_core::bail!("bilinear upsample backward: {hi}x{wi} -> {h}x{w} is empty");
        }
        let (rows, cols) = (bilinear_taps(hi, h), bilinear_taps(wi, w));
        let mut dst = vec![0f32; n * c * hi * wi];
        dst.par_chunks_mut(hi * wi).zip(grad.par_chunks(h * w)).for_each(|(out, plane)| {
            let mut acc = vec![0f64; hi * wi];
            for (g_row, &(r0, r1, wh)) in plane.chunks_exact(w).zip(&rows) {
                for (&g, &(c0, c1, ww)) in g_row.iter().zip(&cols) {
                    let (g_top, g_bottom) = (g as f64 * (1.0 - wh), g as f64 * wh);
                    acc[r0 * wi + c0] += g_top * (1.0 - ww);
                    acc[r0 * wi + c1] += g_top * ww;
                    acc[r1 * wi + c0] += g_bottom * (1.0 - ww);
                    acc[r1 * wi + c1] += g_bottom * ww;
                }
            }
            out.iter_mut().zip(&acc).for_each(|(o, &a)| *o = a as f32);
        });
        Ok((candle_core::CpuStorage::F32(dst), shape))
    }
}

/// [n_out, n_in] linear-interpolation matrix of a 1-D resize with align_corners=True.
pub(super) fn bilinear_matrix(n_in: usize, n_out: usize, device: &Device) -> candle_core::Result<Tensor> {
    let mut m = vec![0f32; n_out * n_in];
    for (o, (i0, i1, frac)) in bilinear_taps(n_in, n_out).into_iter().enumerate() {
        m[o * n_in + i0] += (1.0 - frac) as f32;
        m[o * n_in + i1] += frac as f32;
    }
    Tensor::from_vec(m, (n_out, n_in), device)
}

/// `torch.linspace(start, end, steps)` in f32, including its two-sided evaluation (first half from `start`, second
/// half from `end`), so the UV grid matches the reference to the last bit in most places.
pub(super) fn linspace_f32(start: f64, end: f64, steps: usize) -> Vec<f32> {
    let (start, end) = (start as f32, end as f32);
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps)
        .map(|i| if i < half { start + step * i as f32 } else { end - step * (steps - 1 - i) as f32 })
        .collect()
}

/// The UV positional embedding of spec c.1, already multiplied by 0.1: a [1, c, h, w] tensor for a map of c channels
/// and h×w pixels inside an image of `img_h`×`img_w` pixels. Channel blocks: sin(uω), cos(uω), sin(vω), cos(vω).
pub fn uv_pos_embed(channels: usize, h: usize, w: usize, img_h: usize, img_w: usize, device: &Device) -> anyhow::Result<Tensor> {
    let (pe_u, pe_v) = uv_pos_embed_parts(channels, h, w, img_h, img_w, device)?;
    let half = channels / 2;
    Ok(Tensor::cat(&[pe_u.broadcast_as((1, half, h, w))?, pe_v.broadcast_as((1, half, h, w))?], 1)?)
}

/// The two halves of `uv_pos_embed` before broadcasting: the u part [1, c/2, 1, w] (channels 0..c/2, constant along
/// rows) and the v part [1, c/2, h, 1] (channels c/2..c, constant along columns).
pub(super) fn uv_pos_embed_parts(
    channels: usize,
    h: usize,
    w: usize,
    img_h: usize,
    img_w: usize,
    device: &Device,
) -> anyhow::Result<(Tensor, Tensor)> {
    let (u, v) = uv_pos_embed_values(channels, h, w, img_h, img_w)?;
    let half = channels / 2;
    Ok((Tensor::from_vec(u, (1, half, 1, w), device)?, Tensor::from_vec(v, (1, half, h, 1), device)?))
}

/// The values of [`uv_pos_embed_parts`]: [c/2, w] and [c/2, h], row-major.
fn uv_pos_embed_values(channels: usize, h: usize, w: usize, img_h: usize, img_w: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
    ensure!(channels % 4 == 0 && channels > 0, "UV positional embedding needs a channel count divisible by 4, got {channels}");
    ensure!(h > 0 && w > 0 && img_h > 0 && img_w > 0, "UV positional embedding needs non-empty sizes");
    let aspect = img_w as f64 / img_h as f64;
    let diag = (aspect * aspect + 1.0).sqrt();
    let (span_x, span_y) = (aspect / diag, 1.0 / diag);
    let u = linspace_f32(-span_x * (w - 1) as f64 / w as f64, span_x * (w - 1) as f64 / w as f64, w);
    let v = linspace_f32(-span_y * (h - 1) as f64 / h as f64, span_y * (h - 1) as f64 / h as f64, h);
    let quarter = channels / 4;
    let omega: Vec<f32> =
        (0..quarter).map(|k| 1.0 / POS_EMBED_OMEGA0.powf(k as f32 / quarter as f32)).collect();
    // [sin(pω_k) for k] then [cos(pω_k) for k], each for every position p: laid out [c/2, n].
    let sincos = |pos: &[f32]| -> Vec<f32> {
        let mut out = Vec::with_capacity(2 * quarter * pos.len());
        for f in [f32::sin, f32::cos] {
            for &om in &omega {
                out.extend(pos.iter().map(|&p| f(p * om) * POS_EMBED_RATIO));
            }
        }
        out
    };
    Ok((sincos(&u), sincos(&v)))
}

/// `x + 0.1·pe` for an NCHW map (the reference's `_add_pos_embed`). f32 on the CPU, tracked or not: one parallel pass
/// ([`AddPosEmbed`]; candle's broadcast adds of the two halves and the concatenation were three single-threaded
/// passes over the full-resolution maps of the head); elsewhere each half of the embedding added by broadcasting.
pub(super) fn add_pos_embed(x: &Tensor, img_h: usize, img_w: usize) -> anyhow::Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    if crate::model::dispatch::cpu_kernels(x.device()) && x.dtype() == candle_core::DType::F32 {
        let (u, v) = uv_pos_embed_values(c, h, w, img_h, img_w)?;
        return Ok(x.contiguous()?.apply_op1(AddPosEmbed { u, v })?);
    }
    let (pe_u, pe_v) = uv_pos_embed_parts(c, h, w, img_h, img_w, x.device())?;
    let half = c / 2;
    let first = x.narrow(1, 0, half)?.broadcast_add(&pe_u.to_dtype(x.dtype())?)?;
    let second = x.narrow(1, half, half)?.broadcast_add(&pe_v.to_dtype(x.dtype())?)?;
    Ok(Tensor::cat(&[first, second], 1)?)
}

/// `x + pe` over a contiguous f32 [n, c, h, w] map, pe's halves given as [c/2, w] (constant along rows) and [c/2, h]
/// (constant along columns); its gradient is the identity.
struct AddPosEmbed {
    u: Vec<f32>,
    v: Vec<f32>,
}

impl candle_core::CustomOp1 for AddPosEmbed {
    fn name(&self) -> &'static str {
        "add-pos-embed"
    }

    fn cpu_fwd(&self, s: &candle_core::CpuStorage, l: &candle_core::Layout) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        crate::model::dispatch::enter_cpu_kernel("add-pos-embed")?;
        let x = crate::model::ops::contiguous_slice::<f32>(s, l, "positional embedding")?;
        let (_, c, h, w) = l.shape().dims4()?;
        let half = c / 2;
        if self.u.len() != half * w || self.v.len() != half * h {
            candle_core::bail!("positional embedding: {} / {} values for a {c}x{h}x{w} map", self.u.len(), self.v.len());
        }
        let mut y = vec![0f32; x.len()];
        if !y.is_empty() {
            y.par_chunks_mut(h * w).zip(x.par_chunks(h * w)).enumerate().for_each(|(plane, (out, src))| {
                let ch = plane % c;
                for (r, (out_row, src_row)) in out.chunks_exact_mut(w).zip(src.chunks_exact(w)).enumerate() {
                    if ch < half {
                        let pe = &self.u[ch * w..(ch + 1) * w];
                        out_row.iter_mut().zip(src_row).zip(pe).for_each(|((o, &v), &p)| *o = v + p);
                    } else {
                        let pe = self.v[(ch - half) * h + r];
                        out_row.iter_mut().zip(src_row).for_each(|(o, &v)| *o = v + pe);
                    }
                }
            });
        }
        Ok((candle_core::CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad_res.clone()))
    }
}

pub(super) fn conv(cin: usize, cout: usize, k: usize, stride: usize, bias: bool, vb: VarBuilder) -> candle_core::Result<Conv2d> {
    Conv2d::new(vb, cin, cout, k, stride, k / 2, bias)
}

// ------------------------------------------------------------------------------------------------------------------
// Stages: token map -> projection (+UV) -> resize -> layer*_rn
// ------------------------------------------------------------------------------------------------------------------

/// Per-stage spatial resize (x4, x2, x1, /2 relative to the patch grid).
#[derive(Clone, Debug)]
pub(super) enum Resize {
    Up(PatchConvTranspose2d),
    Identity,
    Down(Conv2d),
}

impl Resize {
    pub(super) fn new(stage: usize, ch: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let up = |k: usize| PatchConvTranspose2d::new(vb.clone(), ch, ch, k).map(Resize::Up);
        match stage {
            0 => up(4),
            1 => up(2),
            2 => Ok(Resize::Identity),
            _ => conv(ch, ch, 3, 2, true, vb.clone()).map(Resize::Down),
        }
    }

    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Resize::Up(c) => c.forward(x),
            Resize::Identity => Ok(x.clone()),
            Resize::Down(c) => c.forward(x),
        }
    }
}

/// The part every DPT head shares before fusion: optional head LayerNorm, 1×1 projections, optional UV embedding,
/// resize layers and the `scratch.layer{1..4}_rn` adapters.
#[derive(Clone, Debug)]
pub(super) struct StageStack {
    norm: Option<LayerNorm>,
    projects: Vec<Conv2d>,
    resize: Vec<Resize>,
    layer_rn: Vec<Conv2d>,
    pos_embed: bool,
}

impl StageStack {
    pub(super) fn new(cfg: &DptConfig, head_norm: bool, pos_embed: bool, vb: &VarBuilder) -> candle_core::Result<Self> {
        let norm = if head_norm { Some(LayerNorm::new(vb.pp("norm"), cfg.dim_in, HEAD_LN_EPS)?) } else { None };
        let mut projects = Vec::with_capacity(4);
        let mut resize = Vec::with_capacity(4);
        let mut layer_rn = Vec::with_capacity(4);
        for (j, &oc) in cfg.out_channels.iter().enumerate() {
            projects.push(conv(cfg.dim_in, oc, 1, 1, true, vb.pp(format!("projects.{j}")))?);
            resize.push(Resize::new(j, oc, vb.pp(format!("resize_layers.{j}")))?);
            layer_rn.push(conv(oc, cfg.features, 3, 1, false, vb.pp(format!("scratch.layer{}_rn", j + 1)))?);
        }
        Ok(Self { norm, projects, resize, layer_rn, pos_embed })
    }

    /// `feats`: 4 × [n, ph·pw, C] patch tokens of one chunk. Returns the 4 `layer*_rn` outputs.
    pub(super) fn forward(&self, feats: &[Tensor], g: &ImageGeom, trace: &mut Option<Trace>) -> anyhow::Result<Vec<Tensor>> {
        let mut out = Vec::with_capacity(4);
        for (j, f) in feats.iter().enumerate() {
            let (n, np, c) = f.dims3()?;
            ensure!(np == g.ph * g.pw, "head input {j}: {np} tokens, expected ph·pw = {}·{}", g.ph, g.pw);
            let x = match &self.norm {
                Some(norm) => norm.forward(f)?,
                None => f.clone(),
            };
            // token index r·pw + c -> [n, C, ph, pw]
            let x = x.transpose(1, 2)?.contiguous()?.reshape((n, c, g.ph, g.pw))?;
            let mut x = self.projects[j].forward(&x)?;
            if self.pos_embed {
                x = add_pos_embed(&x, g.h, g.w)?;
            }
            let x = self.resize[j].forward(&x)?;
            trace.record(format!("stage{j}"), &x);
            let x = self.layer_rn[j].forward(&x)?;
            trace.record(format!("rn{j}"), &x);
            out.push(x);
        }
        Ok(out)
    }
}

/// Image and patch-grid sizes of one forward.
#[derive(Clone, Copy, Debug)]
pub(super) struct ImageGeom {
    pub(super) ph: usize,
    pub(super) pw: usize,
    pub(super) h: usize,
    pub(super) w: usize,
}

impl ImageGeom {
    pub(super) fn new(ph: usize, pw: usize, h: usize, w: usize, patch: usize) -> anyhow::Result<Self> {
        ensure!(ph > 0 && pw > 0, "patch grid {ph}×{pw} is empty");
        ensure!(
            h / patch == ph && w / patch == pw,
            "image {h}×{w} does not give the patch grid {ph}×{pw} with patch size {patch}"
        );
        Ok(Self { ph, pw, h, w })
    }
}

// ------------------------------------------------------------------------------------------------------------------
// Fusion: residual conv units and RefineNet blocks
// ------------------------------------------------------------------------------------------------------------------

/// RCU(x) = x + conv2(relu(conv1(relu(x)))).
#[derive(Clone, Debug)]
pub(super) struct ResidualConvUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualConvUnit {
    pub(super) fn new(features: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            conv1: conv(features, features, 3, 1, true, vb.pp("conv1"))?,
            conv2: conv(features, features, 3, 1, true, vb.pp("conv2"))?,
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // (the inner ReLU fused into conv1's epilogue: same values, one pass over the map fewer)
        let y = self.conv2.forward(&self.conv1.forward_relu(&x.relu()?)?)?;
        y + x
    }
}

/// out_conv(up(RCU2(top + RCU1(lateral)))); refinenet4 has no RCU1 and no lateral input.
#[derive(Clone, Debug)]
pub(super) struct FusionBlock {
    rcu1: Option<ResidualConvUnit>,
    rcu2: ResidualConvUnit,
    out_conv: Conv2d,
}

impl FusionBlock {
    pub(super) fn new(features: usize, has_residual: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let rcu1 = if has_residual { Some(ResidualConvUnit::new(features, vb.pp("resConfUnit1"))?) } else { None };
        Ok(Self {
            rcu1,
            rcu2: ResidualConvUnit::new(features, vb.pp("resConfUnit2"))?,
            out_conv: conv(features, features, 1, 1, true, vb.pp("out_conv"))?,
        })
    }

    /// `size = None` doubles the resolution (the reference's scale_factor 2).
    pub(super) fn forward(
        &self,
        top: &Tensor,
        lateral: Option<&Tensor>,
        size: Option<(usize, usize)>,
        up: UpsampleMode,
    ) -> candle_core::Result<Tensor> {
        let y = match (&self.rcu1, lateral) {
            (Some(rcu1), Some(lat)) => (top + rcu1.forward(lat)?)?,
            _ => top.clone(),
        };
        let y = self.rcu2.forward(&y)?;
        let (_, _, h, w) = y.dims4()?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        self.out_conv.forward(&upsample_bilinear_ac(&y, th, tw, up)?)
    }
}

/// One RefineNet chain `refinenet{4,3,2,1}{suffix}`.
#[derive(Clone, Debug)]
pub(super) struct FusionChain {
    /// Index k holds refinenet{k+1}.
    blocks: Vec<FusionBlock>,
}

impl FusionChain {
    pub(super) fn new(features: usize, suffix: &str, scratch: &VarBuilder) -> candle_core::Result<Self> {
        let blocks = (1..=4)
            .map(|k| FusionBlock::new(features, k != 4, scratch.pp(format!("refinenet{k}{suffix}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { blocks })
    }

    /// `rn` = [l1_rn, l2_rn, l3_rn, l4_rn]. Returns the pyramid [r4, r3, r2, r1] (coarse to fine).
    pub(super) fn forward(&self, rn: &[Tensor], up: UpsampleMode) -> candle_core::Result<Vec<Tensor>> {
        let hw = |t: &Tensor| t.dims4().map(|(_, _, h, w)| (h, w));
        let r4 = self.blocks[3].forward(&rn[3], None, Some(hw(&rn[2])?), up)?;
        let r3 = self.blocks[2].forward(&r4, Some(&rn[2]), Some(hw(&rn[1])?), up)?;
        let r2 = self.blocks[1].forward(&r3, Some(&rn[1]), Some(hw(&rn[0])?), up)?;
        let r1 = self.blocks[0].forward(&r2, Some(&rn[0]), None, up)?;
        Ok(vec![r4, r3, r2, r1])
    }
}

pub(super) fn record_pyramid(trace: &mut Option<Trace>, pyr: &[Tensor], suffix: &str) {
    for (level, t) in [4, 3, 2].iter().zip(pyr) {
        trace.record(format!("fuse{level}{suffix}"), t);
    }
}

// ------------------------------------------------------------------------------------------------------------------
// Output sequences
// ------------------------------------------------------------------------------------------------------------------

/// `output_conv2*`: Conv3×3(cin→32) [→ LN(32) over channels] → ReLU → Conv1×1(32→cout).
#[derive(Clone, Debug)]
pub(super) struct OutputConv2 {
    conv0: Conv2d,
    norm: Option<LayerNorm>,
    conv_out: Conv2d,
}

impl OutputConv2 {
    /// Without LN the Sequential indices are {0, 2}; with LN (Permute, LN, Permute, ReLU) they are {0, 2, 5}.
    /// `norm_vb` is where the LN lives (the release stores the aux LN once, see `DualDpt::new`).
    pub(super) fn new(cin: usize, cout: usize, vb: &VarBuilder, norm_vb: Option<VarBuilder>) -> candle_core::Result<Self> {
        let conv0 = conv(cin, HEAD_HIDDEN, 3, 1, true, vb.pp("0"))?;
        let (norm, out_idx) = match norm_vb {
            Some(nvb) => (Some(LayerNorm::new(nvb, HEAD_HIDDEN, HEAD_LN_EPS)?), "5"),
            None => (None, "2"),
        };
        let conv_out = conv(HEAD_HIDDEN, cout, 1, 1, true, vb.pp(out_idx))?;
        Ok(Self { conv0, norm, conv_out })
    }

    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = match &self.norm {
            Some(norm) => norm.forward_channels(&self.conv0.forward(x)?)?.relu()?,
            None => self.conv0.forward_relu(x)?,
        };
        self.conv_out.forward(&y)
    }
}

/// Runs `f` on chunks of `chunk` views along dim 0 of every input and concatenates each output field.
/// The single-chain part of DPT and GSDPT: stages, main fusion chain, `output_conv1`, then the bilinear
/// upsample to the image size.
pub(super) fn full_resolution_neck(
    stages: &StageStack,
    main: &FusionChain,
    output_conv1: &Conv2d,
    chunk: &[Tensor],
    g: &ImageGeom,
    up: UpsampleMode,
    trace: &mut Option<Trace>,
) -> anyhow::Result<Tensor> {
    let rn = stages.forward(chunk, g, trace)?;
    let pyr = main.forward(&rn, up)?;
    record_pyramid(trace, &pyr, "");
    let m = output_conv1.forward(&pyr[3])?;
    Ok(upsample_bilinear_ac(&m, g.h, g.w, up)?)
}

pub(super) fn chunked<F>(n: usize, chunk: usize, mut f: F) -> anyhow::Result<(Vec<Tensor>, Option<Trace>)>
where
    F: FnMut(usize, usize) -> anyhow::Result<(Vec<Tensor>, Option<Trace>)>,
{
    ensure!(n > 0, "head forward: no views");
    let mut outs: Vec<Vec<Tensor>> = Vec::new();
    let mut traces: Vec<Trace> = Vec::new();
    let mut s0 = 0;
    while s0 < n {
        let len = chunk.min(n - s0);
        let (o, t) = f(s0, len)?;
        outs.push(o);
        if let Some(t) = t {
            traces.push(t);
        }
        s0 += len;
    }
    let fields = outs[0].len();
    let cat = |i: usize| -> candle_core::Result<Tensor> {
        let parts: Vec<&Tensor> = outs.iter().map(|o| &o[i]).collect();
        Tensor::cat(&parts, 0)
    };
    let merged = (0..fields).map(cat).collect::<candle_core::Result<Vec<_>>>()?;
    let trace = if traces.is_empty() {
        None
    } else {
        let mut m = Trace::new();
        for key in traces[0].keys() {
            let parts: Vec<&Tensor> = traces.iter().filter_map(|t| t.get(key)).collect();
            m.insert(key.clone(), Tensor::cat(&parts, 0)?);
        }
        Some(m)
    };
    Ok((merged, trace))
}

/// One chunk of a head forward: (views of the chunk, geometry, (first view, views), trace) -> output fields.
pub(super) type ChunkFn = std::sync::Arc<dyn Fn(&[Tensor], &ImageGeom, (usize, usize), &mut Option<Trace>) -> anyhow::Result<Vec<Tensor>> + Send + Sync>;

/// The frame of every head forward: checks the 4 feature levels, then runs `f` on chunks of `cfg.chunk_size` views
/// and concatenates each output field (and the traces) along the views. When the features record a graph (training),
/// each view is a checkpointed chunk: its full-resolution maps are recomputed in the backward instead of kept, so a
/// training step holds one view's head activations at a time; `stage` names the head in the backward's timings.
pub(super) fn run_chunked(
    stage: &'static str,
    cfg: &DptConfig,
    feats: &[Tensor],
    (ph, pw, h, w): (usize, usize, usize, usize),
    traced: bool,
    f: ChunkFn,
) -> anyhow::Result<(Vec<Tensor>, Option<Trace>)> {
    let n = check_feats(feats, cfg.dim_in)?;
    let g = ImageGeom::new(ph, pw, h, w, cfg.patch_size)?;
    let recompute = !traced && feats[0].track_op();
    let chunk = if recompute { 1 } else { cfg.chunk_size };
    chunked(n, chunk, |s0, len| {
        let views = narrow_all(feats, s0, len)?;
        if recompute {
            let f = f.clone();
            let piece: crate::model::checkpoint::Piece = std::sync::Arc::new(move |ins: &[Tensor]| f(ins, &g, (s0, len), &mut None));
            return Ok((crate::model::checkpoint::checkpoint(stage, &views, piece)?, None));
        }
        let mut trace = traced.then(Trace::new);
        let o = f(&views, &g, (s0, len), &mut trace)?;
        Ok((o, trace))
    })
}

pub(super) fn check_feats(feats: &[Tensor], dim_in: usize) -> anyhow::Result<usize> {
    ensure!(feats.len() == 4, "DPT head expects 4 feature levels, got {}", feats.len());
    let (n, np, c) = feats[0].dims3().context("DPT head input 0 must be [B·S, Np, C]")?;
    for (j, f) in feats.iter().enumerate() {
        let d = f.dims3().with_context(|| format!("DPT head input {j} must be [B·S, Np, C]"))?;
        ensure!(d == (n, np, c), "DPT head input {j} has shape {:?}, input 0 has {:?}", f.dims(), feats[0].dims());
    }
    ensure!(c == dim_in, "DPT head inputs have {c} channels, the head was built for {dim_in}");
    Ok(n)
}

pub(super) fn narrow_all(feats: &[Tensor], s0: usize, len: usize) -> candle_core::Result<Vec<Tensor>> {
    feats.iter().map(|f| f.narrow(0, s0, len)).collect()
}

/// Channel `i` of an NCHW map as [N, H, W].
pub(super) fn channel(x: &Tensor, i: usize) -> candle_core::Result<Tensor> {
    x.narrow(1, i, 1)?.squeeze(1)
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_torch_endpoints() {
        let v = linspace_f32(-0.5, 0.5, 5);
        assert_eq!(v, vec![-0.5, -0.25, 0.0, 0.25, 0.5]);
        assert_eq!(linspace_f32(0.3, 0.7, 1), vec![0.3f32]);
    }

    #[test]
    fn the_fused_positional_embedding_is_the_broadcast_sum_and_passes_gradients_through() {
        let dev = Device::Cpu;
        let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 8, 5, 7), &dev).unwrap()).unwrap();
        let fused = add_pos_embed(x.as_tensor(), 28, 56).unwrap();
        let full = x.as_tensor().broadcast_add(&uv_pos_embed(8, 5, 7, 28, 56, &dev).unwrap()).unwrap();
        let (a, b) = (fused.flatten_all().unwrap().to_vec1::<f32>().unwrap(), full.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(a, b);
        let grads = (&fused * 3.0).unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(x.as_tensor()).expect("no gradient through the embedding").flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(g.iter().all(|&v| v == 3.0));
    }

    #[test]
    fn parallel_upsample_is_candles_to_the_bit() {
        for (hi, wi, ho, wo) in [(5, 5, 10, 10), (7, 4, 13, 9), (3, 4, 3, 4), (1, 2, 3, 5), (16, 17, 32, 34), (4, 4, 1, 1)] {
            let x = Tensor::randn(0f32, 1.0, (2, 3, hi, wi), &Device::Cpu).unwrap();
            let ours = upsample_bilinear_ac(&x, ho, wo, UpsampleMode::Native).unwrap();
            let candle = x.upsample_bilinear2d(ho, wo, true).unwrap();
            assert_eq!(ours.dims(), candle.dims());
            let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&ours), bits(&candle), "{hi}x{wi} -> {ho}x{wo}");
        }
    }

    /// The tracked CPU upsample (one op, its adjoint as the backward) gives the matmul form's values and input
    /// gradients, and runs the adjoint kernel.
    #[test]
    fn the_tracked_upsample_has_the_matmul_forms_gradient() {
        use crate::model::dispatch::{counts_of, PathKind};
        for (hi, wi, ho, wo) in [(5, 5, 10, 10), (7, 4, 13, 9), (3, 4, 3, 4), (1, 2, 3, 5), (16, 17, 32, 34), (10, 10, 14, 14)] {
            let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, hi, wi), &Device::Cpu).unwrap()).unwrap();
            let weights = Tensor::randn(0f32, 1.0, (2, 3, ho, wo), &Device::Cpu).unwrap();
            let ours = upsample_bilinear_ac(x.as_tensor(), ho, wo, UpsampleMode::Native).unwrap();
            let reference = upsample_bilinear_ac(&x.as_tensor().detach(), ho, wo, UpsampleMode::Matmul).unwrap();
            let max_diff = |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(max_diff(&ours, &reference) < 1e-6, "{hi}x{wi} -> {ho}x{wo}: values");
            let g_ours = (&ours * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            // the form other devices take for a tracked input
            let xm = candle_core::Var::from_tensor(x.as_tensor()).unwrap();
            let matmul_form = upsample_matmul(xm.as_tensor(), ho, wo).unwrap();
            let g_ref = (&matmul_form * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (g_ours.get(x.as_tensor()).expect("no gradient through the upsample"), g_ref.get(xm.as_tensor()).unwrap());
            assert!(max_diff(a, b) < 1e-5, "{hi}x{wi} -> {ho}x{wo}: gradients differ by {}", max_diff(a, b));
        }
        if !crate::model::dispatch::generic_mode() {
            assert!(counts_of(PathKind::CpuKernel).get("bilinear-upsample-backward").is_some_and(|&n| n > 0));
        }
    }

    #[test]
    fn matmul_upsample_equals_native() {
        for (hi, wi, ho, wo) in [(5, 5, 10, 10), (7, 4, 13, 9), (3, 4, 3, 4), (1, 2, 3, 5), (10, 10, 14, 14)] {
            let x = Tensor::randn(0f32, 1.0, (2, 3, hi, wi), &Device::Cpu).unwrap();
            let a = upsample_bilinear_ac(&x, ho, wo, UpsampleMode::Native).unwrap();
            let b = upsample_bilinear_ac(&x, ho, wo, UpsampleMode::Matmul).unwrap();
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-6, "{hi}x{wi} -> {ho}x{wo}: max diff {d}");
        }
    }


    #[test]
    fn uv_embedding_layout() {
        let pe = uv_pos_embed(8, 3, 4, 28, 56, &Device::Cpu).unwrap();
        assert_eq!(pe.dims(), &[1, 8, 3, 4]);
        let v = pe.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
        // channel 1 = cos(u·ω_0)·0.1 does not depend on the row; channel 5 = cos(v·ω_0)·0.1 not on the column.
        assert_eq!(v[1][0], v[1][2]);
        assert_eq!(v[5][1][0], v[5][1][3]);
        // aspect 2: span_x = 2/√5, u_0 = −span_x·3/4.
        let u0 = -(2.0f64 / 5f64.sqrt()) * 0.75;
        assert!((v[0][0][0] as f64 - 0.1 * u0.sin()).abs() < 1e-7);
    }
}

