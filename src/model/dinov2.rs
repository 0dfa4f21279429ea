//! A plain DINOv2 ViT (no cross-view attention): the global image features behind the viewpoint scheduler's
//! overlap scores (paper §3.3, `o(i, j) = cos(DINOv2(I_i), DINOv2(I_j))`, see `train::overlap`).
//!
//! Weights come in the Hugging Face `Dinov2Model` layout (`facebook/dinov2-small` by default, or a folder with
//! `config.json` + `model.safetensors`, e.g. the one `scripts/fetch_dinov2_weights.sh` makes), read strictly: a
//! missing, unexpected or wrongly shaped tensor is an error naming the HF key. The network is the backbone's own
//! [`Block`] and embedding code: the HF keys are seen through a renaming backend that also concatenates HF's
//! separate query/key/value projections into the block's `qkv`. A DA3 checkpoint can serve instead
//! ([`Dinov2::from_da3`]): its backbone's within-view blocks, before the camera token replaces token 0.
//!
//! The feature of an image is the CLS token after the final layernorm (HF's `pooler_output`). Images are prepared
//! as facebook/dinov2-small's HF image processor (`BitImageProcessor`) does: convert to RGB, resize the shortest
//! edge to 256 with PIL's bicubic filter (the long side to `floor(256 * long / short)`), centre crop 224 x 224
//! (offset `(size - 224) / 2` rounded down), scale to [0, 1] and normalise with the ImageNet mean/std.
//! [`pil_resize_bicubic`] is PIL's resampler re-implemented bit for bit (8-bit fixed point, antialiased when it
//! shrinks).

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Module, Shape, Tensor};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder};
use image::RgbImage;
use rayon::prelude::*;
use serde_json::Value;
use std::ffi::OsString;
use std::path::{Path, PathBuf};

use super::backbone::resize_pos_embed;
use super::block::{Block, BlockOptions};
use super::ops::{Conv2d, LayerNorm};
use crate::config::{FfnKind, ModelConfig};
use crate::weights::{resolve_model, ModelFiles, StrictLoader, StrictSafetensors};

/// The default checkpoint (an HF repo id, fetched through hf-hub when the default folder is absent).
pub const DEFAULT_REPO: &str = "facebook/dinov2-small";
/// Environment variable naming the default folder.
pub const WEIGHTS_ENV: &str = "NODRIFT3R_DINOV2_DIR";
/// The script that fills the default folder.
pub const FETCH_SCRIPT: &str = "scripts/fetch_dinov2_weights.sh";
/// The HF processor's shortest-edge resize and centre crop.
pub const RESIZE_SHORTEST_EDGE: usize = 256;
pub const CROP_SIZE: usize = 224;
/// Identifies the preprocessing in feature-cache keys: change it when [`preprocess_image`] changes.
pub const PREPROCESSING_ID: &str = "hf-bit:pil-bicubic-256:crop-224:imagenet";

/// Where the default DINOv2 folder is: `$NODRIFT3R_DINOV2_DIR` if set, else `$XDG_CACHE_HOME/nodrift3r/dinov2-small`
/// (an absolute `XDG_CACHE_HOME` only), else `~/.cache/nodrift3r/dinov2-small`.
pub fn default_weights_dir() -> PathBuf {
    weights_dir_from(std::env::var_os(WEIGHTS_ENV), std::env::var_os("XDG_CACHE_HOME"), std::env::var_os("HOME"))
}

/// [`default_weights_dir`] from explicit values of `NODRIFT3R_DINOV2_DIR`, `XDG_CACHE_HOME` and `HOME`.
pub fn weights_dir_from(dir: Option<OsString>, xdg_cache: Option<OsString>, home: Option<OsString>) -> PathBuf {
    if let Some(d) = dir.filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    let cache = match xdg_cache.map(PathBuf::from).filter(|p| p.is_absolute()) {
        Some(x) => x,
        None => home.filter(|h| !h.is_empty()).map(PathBuf::from).unwrap_or_default().join(".cache"),
    };
    cache.join("nodrift3r").join("dinov2-small")
}

