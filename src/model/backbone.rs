//! DINOv2 ViT with DA3's cross-view attention (`model.backbone.pretrained.*`).
//!
//! Blocks before `alt_start` attend within each view; from `alt_start` on, odd blocks attend over the
//! tokens of all views together. Before block `alt_start - 1` a reference view is chosen and moved to the
//! front; at block `alt_start` token 0 of every view becomes a camera token.

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::block::{Block, BlockOptions};
use super::ops::{Conv2d, LayerNorm};
use super::ref_view::{select_reference_view, RefViewStrategy};
use super::rope::RopeTables;
use super::{Recorder, Trace};
use crate::config::BackboneConfig;

/// DINOv2's historical +0.1 in the position-embedding scale factor.
pub const POS_EMBED_OFFSET: f64 = 0.1;

/// Features handed to the heads for one output layer (original view order).
#[derive(Debug, Clone)]
pub struct LayerFeatures {
    /// [S, Np, C] patch features (C = 2D with cat_token: raw local half, normalised global half)
    pub patches: Tensor,
    /// [S, C] un-normalised token 0
    pub camera_token: Tensor,
}

#[derive(Debug, Clone)]
pub struct BackboneOutput {
    pub layers: Vec<LayerFeatures>,
    /// index of the reference view in the input order (0 when no selection ran)
    pub reference_view: usize,
}

