//! The three DPT heads of DA3: `DualDpt` (depth + ray map), `Dpt` (depth + sky) and `GsDpt` (raw Gaussians).

use std::sync::Arc;

use anyhow::{bail, ensure, Context};
use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use super::blocks::*;
use super::DptConfig;
use crate::model::ops::{gelu_erf, Conv2d};
use crate::model::Trace;

// ------------------------------------------------------------------------------------------------------------------
// DualDPT
// ------------------------------------------------------------------------------------------------------------------

/// Outputs of `DualDpt::forward`.
#[derive(Clone, Debug)]
pub struct DualDptOutput {
    /// [B·S, H, W], exp-activated.
    pub depth: Tensor,
    /// [B·S, H, W], exp + 1.
    pub depth_conf: Tensor,
    /// [B·S, 8ph, 8pw, 6], channels-last: ray direction (z=1 in camera frame) then origin.
    pub ray: Tensor,
    /// [B·S, 8ph, 8pw], exp + 1.
    pub ray_conf: Tensor,
}

/// Dual-head DPT of the any-view models (spec c.1).
#[derive(Clone, Debug)]
pub struct DualDpt {
    cfg: DptConfig,
    stages: StageStack,
    main: FusionChain,
    aux: FusionChain,
    output_conv1: Conv2d,
    output_conv2: OutputConv2,
    /// All 4 levels are loaded (strict loading), only the last is used.
    output_conv1_aux: Vec<Vec<Conv2d>>,
    output_conv2_aux: Vec<OutputConv2>,
}

/// Number of aux pyramid levels and the plain 3×3 convs of each `output_conv1_aux` stack.
const AUX_LEVELS: usize = 4;
const AUX_OUT1_CONVS: usize = 5;
/// ray (6) + ray confidence (1).
const RAY_CHANNELS: usize = 7;