/// Resolves the DINOv2 checkpoint: `spec` (a folder or an HF repo id, through [`resolve_model`]) when given, else
/// the default folder when it holds both files, else [`DEFAULT_REPO`] through hf-hub (its cache, then a download
/// unless `HF_HUB_OFFLINE` is set). The error says how to get the weights.
pub fn resolve_dinov2(spec: Option<&str>) -> Result<ModelFiles> {
    let hint = format!(
        "run {FETCH_SCRIPT} (it fills {}; ${WEIGHTS_ENV} moves that folder) or pass --overlap-model with a folder \
         holding an HF Dinov2Model config.json and model.safetensors",
        default_weights_dir().display()
    );
    if let Some(spec) = spec {
        return resolve_model(spec).with_context(|| format!("DINOv2 checkpoint `{spec}`; {hint}"));
    }
    let dir = default_weights_dir();
    if dir.join("config.json").is_file() && dir.join("model.safetensors").is_file() {
        return resolve_model(dir.to_str().context("the default DINOv2 folder is not a UTF-8 path")?);
    }
    resolve_model(DEFAULT_REPO)
        .with_context(|| format!("no DINOv2 weights: {} is missing and `{DEFAULT_REPO}` is not available; {hint}", dir.display()))
}

/// The architecture, in the backbone's terms.
#[derive(Debug, Clone, PartialEq)]
pub struct Dinov2Arch {
    pub dim: usize,
    /// blocks run
    pub depth: usize,
    pub num_heads: usize,
    pub ffn: FfnKind,
    pub ffn_hidden: usize,
    pub patch_size: usize,
    /// side of the learned position-embedding grid (`image_size / patch_size`)
    pub grid: usize,
    /// epsilon of the blocks' norm1/norm2
    pub norm_eps: f64,
    /// epsilon of the final layernorm
    pub final_norm_eps: f64,
    /// `offset` of the position-embedding resize: 0 as HF (`size=` given), 0.1 in DINOv2's original code and DA3
    pub pos_offset: f64,
}

impl Dinov2Arch {
    /// The architecture an HF `Dinov2Config` (config.json) describes.
    pub fn from_hf_config(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read DINOv2 config {}", path.display()))?;
        let v: Value = serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
        Self::from_hf_json(&v).with_context(|| format!("{} is not a supported HF Dinov2Model config", path.display()))
    }

    pub fn from_hf_json(v: &Value) -> Result<Self> {
        let int = |k: &str| -> Result<usize> {
            v.get(k).and_then(Value::as_u64).map(|x| x as usize).with_context(|| format!("`{k}` (a positive integer) is missing"))
        };
        if let Some(t) = v.get("model_type").and_then(Value::as_str) {
            ensure!(t == "dinov2", "model_type is `{t}`, not `dinov2`");
        }
        if let Some(act) = v.get("hidden_act").and_then(Value::as_str) {
            ensure!(act == "gelu", "hidden_act `{act}` is not supported (only the exact GELU, `gelu`)");
        }
        ensure!(v.get("qkv_bias").and_then(Value::as_bool).unwrap_or(true), "qkv_bias = false is not supported");
        ensure!(v.get("num_channels").and_then(Value::as_u64).unwrap_or(3) == 3, "only 3-channel inputs are supported");
        let dim = int("hidden_size")?;
        let num_heads = int("num_attention_heads")?;
        ensure!(num_heads > 0 && dim.is_multiple_of(num_heads), "hidden_size {dim} is not a multiple of num_attention_heads {num_heads}");
        let mlp_ratio = v.get("mlp_ratio").and_then(Value::as_f64).unwrap_or(4.0);
        let hidden = (dim as f64 * mlp_ratio) as usize;
        let swiglu = v.get("use_swiglu_ffn").and_then(Value::as_bool).unwrap_or(false);
        let (ffn, ffn_hidden) = if swiglu {
            (FfnKind::SwiGlu, ((hidden as f64 * 2.0 / 3.0) as usize).div_ceil(8) * 8)
        } else {
            (FfnKind::Mlp, hidden)
        };
        let patch_size = int("patch_size")?;
        let image_size = int("image_size")?;
        ensure!(patch_size > 0 && image_size >= patch_size, "image_size {image_size} / patch_size {patch_size}");
        let eps = v.get("layer_norm_eps").and_then(Value::as_f64).unwrap_or(1e-6);
        Ok(Self {
            dim,
            depth: int("num_hidden_layers")?,
            num_heads,
            ffn,
            ffn_hidden,
            patch_size,
            grid: image_size / patch_size,
            norm_eps: eps,
            final_norm_eps: eps,
            pos_offset: 0.0,
        })
    }
}

