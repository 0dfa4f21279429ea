//! The DPT-style dense heads of DA3 (spec c.1-c.3): `DualDpt` (depth + ray, any-view models), `Dpt` (depth + sky,
//! metric/mono models) and `GsDpt` (raw Gaussian parameters, giant). All three share the same building blocks:
//! per-stage projection + resize, `layer*_rn` adapters, the RefineNet fusion chain (RCU + bilinear upsample) and the
//! UV positional embedding. The mono sky filling (spec b.4 step 4) and the nested metric combination (spec f.3) are
//! post-processing functions at the end of this file.
//!
//! Everything is written with differentiable candle ops (hand-written LayerNorm, conv2d, conv_transpose2d). The
//! bilinear upsample lives in `upsample_bilinear_ac` alone: candle's fused op (fast, no backward in candle 0.11.1)
//! or, with `UpsampleMode::Matmul`, the differentiable `Mh·X·Mwᵀ` form.

use anyhow::{bail, ensure, Context};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;

use super::ops::{Conv2d, PatchConvTranspose2d};

/// LayerNorm epsilon of every norm inside the heads (PyTorch default).
pub const HEAD_LN_EPS: f64 = 1e-5;
/// Scale of the UV positional embedding added to feature maps.
const POS_EMBED_RATIO: f32 = 0.1;
/// Base frequency of the UV sin/cos embedding.
const POS_EMBED_OMEGA0: f32 = 100.0;
/// Hidden width of every `output_conv2*` sequence.
const HEAD_HIDDEN: usize = 32;

/// Named intermediate tensors of one head forward (for parity tests); keys follow the fixture names without the
/// `head.` prefix (`stage{j}`, `rn{j}`, `fuse{4,3,2}`, `fuse{4,3,2}_aux`).
pub use super::Trace;

/// Sizes of a DPT head, constructed from explicit numbers (the presets are mapped by the caller).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DptConfig {
    /// Channels of the backbone features fed to the head (2·D with cat-token, D without).
    pub dim_in: usize,
    /// Width of the fusion chain (`features`).
    pub features: usize,
    /// Channels after each stage's 1×1 projection.
    pub out_channels: [usize; 4],
    /// Channels of the last 1×1 conv of `output_conv2`: DualDPT 2, DPT 1, GSDPT 38.
    pub output_dim: usize,
    /// ViT patch size (14 for every DA3 model).
    pub patch_size: usize,
    /// Views processed at once along B·S (the reference uses 8); has no numerical effect.
    pub chunk_size: usize,
    /// How the bilinear upsamples run (inference: `Native`; gradients through the head: `Matmul`).
    pub upsample: UpsampleMode,
}

/// Implementation of the bilinear (align_corners=True) upsamples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum UpsampleMode {
    /// candle's `upsample_bilinear2d`: fast, but candle 0.11.1 has no backward for it.
    #[default]
    Native,
    /// `Mh·X·Mwᵀ` with fixed interpolation matrices: differentiable, costs O(h·H·W) per channel.
    Matmul,
}

impl DptConfig {
    pub fn new(dim_in: usize, features: usize, out_channels: [usize; 4], output_dim: usize) -> Self {
        Self { dim_in, features, out_channels, output_dim, patch_size: 14, chunk_size: 8, upsample: UpsampleMode::Native }
    }