pub struct Backbone {
    cfg: BackboneConfig,
    patch_embed: Conv2d,
    cls_token: Tensor,
    camera_token: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

/// True for blocks that attend across views.
fn is_global(cfg: &BackboneConfig, i: usize) -> bool {
    matches!(cfg.alt_start, Some(s) if i >= s && i % 2 == 1)
}

fn starts_at(start: Option<usize>, i: usize) -> bool {
    matches!(start, Some(s) if i >= s)
}

impl Backbone {
    pub fn new(vb: VarBuilder, cfg: &BackboneConfig) -> Result<Self> {
        let d = cfg.embed_dim;
        let grid = cfg.img_size / cfg.patch_size;
        let patch_embed = Conv2d::new(vb.pp("patch_embed.proj"), 3, d, cfg.patch_size, cfg.patch_size, 0, true)?;
        let blocks = (0..cfg.depth)
            .map(|i| {
                let o = BlockOptions {
                    dim: d,
                    num_heads: cfg.num_heads,
                    ffn: cfg.ffn,
                    ffn_hidden: cfg.ffn_hidden(),
                    norm_eps: 1e-6,
                    qk_norm: starts_at(cfg.qknorm_start, i),
                };
                Block::new(vb.pp(format!("blocks.{i}")), &o)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_embed,
            cls_token: vb.get((1, 1, d), "cls_token")?,
            camera_token: match cfg.alt_start {
                Some(_) => Some(vb.get((1, 2, d), "camera_token")?),
                None => None,
            },
            pos_embed: vb.get((1, grid * grid + 1, d), "pos_embed")?,
            blocks,
            norm: LayerNorm::new(vb.pp("norm"), d, 1e-5)?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &BackboneConfig {
        &self.cfg
    }

    /// Learned position embedding resized to a ph x pw grid: [1, 1+Np, D] (see [`resize_pos_embed`]).
    pub fn interpolated_pos_embed(&self, ph: usize, pw: usize) -> Result<Tensor> {
        resize_pos_embed(&self.pos_embed, self.cfg.img_size / self.cfg.patch_size, ph, pw, POS_EMBED_OFFSET)
    }

    /// Patch embedding + cls token + position embedding: [S, 1+Np, D] from images [S, 3, H, W].
    pub fn embed(&self, images: &Tensor, trace: &mut Option<&mut Trace>) -> Result<Tensor> {
        let (s, _, h, w) = images.dims4()?;
        let p = self.cfg.patch_size;
        let (ph, pw) = (h / p, w / p);
        let d = self.cfg.embed_dim;
        let patches = self.patch_embed.forward(images)?.flatten_from(2)?.transpose(1, 2)?; // [S, Np, D]
        trace.record("bb.patch_embed", &patches);
        let cls = self.cls_token.broadcast_as((s, 1, d))?;
        let tokens = Tensor::cat(&[&cls, &patches], 1)?;
        // the reference skips the resize only for square inputs with the native patch count
        let pos = if ph * pw == (self.cfg.img_size / p).pow(2) && h == w {
            self.pos_embed.clone()
        } else {
            self.interpolated_pos_embed(ph, pw)?
        };
        trace.record("bb.pos_embed", &pos);
        let tokens = tokens.broadcast_add(&pos)?;
        trace.record("bb.tokens", &tokens.unsqueeze(0)?);
        Ok(tokens)
    }

    /// images: [S, 3, H, W] normalised. `camera_condition`: [S, D] camera-encoder tokens.
    pub fn forward(
        &self,
        images: &Tensor,
        camera_condition: Option<&Tensor>,
        strategy: RefViewStrategy,
        mut trace: Option<&mut Trace>,
    ) -> Result<BackboneOutput> {
        let (s, _, h, w) = images.dims4()?;
        let p = self.cfg.patch_size;
        let (ph, pw) = (h / p, w / p);
        let np = ph * pw;
        let d = self.cfg.embed_dim;
        let dev = images.device();
        let head_dim = self.cfg.head_dim();

        let mut x = self.embed(images, &mut trace)?;
        let rope_local = RopeTables::local(ph, pw, head_dim, dev)?.to_dtype(x.dtype())?;
        let rope_global = RopeTables::global(s, np, head_dim, dev)?.to_dtype(x.dtype())?;

        let mut local_x = x.clone();
        let mut order: Option<Vec<usize>> = None;
        let mut reference_view = 0;
        let mut outputs = Vec::with_capacity(4);
        for (i, blk) in self.blocks.iter().enumerate() {
            if let Some(alt) = self.cfg.alt_start {
                if i + 1 == alt && s >= 3 && camera_condition.is_none() {
                    let cls = x.narrow(1, 0, 1)?.squeeze(1)?;
                    trace.record("bb.cls_for_select", &cls.unsqueeze(0)?);
                    reference_view = select_reference_view(&cls, strategy)?;
                    let perm = reference_first_order(s, reference_view);
                    x = index_views(&x, &perm, dev)?;
                    local_x = index_views(&local_x, &perm, dev)?;
                    order = Some(perm);
                }
                if i == alt {
                    let tok = match camera_condition {
                        Some(c) => c.to_dtype(x.dtype())?.unsqueeze(1)?,
                        None => {
                            let cam = self.camera_token.as_ref().expect("camera token exists when alt_start is set");
                            let reference = cam.narrow(1, 0, 1)?;
                            let others = cam.narrow(1, 1, 1)?.broadcast_as((s - 1, 1, d))?;
                            Tensor::cat(&[&reference, &others.contiguous()?], 0)?
                        }
                    };
                    x = Tensor::cat(&[&tok, &x.narrow(1, 1, np)?], 1)?;
                }
            }
            let rope = starts_at(self.cfg.rope_start, i);
            if is_global(&self.cfg, i) {
                let joint = x.reshape((1, s * (np + 1), d))?;
                let out = run_block(blk, &joint, rope.then_some(&rope_global))?;
                x = out.reshape((s, np + 1, d))?;
            } else {
                x = run_block(blk, &x, rope.then_some(&rope_local))?;
                local_x = x.clone();
            }
            trace.record(&format!("bb.block{i}"), &x.unsqueeze(0)?);
            if self.cfg.out_layers.contains(&i) {
                let mut out_x = if self.cfg.cat_token { Tensor::cat(&[&local_x, &x], D::Minus1)? } else { x.clone() };
                if let Some(perm) = &order {
                    out_x = index_views(&out_x, &inverse_permutation(perm), dev)?;
                }
                outputs.push(out_x);
            }
        }
        if let Some(idx) = order.as_ref().map(|o| o[0]) {
            reference_view = idx;
        }
        let layers = outputs
            .into_iter()
            .map(|out_x| {
                let camera_token = out_x.narrow(1, 0, 1)?.squeeze(1)?;
                let tokens = out_x.narrow(1, 1, np)?;
                let patches = if self.cfg.cat_token {
                    let local = tokens.narrow(D::Minus1, 0, d)?;
                    let global = self.norm.forward(&tokens.narrow(D::Minus1, d, d)?)?;
                    Tensor::cat(&[&local, &global], D::Minus1)?
                } else {
                    self.norm.forward(&tokens)?
                };
                Ok(LayerFeatures { patches, camera_token })
            })
            .collect::<Result<Vec<_>>>()?;
        for (j, l) in layers.iter().enumerate() {
            trace.record(&format!("bb.feat{j}"), &l.patches.unsqueeze(0)?);
            trace.record(&format!("bb.camtok{j}"), &l.camera_token.unsqueeze(0)?);
        }
        Ok(BackboneOutput { layers, reference_view })
    }
}

/// One transformer block. While training (the input records a graph) the block is checkpointed: only its input is
/// kept and its activations are recomputed in the backward, which takes a training step's backbone memory from
/// ~56 token-sized tensors per block to one.
fn run_block(blk: &Block, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
    if !x.track_op() {
        return blk.forward(x, rope);
    }
    let (blk, rope) = (blk.clone(), rope.cloned());
    let piece: crate::model::checkpoint::Piece = std::sync::Arc::new(move |ins: &[Tensor]| Ok(vec![blk.forward(&ins[0], rope.as_ref())?]));
    let mut out = crate::model::checkpoint::checkpoint("backbone", std::slice::from_ref(x), piece).map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
    Ok(out.remove(0))
}

/// [b, 0, 1, .., b-1, b+1, ..]: the reference view first, the others in their order.
pub fn reference_first_order(s: usize, b: usize) -> Vec<usize> {
    std::iter::once(b).chain((0..s).filter(|&i| i != b)).collect()
}

fn inverse_permutation(perm: &[usize]) -> Vec<usize> {
    let mut inv = vec![0; perm.len()];
    for (pos, &src) in perm.iter().enumerate() {
        inv[src] = pos;
    }
    inv
}

fn index_views(x: &Tensor, order: &[usize], dev: &Device) -> Result<Tensor> {
    let idx = Tensor::from_vec(order.iter().map(|&i| i as u32).collect::<Vec<_>>(), order.len(), dev)?;
    x.index_select(&idx, 0)
}

/// A learned position-embedding table [1, 1+m², D] (class row first, then an m x m grid) resized to a ph x pw grid
/// with PyTorch's bicubic ([`bicubic_weights`] with `offset`: DINOv2's original +0.1, or 0 for a resize to an
/// explicit size as HF's Dinov2 does): [1, 1+ph·pw, D]. The resize is two products with fixed tap matrices
/// (`Wy · grid · Wxᵀ`), so the table keeps its gradient at any input size. The m x m grid itself is returned unchanged.
pub fn resize_pos_embed(table: &Tensor, m: usize, ph: usize, pw: usize, offset: f64) -> Result<Tensor> {
    if ph == m && pw == m {
        return Ok(table.clone());
    }
    let d = table.dim(2)?;
    let dev = table.device();
    let dt = table.dtype();
    let taps = |out: usize| -> Result<Tensor> {
        let mut w = vec![0f32; out * m];
        for (o, t) in bicubic_weights(m, out, offset).iter().enumerate() {
            for &(i, wt) in t {
                w[o * m + i] += wt;
            }
        }
        Tensor::from_vec(w, (out, m), dev)?.to_dtype(dt)
    };
    let cls = table.narrow(1, 0, 1)?;
    let grid = table.narrow(1, 1, m * m)?.reshape((m, m * d))?;
    let rows = taps(ph)?.matmul(&grid)?.reshape((ph, m, d))?; // [ph, m, d]
    let cells = taps(pw)?.unsqueeze(0)?.broadcast_as((ph, pw, m))?.contiguous()?.matmul(&rows)?; // [ph, pw, d]
    Tensor::cat(&[cls, cells.reshape((1, ph * pw, d))?], 1)
}

/// PyTorch's bicubic (a = -0.75, align_corners=False, clamped borders) when a scale factor is given:
/// `src = (dst + 0.5) * in / (out + offset) - 0.5`. Returns the 4 taps per output index.
pub fn bicubic_weights(input: usize, output: usize, offset: f64) -> Vec<[(usize, f32); 4]> {
    const A: f64 = -0.75;
    let cubic1 = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0; // |x| <= 1
    let cubic2 = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A; // 1 < |x| < 2
    let scale = input as f64 / (output as f64 + offset);
    (0..output)
        .map(|o| {
            let src = (o as f64 + 0.5) * scale - 0.5;
            let f = src.floor();
            let t = src - f;
            let w = [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)];
            let mut taps = [(0usize, 0f32); 4];
            for k in 0..4 {
                let idx = (f as i64 - 1 + k as i64).clamp(0, input as i64 - 1) as usize;
                taps[k] = (idx, w[k] as f32);
            }
            taps
        })
        .collect()
}