/// Where a loaded network came from (what a feature cache key names).
#[derive(Debug, Clone)]
pub enum Dinov2Source {
    /// an HF `Dinov2Model` checkpoint
    Hf(ModelFiles),
    /// the first `blocks` blocks of a DA3 checkpoint's backbone
    Da3 { files: ModelFiles, blocks: usize },
    /// built from a VarBuilder by the caller
    Custom,
}

pub struct Dinov2 {
    arch: Dinov2Arch,
    patch_embed: Conv2d,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    source: Dinov2Source,
}

impl Dinov2 {
    /// Builds the network from a VarBuilder in the backbone's (original DINOv2) key layout: `patch_embed.proj.*`,
    /// `cls_token`, `pos_embed`, `blocks.N.*`, `norm.*`.
    pub fn new(vb: VarBuilder, arch: &Dinov2Arch) -> candle_core::Result<Self> {
        let d = arch.dim;
        let o = BlockOptions {
            dim: d,
            num_heads: arch.num_heads,
            ffn: arch.ffn,
            ffn_hidden: arch.ffn_hidden,
            norm_eps: arch.norm_eps,
            qk_norm: false,
        };
        Ok(Self {
            patch_embed: Conv2d::new(vb.pp("patch_embed.proj"), 3, d, arch.patch_size, arch.patch_size, 0, true)?,
            cls_token: vb.get((1, 1, d), "cls_token")?,
            pos_embed: vb.get((1, arch.grid * arch.grid + 1, d), "pos_embed")?,
            blocks: (0..arch.depth).map(|i| Block::new(vb.pp(format!("blocks.{i}")), &o)).collect::<candle_core::Result<_>>()?,
            norm: LayerNorm::new(vb.pp("norm"), d, arch.final_norm_eps)?,
            arch: arch.clone(),
            source: Dinov2Source::Custom,
        })
    }

    /// Loads `spec` (a folder or an HF repo id) or, with `None`, the default checkpoint (see [`resolve_dinov2`]).
    pub fn load(spec: Option<&str>, device: &Device) -> Result<Self> {
        Self::from_hf(&resolve_dinov2(spec)?, device)
    }

    /// Loads an HF `Dinov2Model` checkpoint strictly (f16/bf16 weights are converted to f32).
    pub fn from_hf(files: &ModelFiles, device: &Device) -> Result<Self> {
        let arch = Dinov2Arch::from_hf_config(&files.config)?;
        let loader = StrictLoader::wrapped(&files.weights, DType::F32, device, HfNames)?;
        let mut net = Self::new(loader.vb.clone(), &arch)
            .with_context(|| format!("{} does not match the DINOv2 architecture in {}", files.weights.display(), files.config.display()))?;
        // HF checkpoints carry the masked-image-modelling token, which inference never uses
        if loader.vb.contains_tensor("mask_token") {
            loader.vb.get((1, arch.dim), "mask_token")?;
        }
        loader.finish()?;
        net.source = Dinov2Source::Hf(files.clone());
        Ok(net)
    }