    fn validate(&self) -> anyhow::Result<()> {
        // features/2 carries a UV embedding (needs a multiple of 4) and GSDPT's merger starts at features/8.
        ensure!(self.features % 8 == 0 && self.features > 0, "DptConfig: features {} must be a multiple of 8", self.features);
        ensure!(self.chunk_size > 0, "DptConfig: chunk_size must be positive");
        ensure!(self.patch_size > 0, "DptConfig: patch_size must be positive");
        for (j, oc) in self.out_channels.iter().enumerate() {
            ensure!(oc % 4 == 0, "DptConfig: out_channels[{j}] = {oc} must be divisible by 4 (UV embedding)");
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------------------------
// Shared primitives
// ------------------------------------------------------------------------------------------------------------------

/// LayerNorm over the last dimension with an explicit eps, built from differentiable ops
/// (the fused `candle_nn::LayerNorm` path records no gradient).
#[derive(Clone, Debug)]
pub struct DiffLayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl DiffLayerNorm {
    pub fn new(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self { weight: vb.get(size, "weight")?, bias: vb.get(size, "bias")?, eps })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps as f32)
    }

    /// LayerNorm over the channel axis of an NCHW map (the reference permutes to NHWC and back).
    fn forward_channels(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward(&x.permute((0, 2, 3, 1))?)?.permute((0, 3, 1, 2))
    }
}

/// Bilinear resize with `align_corners=True` of an NCHW map to h×w: the single place that upsamples.
pub fn upsample_bilinear_ac(x: &Tensor, h: usize, w: usize, mode: UpsampleMode) -> candle_core::Result<Tensor> {
    // candle's own op has no backward: a tracked input always takes the differentiable form
    let mode = if x.track_op() { UpsampleMode::Matmul } else { mode };
    match mode {
        // candle's identity shortcut copies the raw buffer, so hand it a contiguous tensor.
        UpsampleMode::Native => x.contiguous()?.upsample_bilinear2d(h, w, true),
        UpsampleMode::Matmul => {
            let (n, c, hi, wi) = x.dims4()?;
            let mw_t = bilinear_matrix(wi, w, x.device())?.t()?.to_dtype(x.dtype())?; // [wi, w]
            let mh = bilinear_matrix(hi, h, x.device())?.to_dtype(x.dtype())?; // [h, hi]
            let y = x.reshape((n * c * hi, wi))?.matmul(&mw_t)?.reshape((n * c, hi, w))?;
            mh.broadcast_matmul(&y)?.reshape((n, c, h, w))
        }
    }
}

/// [n_out, n_in] linear-interpolation matrix of a 1-D resize with align_corners=True.
fn bilinear_matrix(n_in: usize, n_out: usize, device: &Device) -> candle_core::Result<Tensor> {
    let mut m = vec![0f32; n_out * n_in];
    let scale = if n_out > 1 { (n_in - 1) as f64 / (n_out - 1) as f64 } else { 0.0 };
    for o in 0..n_out {
        let src = scale * o as f64;
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let frac = (src - i0 as f64).clamp(0.0, 1.0);
        m[o * n_in + i0] += (1.0 - frac) as f32;
        m[o * n_in + i1] += frac as f32;
    }
    Tensor::from_vec(m, (n_out, n_in), device)
}

/// `torch.linspace(start, end, steps)` in f32, including its two-sided evaluation (first half from `start`, second
/// half from `end`), so the UV grid matches the reference to the last bit in most places.
fn linspace_f32(start: f64, end: f64, steps: usize) -> Vec<f32> {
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
fn uv_pos_embed_parts(
    channels: usize,
    h: usize,
    w: usize,
    img_h: usize,
    img_w: usize,
    device: &Device,
) -> anyhow::Result<(Tensor, Tensor)> {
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
    let half = channels / 2;
    let pe_u = Tensor::from_vec(sincos(&u), (1, half, 1, w), device)?;
    let pe_v = Tensor::from_vec(sincos(&v), (1, half, h, 1), device)?;
    Ok((pe_u, pe_v))
}

/// `x + 0.1·pe` for an NCHW map (the reference's `_add_pos_embed`), adding each half of the embedding by
/// broadcasting so that no full-size embedding tensor is built.
fn add_pos_embed(x: &Tensor, img_h: usize, img_w: usize) -> anyhow::Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    let (pe_u, pe_v) = uv_pos_embed_parts(c, h, w, img_h, img_w, x.device())?;
    let half = c / 2;
    let first = x.narrow(1, 0, half)?.broadcast_add(&pe_u.to_dtype(x.dtype())?)?;
    let second = x.narrow(1, half, half)?.broadcast_add(&pe_v.to_dtype(x.dtype())?)?;
    Ok(Tensor::cat(&[first, second], 1)?)
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, bias: bool, vb: VarBuilder) -> candle_core::Result<Conv2d> {
    Conv2d::new(vb, cin, cout, k, stride, k / 2, bias)
}

// ------------------------------------------------------------------------------------------------------------------
// Stages: token map -> projection (+UV) -> resize -> layer*_rn
// ------------------------------------------------------------------------------------------------------------------

/// Per-stage spatial resize (x4, x2, x1, /2 relative to the patch grid).
#[derive(Clone, Debug)]
enum Resize {
    Up(PatchConvTranspose2d),
    Identity,
    Down(Conv2d),
}

impl Resize {
    fn new(stage: usize, ch: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let up = |k: usize| PatchConvTranspose2d::new(vb.clone(), ch, ch, k).map(Resize::Up);
        match stage {
            0 => up(4),
            1 => up(2),
            2 => Ok(Resize::Identity),
            _ => conv(ch, ch, 3, 2, true, vb.clone()).map(Resize::Down),
        }
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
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
struct StageStack {
    norm: Option<DiffLayerNorm>,
    projects: Vec<Conv2d>,
    resize: Vec<Resize>,
    layer_rn: Vec<Conv2d>,
    pos_embed: bool,
}

impl StageStack {
    fn new(cfg: &DptConfig, head_norm: bool, pos_embed: bool, vb: &VarBuilder) -> candle_core::Result<Self> {
        let norm = if head_norm { Some(DiffLayerNorm::new(cfg.dim_in, HEAD_LN_EPS, vb.pp("norm"))?) } else { None };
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
    fn forward(&self, feats: &[Tensor], g: &ImageGeom, trace: &mut Option<Trace>) -> anyhow::Result<Vec<Tensor>> {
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
            record(trace, format!("stage{j}"), &x);
            let x = self.layer_rn[j].forward(&x)?;
            record(trace, format!("rn{j}"), &x);
            out.push(x);
        }
        Ok(out)
    }
}

fn record(trace: &mut Option<Trace>, key: String, t: &Tensor) {
    if let Some(map) = trace.as_mut() {
        map.insert(key, t.clone());
    }
}

/// Image and patch-grid sizes of one forward.
#[derive(Clone, Copy, Debug)]
struct ImageGeom {
    ph: usize,
    pw: usize,
    h: usize,
    w: usize,
}

impl ImageGeom {
    fn new(ph: usize, pw: usize, h: usize, w: usize, patch: usize) -> anyhow::Result<Self> {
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
struct ResidualConvUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualConvUnit {
    fn new(features: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            conv1: conv(features, features, 3, 1, true, vb.pp("conv1"))?,
            conv2: conv(features, features, 3, 1, true, vb.pp("conv2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(&x.relu()?)?.relu()?)?;
        y + x
    }
}

/// out_conv(up(RCU2(top + RCU1(lateral)))); refinenet4 has no RCU1 and no lateral input.
#[derive(Clone, Debug)]
struct FusionBlock {
    rcu1: Option<ResidualConvUnit>,
    rcu2: ResidualConvUnit,
    out_conv: Conv2d,
}

impl FusionBlock {
    fn new(features: usize, has_residual: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let rcu1 = if has_residual { Some(ResidualConvUnit::new(features, vb.pp("resConfUnit1"))?) } else { None };
        Ok(Self {
            rcu1,
            rcu2: ResidualConvUnit::new(features, vb.pp("resConfUnit2"))?,
            out_conv: conv(features, features, 1, 1, true, vb.pp("out_conv"))?,
        })
    }

    /// `size = None` doubles the resolution (the reference's scale_factor 2).
    fn forward(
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
struct FusionChain {
    /// Index k holds refinenet{k+1}.
    blocks: Vec<FusionBlock>,
}

impl FusionChain {
    fn new(features: usize, suffix: &str, scratch: &VarBuilder) -> candle_core::Result<Self> {
        let blocks = (1..=4)
            .map(|k| FusionBlock::new(features, k != 4, scratch.pp(format!("refinenet{k}{suffix}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { blocks })
    }

    /// `rn` = [l1_rn, l2_rn, l3_rn, l4_rn]. Returns the pyramid [r4, r3, r2, r1] (coarse to fine).
    fn forward(&self, rn: &[Tensor], up: UpsampleMode) -> candle_core::Result<Vec<Tensor>> {
        let hw = |t: &Tensor| t.dims4().map(|(_, _, h, w)| (h, w));
        let r4 = self.blocks[3].forward(&rn[3], None, Some(hw(&rn[2])?), up)?;
        let r3 = self.blocks[2].forward(&r4, Some(&rn[2]), Some(hw(&rn[1])?), up)?;
        let r2 = self.blocks[1].forward(&r3, Some(&rn[1]), Some(hw(&rn[0])?), up)?;
        let r1 = self.blocks[0].forward(&r2, Some(&rn[0]), None, up)?;
        Ok(vec![r4, r3, r2, r1])
    }
}

fn record_pyramid(trace: &mut Option<Trace>, pyr: &[Tensor], suffix: &str) {
    for (level, t) in [4, 3, 2].iter().zip(pyr) {
        record(trace, format!("fuse{level}{suffix}"), t);
    }
}

// ------------------------------------------------------------------------------------------------------------------
// Output sequences
// ------------------------------------------------------------------------------------------------------------------

/// `output_conv2*`: Conv3×3(cin→32) [→ LN(32) over channels] → ReLU → Conv1×1(32→cout).
#[derive(Clone, Debug)]
struct OutputConv2 {
    conv0: Conv2d,
    norm: Option<DiffLayerNorm>,
    conv_out: Conv2d,
}

impl OutputConv2 {
    /// Without LN the Sequential indices are {0, 2}; with LN (Permute, LN, Permute, ReLU) they are {0, 2, 5}.
    /// `norm_vb` is where the LN lives (the release stores the aux LN once, see `DualDpt::new`).
    fn new(cin: usize, cout: usize, vb: &VarBuilder, norm_vb: Option<VarBuilder>) -> candle_core::Result<Self> {
        let conv0 = conv(cin, HEAD_HIDDEN, 3, 1, true, vb.pp("0"))?;
        let (norm, out_idx) = match norm_vb {
            Some(nvb) => (Some(DiffLayerNorm::new(HEAD_HIDDEN, HEAD_LN_EPS, nvb)?), "5"),
            None => (None, "2"),
        };
        let conv_out = conv(HEAD_HIDDEN, cout, 1, 1, true, vb.pp(out_idx))?;
        Ok(Self { conv0, norm, conv_out })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut y = self.conv0.forward(x)?;
        if let Some(norm) = &self.norm {
            y = norm.forward_channels(&y)?;
        }
        self.conv_out.forward(&y.relu()?)
    }
}

/// Runs `f` on chunks of `chunk` views along dim 0 of every input and concatenates each output field.
/// The single-chain part of DPT and GSDPT: stages, main fusion chain, `output_conv1`, then the bilinear
/// upsample to the image size.
fn full_resolution_neck(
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

fn chunked<F>(n: usize, chunk: usize, mut f: F) -> anyhow::Result<(Vec<Tensor>, Option<Trace>)>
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

fn check_feats(feats: &[Tensor], dim_in: usize) -> anyhow::Result<usize> {
    ensure!(feats.len() == 4, "DPT head expects 4 feature levels, got {}", feats.len());
    let (n, np, c) = feats[0].dims3().context("DPT head input 0 must be [B·S, Np, C]")?;
    for (j, f) in feats.iter().enumerate() {
        let d = f.dims3().with_context(|| format!("DPT head input {j} must be [B·S, Np, C]"))?;
        ensure!(d == (n, np, c), "DPT head input {j} has shape {:?}, input 0 has {:?}", f.dims(), feats[0].dims());
    }
    ensure!(c == dim_in, "DPT head inputs have {c} channels, the head was built for {dim_in}");
    Ok(n)
}

fn narrow_all(feats: &[Tensor], s0: usize, len: usize) -> candle_core::Result<Vec<Tensor>> {
    feats.iter().map(|f| f.narrow(0, s0, len)).collect()
}

/// Channel `i` of an NCHW map as [N, H, W].
fn channel(x: &Tensor, i: usize) -> candle_core::Result<Tensor> {
    x.narrow(1, i, 1)?.squeeze(1)
}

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
        let n = check_feats(feats, self.cfg.dim_in)?;
        let g = ImageGeom::new(ph, pw, h, w, self.cfg.patch_size)?;
        let (o, trace) = chunked(n, self.cfg.chunk_size, |s0, len| {
            let mut trace = traced.then(Trace::new);
            let o = self.forward_chunk(&narrow_all(feats, s0, len)?, &g, &mut trace)?;
            Ok((o, trace))
        })?;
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
        let n = check_feats(feats, self.cfg.dim_in)?;
        let g = ImageGeom::new(ph, pw, h, w, self.cfg.patch_size)?;
        let (o, trace) = chunked(n, self.cfg.chunk_size, |s0, len| {
            let mut trace = traced.then(Trace::new);
            let chunk = narrow_all(feats, s0, len)?;
            let m = full_resolution_neck(&self.stages, &self.main, &self.output_conv1, &chunk, &g, self.cfg.upsample, &mut trace)?;
            let depth = channel(&self.output_conv2.forward(&m)?, 0)?.exp()?;
            let sky = channel(&self.sky_output_conv2.forward(&m)?, 0)?.relu()?;
            Ok((vec![depth, sky], trace))
        })?;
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
        let n = check_feats(feats, self.cfg.dim_in)?;
        let g = ImageGeom::new(ph, pw, h, w, self.cfg.patch_size)?;
        let dims = images.dims();
        if dims != [n, 3, h, w] {
            bail!("GSDPT images have shape {dims:?}, expected [{n}, 3, {h}, {w}]");
        }
        let (o, trace) = chunked(n, self.cfg.chunk_size, |s0, len| {
            let mut trace = traced.then(Trace::new);
            let chunk = narrow_all(feats, s0, len)?;
            let m = full_resolution_neck(&self.stages, &self.main, &self.output_conv1, &chunk, &g, self.cfg.upsample, &mut trace)?;
            let m = (m + self.merge_images(&images.narrow(0, s0, len)?)?)?;
            let m = add_pos_embed(&m, g.h, g.w)?;
            let logits = self.output_conv2.forward(&m)?.permute((0, 2, 3, 1))?;
            let c = self.cfg.output_dim;
            let raw = logits.narrow(3, 0, c - 1)?.contiguous()?;
            let conf = candle_nn::ops::sigmoid(&logits.narrow(3, c - 1, 1)?.squeeze(3)?)?;
            Ok((vec![raw, conf], trace))
        })?;
        let [raw_gs, raw_gs_conf]: [Tensor; 2] = o.try_into().map_err(|_| anyhow::anyhow!("GSDPT: wrong output count"))?;
        Ok((GsDptOutput { raw_gs, raw_gs_conf }, trace))
    }

    fn merge_images(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = images.clone();
        for c in &self.images_merger {
            x = c.forward(&x)?.gelu_erf()?;
        }
        Ok(x)
    }
}

// ------------------------------------------------------------------------------------------------------------------
// Post-processing: mono sky filling (spec b.4 step 4) and the nested metric combination (spec f.3)
// ------------------------------------------------------------------------------------------------------------------

/// Threshold below which a sky score counts as non-sky.
pub const NON_SKY_THRESHOLD: f32 = 0.3;
/// Above this many values the reference quantiles run on a random subsample of this size.
pub const QUANTILE_MAX_SAMPLES: usize = 100_000;
/// Upper bound of the nested model's sky depth.
pub const NESTED_SKY_DEPTH: f32 = 200.0;

/// `torch.quantile(values, q)` with linear interpolation. For more than `QUANTILE_MAX_SAMPLES` values the reference
/// draws a random subsample (torch RNG); here the subsample comes from `rng` (uniform indices with replacement, as
/// `torch.randint` does), so only small inputs reproduce the reference exactly.
pub fn quantile_subsampled<R: rand::Rng>(values: &[f32], q: f64, rng: &mut R) -> anyhow::Result<f32> {
    ensure!(!values.is_empty(), "quantile of an empty set");
    ensure!((0.0..=1.0).contains(&q), "quantile level {q} outside [0, 1]");
    let mut v: Vec<f32> = if values.len() > QUANTILE_MAX_SAMPLES {
        (0..QUANTILE_MAX_SAMPLES).map(|_| values[rng.random_range(0..values.len())]).collect()
    } else {
        values.to_vec()
    };
    ensure!(v.iter().all(|x| !x.is_nan()), "quantile input contains NaN");
    v.sort_by(|a, b| a.total_cmp(b));
    // rank = q·(n−1), then linear interpolation between the neighbours. torch.quantile agrees with this to within
    // one f32 ulp (its internal rounding of rank/lerp is not reproduced).
    let rank = q * (v.len() - 1) as f64;
    let lo = rank.floor() as usize;
    let hi = rank.ceil() as usize;
    let frac = (rank - lo as f64) as f32;
    Ok(v[lo] + frac * (v[hi] - v[lo]))
}

fn host_vec(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

/// Mono sky filling: with ns = sky < 0.3, if there are more than 10 non-sky and more than 10 sky pixels, every sky
/// pixel's depth becomes the 0.99 quantile of the non-sky depths (over all views together). `depth` and `sky` have the
/// same shape; returns the filled depth (unchanged when either count is ≤ 10).
pub fn mono_sky_fill<R: rand::Rng>(depth: &Tensor, sky: &Tensor, rng: &mut R) -> anyhow::Result<Tensor> {
    ensure!(depth.dims() == sky.dims(), "sky fill: depth {:?} and sky {:?} differ in shape", depth.dims(), sky.dims());
    let d = host_vec(depth)?;
    let s = host_vec(sky)?;
    let non_sky: Vec<f32> = d.iter().zip(&s).filter(|(_, &s)| s < NON_SKY_THRESHOLD).map(|(&d, _)| d).collect();
    let n_sky = d.len() - non_sky.len();
    if non_sky.len() <= 10 || n_sky <= 10 {
        return Ok(depth.clone());
    }
    let max_depth = quantile_subsampled(&non_sky, 0.99, rng)?;
    let filled: Vec<f32> = d.iter().zip(&s).map(|(&d, &s)| if s < NON_SKY_THRESHOLD { d } else { max_depth }).collect();
    Ok(Tensor::from_vec(filled, depth.dims(), depth.device())?.to_dtype(depth.dtype())?)
}

/// Result of `nested_combine`.
#[derive(Clone, Debug)]
pub struct NestedCombined {
    /// Metric depth [N, H, W]: the any-view depth × scale, sky filled.
    pub depth: Tensor,
    /// [N, H, W], sky pixels set to 1.
    pub depth_conf: Tensor,
    /// The least-squares scale applied to the any-view depth and to the translations.
    pub scale_factor: f32,
}

/// The nested combination of spec f.3 (steps 3-6) for N views. `depth`, `depth_conf`: the any-view outputs [N,H,W];
/// `metric_depth`, `metric_sky`: the metric head outputs [N,H,W] *after* its own mono sky filling; `focals`: the
/// any-view predicted (fx, fy) per view in pixels. The caller multiplies the extrinsic translations by
/// `scale_factor`.
pub fn nested_combine<R: rand::Rng>(
    depth: &Tensor,
    depth_conf: &Tensor,
    metric_depth: &Tensor,
    metric_sky: &Tensor,
    focals: &[(f32, f32)],
    rng: &mut R,
) -> anyhow::Result<NestedCombined> {
    let (n, h, w) = depth.dims3().context("nested: depth must be [N, H, W]")?;
    for (name, t) in [("depth_conf", depth_conf), ("metric depth", metric_depth), ("metric sky", metric_sky)] {
        ensure!(t.dims() == depth.dims(), "nested: {name} has shape {:?}, depth has {:?}", t.dims(), depth.dims());
    }
    ensure!(focals.len() == n, "nested: {} focal pairs for {n} views", focals.len());
    let d = host_vec(depth)?;
    let conf = host_vec(depth_conf)?;
    let sky = host_vec(metric_sky)?;
    let hw = h * w;
    // Step 3: metric depth in metres, using the any-view focal length (f32 as in the reference).
    let metric: Vec<f32> = host_vec(metric_depth)?
        .iter()
        .enumerate()
        .map(|(i, &m)| {
            let (fx, fy) = focals[i / hw];
            m * ((fx + fy) / 2.0 / 300.0)
        })
        .collect();
    let ns: Vec<bool> = sky.iter().map(|&s| s < NON_SKY_THRESHOLD).collect();
    let n_ns = ns.iter().filter(|&&b| b).count();
    ensure!(n_ns > 10, "nested: only {n_ns} non-sky pixels, need more than 10 for the scale alignment");
    // Step 4: median confidence over non-sky pixels, then the least-squares scale over the alignment mask.
    let conf_ns: Vec<f32> = conf.iter().zip(&ns).filter(|(_, &b)| b).map(|(&c, _)| c).collect();
    let c_med = quantile_subsampled(&conf_ns, 0.5, rng)?;
    let (mut num, mut den) = (0f64, 0f64);
    for i in 0..d.len() {
        if conf[i] >= c_med && ns[i] && metric[i] > 1e-2 && d[i] > 1e-3 {
            num += metric[i] as f64 * d[i] as f64;
            den += d[i] as f64 * d[i] as f64;
        }
    }
    let scale = (num / den.max(1e-12)) as f32;
    // Steps 5-6: scale, then fill the sky with min(q99(non-sky depth), 200) and confidence 1.
    let scaled: Vec<f32> = d.iter().map(|&x| x * scale).collect();
    let ns_depth: Vec<f32> = scaled.iter().zip(&ns).filter(|(_, &b)| b).map(|(&x, _)| x).collect();
    let sky_depth = quantile_subsampled(&ns_depth, 0.99, rng)?.min(NESTED_SKY_DEPTH);
    let out_depth: Vec<f32> = scaled.iter().zip(&ns).map(|(&x, &b)| if b { x } else { sky_depth }).collect();
    let out_conf: Vec<f32> = conf.iter().zip(&ns).map(|(&c, &b)| if b { c } else { 1.0 }).collect();
    let dev = depth.device();
    Ok(NestedCombined {
        depth: Tensor::from_vec(out_depth, (n, h, w), dev)?,
        depth_conf: Tensor::from_vec(out_conf, (n, h, w), dev)?,
        scale_factor: scale,
    })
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
    fn quantile_interpolates_linearly() {
        let mut rng = rand::rng();
        let v = [4.0f32, 1.0, 3.0, 2.0];
        assert_eq!(quantile_subsampled(&v, 0.5, &mut rng).unwrap(), 2.5);
        assert_eq!(quantile_subsampled(&v, 1.0, &mut rng).unwrap(), 4.0);
        assert!((quantile_subsampled(&v, 0.99, &mut rng).unwrap() - 3.97).abs() < 1e-6);
        assert!(quantile_subsampled(&[], 0.5, &mut rng).is_err());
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