impl DualDpt {
    /// `vb` is positioned at the head prefix (e.g. `model.head`). `cfg.output_dim` must be 2 (depth + confidence).
    pub fn new(vb: VarBuilder, cfg: &DptConfig) -> anyhow::Result<Self> {
        cfg.validate()?;
        ensure!(cfg.output_dim == 2, "DualDPT needs output_dim 2 (depth, confidence), got {}", cfg.output_dim);
        let f = cfg.features;
        let scratch = vb.pp("scratch");
        let stages = StageStack::new(cfg, true, true, &vb)?;
        let main = FusionChain::new(f, "", &scratch)?;
        let aux = FusionChain::new(f, "_aux", &scratch)?;
        let output_conv1 = conv(f, f / 2, 3, 1, true, scratch.pp("output_conv1"))?;
        let output_conv2 = OutputConv2::new(f / 2, cfg.output_dim, &scratch.pp("output_conv2"), None)?;
        let mut output_conv1_aux = Vec::with_capacity(AUX_LEVELS);
        let mut output_conv2_aux = Vec::with_capacity(AUX_LEVELS);
        // The reference shares one LN(32) across the 4 aux sequences; safetensors keeps only the first alias.
        let shared_ln = scratch.pp("output_conv2_aux.0.2");
        for k in 0..AUX_LEVELS {
            let seq = scratch.pp(format!("output_conv1_aux.{k}"));
            let convs = (0..AUX_OUT1_CONVS)
                .map(|i| {
                    let (cin, cout) = if i % 2 == 0 { (f, f / 2) } else { (f / 2, f) };
                    conv(cin, cout, 3, 1, true, seq.pp(i.to_string()))
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            output_conv1_aux.push(convs);
            let out2 = scratch.pp(format!("output_conv2_aux.{k}"));
            output_conv2_aux.push(OutputConv2::new(f / 2, RAY_CHANNELS, &out2, Some(shared_ln.clone()))?);
        }
        Ok(Self { cfg: cfg.clone(), stages, main, aux, output_conv1, output_conv2, output_conv1_aux, output_conv2_aux })
    }

    pub fn config(&self) -> &DptConfig {
        &self.cfg
    }

    /// `feats`: 4 × [B·S, ph·pw, C] (patch tokens only). `h`, `w`: processed image size.
    pub fn forward(&self, feats: &[Tensor], ph: usize, pw: usize, h: usize, w: usize) -> anyhow::Result<DualDptOutput> {
        Ok(self.forward_impl(feats, ph, pw, h, w, false)?.0)
    }

    /// Like `forward`, also returning the intermediate maps (`stage{j}`, `rn{j}`, `fuse*`, `fuse*_aux`).
    pub fn forward_traced(
        &self,
        feats: &[Tensor],
        ph: usize,
        pw: usize,
        h: usize,
        w: usize,
    ) -> anyhow::Result<(DualDptOutput, Trace)> {
        let (out, trace) = self.forward_impl(feats, ph, pw, h, w, true)?;
        Ok((out, trace.unwrap_or_default()))
    }

    fn forward_impl(
        &self,
        feats: &[Tensor],
        ph: usize,
        pw: usize,
        h: usize,
        w: usize,
        traced: bool,
    ) -> anyhow::Result<(DualDptOutput, Option<Trace>)> {
        let head = self.clone();
        let (o, trace) = run_chunked("head", &self.cfg, feats, (ph, pw, h, w), traced, Arc::new(move |chunk, g, _, trace| head.forward_chunk(chunk, g, trace)))?;
        let mut it = o.into_iter();
        let mut next = || it.next().context("DualDPT: missing output field");
        let out = DualDptOutput { depth: next()?, depth_conf: next()?, ray: next()?, ray_conf: next()? };
        Ok((out, trace))
    }

    fn forward_chunk(&self, feats: &[Tensor], g: &ImageGeom, trace: &mut Option<Trace>) -> anyhow::Result<Vec<Tensor>> {
        let rn = self.stages.forward(feats, g, trace)?;
        let up = self.cfg.upsample;
        let main = self.main.forward(&rn, up)?;
        let aux = self.aux.forward(&rn, up)?;
        record_pyramid(trace, &main, "");
        record_pyramid(trace, &aux, "_aux");
        // Free the coarse levels and stage maps early: the full-resolution branches below are the memory peak.
        drop(rn);

        // Depth branch: neck -> full-resolution upsample -> UV -> output_conv2.
        let m = self.output_conv1.forward(&main[3])?;
        drop(main);
        let m = add_pos_embed(&upsample_bilinear_ac(&m, g.h, g.w, up)?, g.h, g.w)?;
        let logits = self.output_conv2.forward(&m)?;
        let depth = channel(&logits, 0)?.exp()?;
        let depth_conf = (channel(&logits, 1)?.exp()? + 1.0)?;

        // Ray branch: only the finest aux level is used (levels 0-2 have no effect on the outputs).
        let mut a = aux[3].clone();
        for c in &self.output_conv1_aux[AUX_LEVELS - 1] {
            a = c.forward(&a)?;
        }
        let a = add_pos_embed(&a, g.h, g.w)?;
        let ray_logits = self.output_conv2_aux[AUX_LEVELS - 1].forward(&a)?.permute((0, 2, 3, 1))?;
        let ray = ray_logits.narrow(3, 0, 6)?.contiguous()?;
        let ray_conf = (ray_logits.narrow(3, 6, 1)?.squeeze(3)?.exp()? + 1.0)?;
        Ok(vec![depth, depth_conf, ray, ray_conf])
    }
}

// ------------------------------------------------------------------------------------------------------------------
// DPT (metric / mono) with sky head
// ------------------------------------------------------------------------------------------------------------------

/// Outputs of `Dpt::forward`.
#[derive(Clone, Debug)]
pub struct DptOutput {
    /// [B·S, H, W], exp-activated (before any sky filling).
    pub depth: Tensor,
    /// [B·S, H, W], relu-activated sky score (≥ 0.5 means sky for the API, < 0.3 non-sky for the fills).
    pub sky: Tensor,
}

/// Single-head DPT with a sky head (spec c.2): no head norm, no UV embedding.
#[derive(Clone, Debug)]
pub struct Dpt {
    cfg: DptConfig,
    stages: StageStack,
    main: FusionChain,
    output_conv1: Conv2d,
    output_conv2: OutputConv2,
    sky_output_conv2: OutputConv2,
}

impl Dpt {
    /// `vb` at the head prefix. `cfg.output_dim` must be 1 (the released metric/mono heads).
    pub fn new(vb: VarBuilder, cfg: &DptConfig) -> anyhow::Result<Self> {
        cfg.validate()?;
        ensure!(cfg.output_dim == 1, "DPT (metric/mono) needs output_dim 1, got {}", cfg.output_dim);
        let f = cfg.features;
        let scratch = vb.pp("scratch");
        Ok(Self {
            cfg: cfg.clone(),
            stages: StageStack::new(cfg, false, false, &vb)?,
            main: FusionChain::new(f, "", &scratch)?,
            output_conv1: conv(f, f / 2, 3, 1, true, scratch.pp("output_conv1"))?,
            output_conv2: OutputConv2::new(f / 2, 1, &scratch.pp("output_conv2"), None)?,
            sky_output_conv2: OutputConv2::new(f / 2, 1, &scratch.pp("sky_output_conv2"), None)?,
        })
    }

    pub fn config(&self) -> &DptConfig {
        &self.cfg
    }

    pub fn forward(&self, feats: &[Tensor], ph: usize, pw: usize, h: usize, w: usize) -> anyhow::Result<DptOutput> {
        Ok(self.forward_impl(feats, ph, pw, h, w, false)?.0)
    }

    pub fn forward_traced(&self, feats: &[Tensor], ph: usize, pw: usize, h: usize, w: usize) -> anyhow::Result<(DptOutput, Trace)> {
        let (out, trace) = self.forward_impl(feats, ph, pw, h, w, true)?;
        Ok((out, trace.unwrap_or_default()))
    }

    fn forward_impl(
        &self,
        feats: &[Tensor],
        ph: usize,
        pw: usize,
        h: usize,
        w: usize,
        traced: bool,
    ) -> anyhow::Result<(DptOutput, Option<Trace>)> {
        let head = self.clone();
        let (o, trace) = run_chunked("head", &self.cfg, feats, (ph, pw, h, w), traced, Arc::new(move |chunk, g, _, trace| {
            let m = full_resolution_neck(&head.stages, &head.main, &head.output_conv1, chunk, g, head.cfg.upsample, trace)?;
            let depth = channel(&head.output_conv2.forward(&m)?, 0)?.exp()?;
            let sky = channel(&head.sky_output_conv2.forward(&m)?, 0)?.relu()?;
            Ok(vec![depth, sky])
        }))?;
        let [depth, sky]: [Tensor; 2] = o.try_into().map_err(|_| anyhow::anyhow!("DPT: wrong output count"))?;
        Ok((DptOutput { depth, sky }, trace))
    }
}

// ------------------------------------------------------------------------------------------------------------------
// GSDPT
// ------------------------------------------------------------------------------------------------------------------

/// Outputs of `GsDpt::forward`.
#[derive(Clone, Debug)]
pub struct GsDptOutput {
    /// [B·S, H, W, output_dim − 1], linear.
    pub raw_gs: Tensor,
    /// [B·S, H, W], sigmoid of the last channel.
    pub raw_gs_conf: Tensor,
}

/// The Gaussian-parameter head (spec c.3): DPT without head norm, with UV embedding and an image merger.
#[derive(Clone, Debug)]
pub struct GsDpt {
    cfg: DptConfig,
    stages: StageStack,
    main: FusionChain,
    output_conv1: Conv2d,
    output_conv2: OutputConv2,
    images_merger: Vec<Conv2d>,
}

impl GsDpt {
    /// `vb` at the GS head prefix (e.g. `model.gs_head`); `cfg.output_dim` = raw channels + 1 (38 for sh_degree 2).
    pub fn new(vb: VarBuilder, cfg: &DptConfig) -> anyhow::Result<Self> {
        cfg.validate()?;
        ensure!(cfg.output_dim >= 2, "GSDPT needs at least 2 output channels, got {}", cfg.output_dim);
        let f = cfg.features;
        let scratch = vb.pp("scratch");
        let merger_out = f / 2;
        let widths = [3, merger_out / 4, merger_out / 2, merger_out];
        let images_merger = (0..3)
            .map(|i| conv(widths[i], widths[i + 1], 3, 1, true, vb.pp(format!("images_merger.{}", 2 * i))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            stages: StageStack::new(cfg, false, true, &vb)?,
            main: FusionChain::new(f, "", &scratch)?,
            output_conv1: conv(f, f / 2, 3, 1, true, scratch.pp("output_conv1"))?,
            output_conv2: OutputConv2::new(f / 2, cfg.output_dim, &scratch.pp("output_conv2"), None)?,
            images_merger,
        })
    }

    pub fn config(&self) -> &DptConfig {
        &self.cfg
    }

    /// `images`: the ImageNet-normalised network input [B·S, 3, H, W].
    pub fn forward(&self, feats: &[Tensor], images: &Tensor, ph: usize, pw: usize, h: usize, w: usize) -> anyhow::Result<GsDptOutput> {
        Ok(self.forward_impl(feats, images, ph, pw, h, w, false)?.0)
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_impl(
        &self,
        feats: &[Tensor],
        images: &Tensor,
        ph: usize,
        pw: usize,
        h: usize,
        w: usize,
        traced: bool,
    ) -> anyhow::Result<(GsDptOutput, Option<Trace>)> {
        let n = feats.first().map(|f| f.dim(0)).transpose()?.unwrap_or(0);
        let dims = images.dims();
        if dims != [n, 3, h, w] {
            bail!("GSDPT images have shape {dims:?}, expected [{n}, 3, {h}, {w}]");
        }
        let (head, images) = (self.clone(), images.clone());
        let (o, trace) = run_chunked("gaussian head", &self.cfg, feats, (ph, pw, h, w), traced, Arc::new(move |chunk, g, (s0, len), trace| {
            let m = full_resolution_neck(&head.stages, &head.main, &head.output_conv1, chunk, g, head.cfg.upsample, trace)?;
            let m = (m + head.merge_images(&images.narrow(0, s0, len)?)?)?;
            let m = add_pos_embed(&m, g.h, g.w)?;
            let logits = head.output_conv2.forward(&m)?.permute((0, 2, 3, 1))?;
            let c = head.cfg.output_dim;
            let raw = logits.narrow(3, 0, c - 1)?.contiguous()?;
            let conf = candle_nn::ops::sigmoid(&logits.narrow(3, c - 1, 1)?.squeeze(3)?)?;
            Ok(vec![raw, conf])
        }))?;
        let [raw_gs, raw_gs_conf]: [Tensor; 2] = o.try_into().map_err(|_| anyhow::anyhow!("GSDPT: wrong output count"))?;
        Ok((GsDptOutput { raw_gs, raw_gs_conf }, trace))
    }

    fn merge_images(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = images.clone();
        for c in &self.images_merger {
            x = gelu_erf(&c.forward(&x)?)?;
        }
        Ok(x)
    }
}