    /// The DINOv2 inside a DA3 checkpoint: patch embedding, CLS token, position embedding (resized with DA3's +0.1),
    /// the blocks before `alt_start` (the within-view ones, without RoPE or QK-norm; all blocks for a model without
    /// cross-view attention) and the backbone's final norm. Any-view part of a nested model. Only the tensors read
    /// must be present; the rest of the checkpoint is ignored.
    pub fn from_da3(files: &ModelFiles, device: &Device) -> Result<Self> {
        let (prefix, cfg) = match files.model_config()? {
            ModelConfig::Single(n) => ("model.backbone.pretrained", n.backbone),
            ModelConfig::Nested { anyview, .. } => ("model.da3.backbone.pretrained", anyview.backbone),
        };
        let blocks = cfg.alt_start.unwrap_or(cfg.depth).min(cfg.depth);
        for (what, start) in [("rope_start", cfg.rope_start), ("qknorm_start", cfg.qknorm_start)] {
            if let Some(s) = start {
                ensure!(s >= blocks, "{}: {what} {s} comes before alt_start {blocks}; its within-view blocks are not plain DINOv2 blocks", files.origin);
            }
        }
        ensure!(blocks > 0, "{}: the backbone has no within-view block", files.origin);
        let arch = Dinov2Arch {
            dim: cfg.embed_dim,
            depth: blocks,
            num_heads: cfg.num_heads,
            ffn: cfg.ffn,
            ffn_hidden: cfg.ffn_hidden(),
            patch_size: cfg.patch_size,
            grid: cfg.img_size / cfg.patch_size,
            norm_eps: 1e-6,
            final_norm_eps: 1e-5,
            pos_offset: super::backbone::POS_EMBED_OFFSET,
        };
        let backend = StrictSafetensors::open(&files.weights)?;
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
        let mut net = Self::new(vb.pp(prefix), &arch)
            .with_context(|| format!("{} has no DINOv2 backbone of the shape its config describes", files.weights.display()))?;
        net.source = Dinov2Source::Da3 { files: files.clone(), blocks };
        Ok(net)
    }

    pub fn arch(&self) -> &Dinov2Arch {
        &self.arch
    }

    pub fn source(&self) -> &Dinov2Source {
        &self.source
    }

    pub fn device(&self) -> &Device {
        self.cls_token.device()
    }

    /// Final-layernorm tokens [B, 1+Np, D] (HF's `last_hidden_state`) of normalised images [B, 3, H, W]. As in HF,
    /// the patch grid is `H / patch x W / patch` (a remainder is dropped) and the position embedding is resized
    /// unless the input is square with the native grid.
    pub fn forward(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        self.norm.forward(&self.forward_tokens(images)?)
    }

    /// The tokens [B, 1+Np, D] after the last block, before the final layernorm.
    pub fn forward_tokens(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, h, w) = images.dims4()?;
        let (p, m, d) = (self.arch.patch_size, self.arch.grid, self.arch.dim);
        let (ph, pw) = (h / p, w / p);
        if ph == 0 || pw == 0 {
            candle_core::bail!("DINOv2 input {h}x{w} is smaller than one {p}x{p} patch");
        }
        let patches = self.patch_embed.forward(images)?.flatten_from(2)?.transpose(1, 2)?; // [B, Np, D]
        let cls = self.cls_token.broadcast_as((b, 1, d))?;
        let tokens = Tensor::cat(&[&cls, &patches], 1)?;
        let pos = if ph * pw == m * m && h == w {
            self.pos_embed.clone()
        } else {
            resize_pos_embed(&self.pos_embed, m, ph, pw, self.arch.pos_offset)?
        };
        let mut x = tokens.broadcast_add(&pos)?;
        for blk in &self.blocks {
            x = blk.forward(&x, None)?;
        }
        Ok(x)
    }

    /// The global feature of each image, the final-layernorm CLS token (HF's `pooler_output`): [B, D].
    pub fn global_features(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        self.forward(images)?.narrow(1, 0, 1)?.squeeze(1)
    }

    /// Global features of image files, each loaded like PIL's `convert("RGB")` and prepared by [`preprocess_image`]:
    /// one row of D values per file.
    pub fn features_of_files(&self, paths: &[&Path]) -> Result<Vec<Vec<f32>>> {
        if paths.is_empty() {
            return Ok(Vec::new());
        }
        let crops = paths
            .par_iter()
            .map(|p| {
                let img = crate::preprocess::load_rgb8(p)?;
                preprocess_image(&img).with_context(|| format!("preparing {} for DINOv2", p.display()))
            })
            .collect::<Result<Vec<_>>>()?;
        let x = images_to_tensor(&crops, self.device())?;
        Ok(self.global_features(&x)?.to_dtype(DType::F32)?.to_vec2::<f32>()?)
    }
}

/// facebook/dinov2-small's HF image processor up to the rescale: shortest edge to 256 (PIL bicubic), centre crop
/// 224 x 224. The result is the network input before normalisation ([`images_to_tensor`]).
pub fn preprocess_image(img: &RgbImage) -> Result<RgbImage> {
    center_crop(&resize_shortest_edge(img, RESIZE_SHORTEST_EDGE), CROP_SIZE, CROP_SIZE)
}

/// HF's `get_resize_output_image_size(default_to_square=False)` + PIL bicubic: the shorter side becomes `size`,
/// the longer `floor(size * long / short)`.
pub fn resize_shortest_edge(img: &RgbImage, size: usize) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (short, long) = if w <= h { (w, h) } else { (h, w) };
    let new_long = (size as f64 * long as f64 / short as f64) as usize;
    let (nw, nh) = if w <= h { (size, new_long) } else { (new_long, size) };
    pil_resize_bicubic(img, nw, nh)
}

/// HF's `center_crop` for an image at least as large as the crop: offsets `(size - crop) / 2` rounded down.
pub fn center_crop(img: &RgbImage, w: usize, h: usize) -> Result<RgbImage> {
    let (iw, ih) = (img.width() as usize, img.height() as usize);
    ensure!(iw >= w && ih >= h, "cannot centre-crop {w}x{h} out of a {iw}x{ih} image");
    let (left, top) = ((iw - w) / 2, (ih - h) / 2);
    Ok(image::imageops::crop_imm(img, left as u32, top as u32, w as u32, h as u32).to_image())
}

/// RGB8 images of one size -> the normalised network input [B, 3, H, W] f32: `(v / 255 - mean) / std` with the
/// ImageNet statistics, as HF's rescale + normalize compute it in f32.
pub fn images_to_tensor(images: &[RgbImage], device: &Device) -> Result<Tensor> {
    let first = images.first().context("no images")?;
    let (w, h) = (first.width() as usize, first.height() as usize);
    if let Some(bad) = images.iter().find(|im| (im.width() as usize, im.height() as usize) != (w, h)) {
        bail!("image of {}x{} in a batch of {w}x{h}", bad.width(), bad.height());
    }
    let mut data = vec![0f32; images.len() * 3 * h * w];
    data.par_chunks_mut(3 * h * w).zip(images).for_each(|(dst, img)| {
        for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                dst[c * h * w + i] = crate::preprocess::normalize_value(px[c], c);
            }
        }
    });
    Ok(Tensor::from_vec(data, (images.len(), 3, h, w), device)?)
}

/// PIL's `PRECISION_BITS` for 8-bit resampling.
const PIL_PRECISION_BITS: u32 = 32 - 8 - 2;

/// PIL's bicubic kernel (a = -0.5), support 2.
fn pil_bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// PIL's `precompute_coeffs` + `normalize_coeffs_8bpc` for a full-image box: per output pixel the first source
/// pixel and the fixed-point weights of the source pixels it reads.
fn pil_coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ss = 1.0 / filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) truncates toward zero
            let xmin = ((center - support + 0.5) as i64).max(0);
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64);
            let k: Vec<f64> = (xmin..xmax).map(|x| pil_bicubic((x as f64 - center + 0.5) * ss)).collect();
            let ww: f64 = k.iter().sum();
            let fixed = k
                .iter()
                .map(|&w| {
                    let w = if ww != 0.0 { w / ww } else { w };
                    let s = w * (1u32 << PIL_PRECISION_BITS) as f64;
                    if w < 0.0 {
                        (-0.5 + s) as i32
                    } else {
                        (0.5 + s) as i32
                    }
                })
                .collect();
            (xmin as usize, fixed)
        })
        .collect()
}

fn pil_clip8(v: i32) -> u8 {
    (v >> PIL_PRECISION_BITS).clamp(0, 255) as u8
}

/// `PIL.Image.resize((w, h), Image.BICUBIC)` of an RGB image, bit-exact with Pillow's `ImagingResample`: a
/// horizontal pass (when the width changes) then a vertical one (when the height changes), each an 8-bit
/// fixed-point convolution whose support grows with the shrink factor.
pub fn pil_resize_bicubic(img: &RgbImage, w: usize, h: usize) -> RgbImage {
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    let mut cur = img.as_raw().clone();
    let mut cw = sw;
    if w != sw {
        let coeffs = pil_coeffs(sw, w);
        let mut out = vec![0u8; w * sh * 3];
        out.par_chunks_mut(w * 3).zip(cur.par_chunks(sw * 3)).for_each(|(dst, src)| {
            for (xx, (xmin, k)) in coeffs.iter().enumerate() {
                for c in 0..3 {
                    let mut ss = 1i32 << (PIL_PRECISION_BITS - 1);
                    for (x, &kw) in k.iter().enumerate() {
                        ss += src[(xmin + x) * 3 + c] as i32 * kw;
                    }
                    dst[xx * 3 + c] = pil_clip8(ss);
                }
            }
        });
        cur = out;
        cw = w;
    }
    if h != sh {
        let coeffs = pil_coeffs(sh, h);
        let mut out = vec![0u8; cw * h * 3];
        out.par_chunks_mut(cw * 3).zip(coeffs.par_iter()).for_each(|(dst, (ymin, k))| {
            for (i, d) in dst.iter_mut().enumerate() {
                let mut ss = 1i32 << (PIL_PRECISION_BITS - 1);
                for (y, &kw) in k.iter().enumerate() {
                    ss += cur[(ymin + y) * cw * 3 + i] as i32 * kw;
                }
                *d = pil_clip8(ss);
            }
        });
        cur = out;
    }
    RgbImage::from_raw(w as u32, h as u32, cur).expect("resize output has w*h*3 bytes")
}

/// The HF `Dinov2Model` checkpoint seen in the backbone's key layout. `blocks.N.attn.qkv.*` is HF's query, key and
/// value concatenated (in that order, as the fused projection's rows are); every other key is a rename. Misses and
/// shape errors are the strict file's, naming the HF key.
struct HfNames(StrictSafetensors);

/// HF name of a backbone-layout key (not the fused qkv).
fn hf_name(name: &str) -> Option<String> {
    let top = match name {
        "cls_token" => Some("embeddings.cls_token".to_string()),
        "mask_token" => Some("embeddings.mask_token".to_string()),
        "pos_embed" => Some("embeddings.position_embeddings".to_string()),
        _ => None,
    };
    if top.is_some() {
        return top;
    }
    if let Some(rest) = name.strip_prefix("patch_embed.proj.") {
        return Some(format!("embeddings.patch_embeddings.projection.{rest}"));
    }
    if let Some(rest) = name.strip_prefix("norm.") {
        return Some(format!("layernorm.{rest}"));
    }
    let rest = name.strip_prefix("blocks.")?;
    let (layer, key) = rest.split_once('.')?;
    layer.parse::<usize>().ok()?;
    let mapped = match key {
        "ls1.gamma" => "layer_scale1.lambda1".to_string(),
        "ls2.gamma" => "layer_scale2.lambda1".to_string(),
        k => {
            let (module, param) = k.rsplit_once('.')?;
            let hf_module = match module {
                "norm1" | "norm2" | "mlp.fc1" | "mlp.fc2" => module,
                "attn.proj" => "attention.output.dense",
                "mlp.w12" => "mlp.weights_in",
                "mlp.w3" => "mlp.weights_out",
                _ => return None,
            };
            format!("{hf_module}.{param}")
        }
    };
    Some(format!("encoder.layer.{layer}.{mapped}"))
}

/// `(layer, "weight" | "bias")` of a fused qkv key.
fn qkv_key(name: &str) -> Option<(&str, &str)> {
    let rest = name.strip_prefix("blocks.")?;
    let (layer, key) = rest.split_once('.')?;
    let param = key.strip_prefix("attn.qkv.")?;
    Some((layer, param))
}

fn unmapped(name: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!("the HF Dinov2 layout has no counterpart of `{name}`"))
}

impl SimpleBackend for HfNames {
    fn get(&self, s: Shape, name: &str, init: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Some((layer, param)) = qkv_key(name) {
            let dims = s.dims();
            if dims.is_empty() || !dims[0].is_multiple_of(3) {
                candle_core::bail!("fused qkv `{name}` requested as {dims:?}, not three stacked projections");
            }
            let mut part = dims.to_vec();
            part[0] /= 3;
            let parts = ["query", "key", "value"]
                .iter()
                .map(|k| {
                    let hf = format!("encoder.layer.{layer}.attention.attention.{k}.{param}");
                    self.0.get(Shape::from(part.clone()), &hf, init, dtype, dev)
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            return Tensor::cat(&parts, 0);
        }
        let hf = hf_name(name).ok_or_else(|| unmapped(name))?;
        self.0.get(s, &hf, init, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Some((layer, param)) = qkv_key(name) {
            let parts = ["query", "key", "value"]
                .iter()
                .map(|k| self.0.get_unchecked(&format!("encoder.layer.{layer}.attention.attention.{k}.{param}"), dtype, dev))
                .collect::<candle_core::Result<Vec<_>>>()?;
            return Tensor::cat(&parts, 0);
        }
        self.0.get_unchecked(&hf_name(name).ok_or_else(|| unmapped(name))?, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        if let Some((layer, param)) = qkv_key(name) {
            return ["query", "key", "value"]
                .iter()
                .all(|k| self.0.contains_tensor(&format!("encoder.layer.{layer}.attention.attention.{k}.{param}")));
        }
        hf_name(name).is_some_and(|hf| self.0.contains_tensor(&hf))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hf_names_cover_the_block_layout() {
        for (ours, theirs) in [
            ("cls_token", "embeddings.cls_token"),
            ("pos_embed", "embeddings.position_embeddings"),
            ("patch_embed.proj.weight", "embeddings.patch_embeddings.projection.weight"),
            ("norm.bias", "layernorm.bias"),
            ("blocks.3.norm1.weight", "encoder.layer.3.norm1.weight"),
            ("blocks.3.attn.proj.bias", "encoder.layer.3.attention.output.dense.bias"),
            ("blocks.11.ls1.gamma", "encoder.layer.11.layer_scale1.lambda1"),
            ("blocks.0.ls2.gamma", "encoder.layer.0.layer_scale2.lambda1"),
            ("blocks.0.mlp.fc2.weight", "encoder.layer.0.mlp.fc2.weight"),
            ("blocks.2.mlp.w12.bias", "encoder.layer.2.mlp.weights_in.bias"),
            ("blocks.2.mlp.w3.weight", "encoder.layer.2.mlp.weights_out.weight"),
        ] {
            assert_eq!(hf_name(ours).as_deref(), Some(theirs), "{ours}");
        }
        assert_eq!(qkv_key("blocks.7.attn.qkv.weight"), Some(("7", "weight")));
        for bad in ["camera_token", "blocks.x.norm1.weight", "blocks.1.attn.q_norm.weight", "blocks.1"] {
            assert_eq!(hf_name(bad), None, "{bad}");
        }
    }

    #[test]
    fn default_dir_follows_the_environment_rules() {
        let s = |x: &str| Some(OsString::from(x));
        assert_eq!(weights_dir_from(s("/w"), s("/x"), s("/h")), PathBuf::from("/w"));
        assert_eq!(weights_dir_from(None, s("/x"), s("/h")), PathBuf::from("/x/nodrift3r/dinov2-small"));
        assert_eq!(weights_dir_from(s(""), s("rel"), s("/h")), PathBuf::from("/h/.cache/nodrift3r/dinov2-small"));
    }

    #[test]
    fn hf_config_sizes() {
        let v: Value = serde_json::json!({"model_type": "dinov2", "hidden_size": 1536, "num_attention_heads": 24,
            "num_hidden_layers": 40, "mlp_ratio": 4, "patch_size": 14, "image_size": 518, "use_swiglu_ffn": true});
        let a = Dinov2Arch::from_hf_json(&v).unwrap();
        // facebook/dinov2-giant: 6144 * 2/3 = 4096, already a multiple of 8
        assert_eq!((a.ffn, a.ffn_hidden, a.grid, a.depth), (FfnKind::SwiGlu, 4096, 37, 40));
        let bad = serde_json::json!({"model_type": "dinov2_with_registers", "hidden_size": 384});
        assert!(Dinov2Arch::from_hf_json(&bad).unwrap_err().to_string().contains("dinov2_with_registers"));
    }

    #[test]
    fn pil_coefficients_sum_to_one_in_fixed_point() {
        for (i, o) in [(250, 256), (370, 378), (378, 148), (1000, 7), (5, 5)] {
            for (xmin, k) in pil_coeffs(i, o) {
                let s: i64 = k.iter().map(|&v| v as i64).sum();
                assert!((s - (1 << PIL_PRECISION_BITS)).abs() <= k.len() as i64, "{i}->{o}: sum {s}");
                assert!(xmin + k.len() <= i);
            }
        }
    }
}
