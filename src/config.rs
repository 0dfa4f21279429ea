//! Model configuration: the official presets and `config.json` parsing.
//!
//! `config.json` is either `{"model_name": "<preset>"}` or carries a `config` object that mirrors the
//! reference YAML preset (with `__object__` blocks naming each class). Explicit ViT sizes
//! (`embed_dim`, `depth`, `num_heads`, `ffn_layer`, `patch_size`, `img_size`) in `net` override the
//! `vits/vitb/vitl/vitg` table, which is how tiny test models are described.

use anyhow::{anyhow, bail, Context, Result};
use serde_json::Value;
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FfnKind {
    /// fc1 -> GELU(erf) -> fc2
    Mlp,
    /// packed `w12` (SiLU-gated half first) and `w3`
    SwiGlu,
}

#[derive(Debug, Clone, PartialEq)]
pub struct BackboneConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub ffn: FfnKind,
    pub patch_size: usize,
    pub img_size: usize,
    pub out_layers: Vec<usize>,
    /// First block of alternating local/global attention, QK-norm and RoPE (`None` = -1, all off).
    pub alt_start: Option<usize>,
    pub qknorm_start: Option<usize>,
    pub rope_start: Option<usize>,
    pub cat_token: bool,
}

impl BackboneConfig {
    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads
    }
    /// Channels of the features handed to the heads.
    pub fn feature_dim(&self) -> usize {
        if self.cat_token {
            2 * self.embed_dim
        } else {
            self.embed_dim
        }
    }
    /// FFN hidden size (MLP ratio 4; SwiGLU uses the reference's 2/3 rounding to a multiple of 8).
    pub fn ffn_hidden(&self) -> usize {
        let hidden = 4 * self.embed_dim;
        match self.ffn {
            FfnKind::Mlp => hidden,
            FfnKind::SwiGlu => (hidden * 2 / 3 + 7) / 8 * 8,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadKind {
    /// depth + ray map (any-view models)
    DualDpt,
    /// depth + sky (metric / mono models)
    Dpt,
    /// Gaussian parameters
    GsDpt,
}

#[derive(Debug, Clone, PartialEq)]
pub struct HeadConfig {
    pub kind: HeadKind,
    pub dim_in: usize,
    pub output_dim: usize,
    pub features: usize,
    pub out_channels: [usize; 4],
}

#[derive(Debug, Clone, PartialEq)]
pub struct GsAdapterConfig {
    pub sh_degree: usize,
    pub pred_color: bool,
    pub pred_offset_depth: bool,
    pub pred_offset_xy: bool,
    pub scale_min: f64,
    pub scale_max: f64,
}

/// Raymap-Guided Coupling (paper §3.1): the Gaussian head's channels read as RGC attributes, centres lifted from
/// the ray map and depth. Present in the config.json of RGC checkpoints (`"rgc": {...}`).
#[derive(Debug, Clone, PartialEq)]
pub struct RgcConfig {
    pub sh_degree: usize,
    /// add the pixel's own colour to the SH DC band (fresh heads: they render the inputs from the start)
    pub colour_residual: bool,
    /// leading raw channels the RGC ignores (2 for DA3-GIANT's head: its xy offsets)
    pub skip_channels: usize,
    /// DA3-GIANT's own GSDPT, read with its GaussianAdapter's parameterisation (`rgc::kept_head_gaussians`);
    /// false: a fresh head read as RGC channels (`rgc::rgc_gaussians`)
    pub kept_head: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NetConfig {
    pub backbone: BackboneConfig,
    pub head: HeadConfig,
    /// `dim_in` of the camera decoder
    pub cam_dec: Option<usize>,
    /// `dim_out` of the camera encoder
    pub cam_enc: Option<usize>,
    pub gs_head: Option<HeadConfig>,
    pub gs_adapter: Option<GsAdapterConfig>,
    pub rgc: Option<RgcConfig>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ModelConfig {
    Single(NetConfig),
    /// DA3NESTED: an any-view net (`model.da3`) plus a metric net (`model.da3_metric`).
    Nested { anyview: NetConfig, metric: NetConfig },
}

pub const PRESETS: &[&str] = &[
    "da3-small",
    "da3-base",
    "da3-large",
    "da3-giant",
    "da3metric-large",
    "da3mono-large",
    "da3nested-giant-large",
];

fn vit_size(name: &str) -> Option<(usize, usize, usize, FfnKind)> {
    Some(match name {
        "vits" => (384, 12, 6, FfnKind::Mlp),
        "vitb" => (768, 12, 12, FfnKind::Mlp),
        "vitl" => (1024, 24, 16, FfnKind::Mlp),
        "vitg" => (1536, 40, 24, FfnKind::SwiGlu),
        _ => return None,
    })
}

fn any_view_preset(vit: &str, out_layers: [usize; 4], start: usize, head: (usize, usize, [usize; 4])) -> NetConfig {
    let (embed_dim, depth, num_heads, ffn) = vit_size(vit).expect("known vit");
    let backbone = BackboneConfig {
        embed_dim,
        depth,
        num_heads,
        ffn,
        patch_size: 14,
        img_size: 518,
        out_layers: out_layers.to_vec(),
        alt_start: Some(start),
        qknorm_start: Some(start),
        rope_start: Some(start),
        cat_token: true,
    };
    let (dim_in, features, out_channels) = head;
    NetConfig {
        head: HeadConfig { kind: HeadKind::DualDpt, dim_in, output_dim: 2, features, out_channels },
        cam_dec: Some(2 * embed_dim),
        cam_enc: Some(embed_dim),
        gs_head: None,
        gs_adapter: None,
        rgc: None,
        backbone,
    }
}

fn metric_preset() -> NetConfig {
    NetConfig {
        backbone: BackboneConfig {
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            ffn: FfnKind::Mlp,
            patch_size: 14,
            img_size: 518,
            out_layers: vec![4, 11, 17, 23],
            alt_start: None,
            qknorm_start: None,
            rope_start: None,
            cat_token: false,
        },
        head: HeadConfig {
            kind: HeadKind::Dpt,
            dim_in: 1024,
            output_dim: 1,
            features: 256,
            out_channels: [256, 512, 1024, 1024],
        },
        cam_dec: None,
        cam_enc: None,
        gs_head: None,
        gs_adapter: None,
        rgc: None,
    }
}

fn giant_preset() -> NetConfig {
    let mut net = any_view_preset("vitg", [19, 27, 33, 39], 13, (3072, 256, [256, 512, 1024, 1024]));
    net.gs_head = Some(HeadConfig {
        kind: HeadKind::GsDpt,
        dim_in: 3072,
        output_dim: 38,
        features: 256,
        out_channels: [256, 512, 1024, 1024],
    });
    net.gs_adapter = Some(GsAdapterConfig {
        sh_degree: 2,
        pred_color: false,
        pred_offset_depth: true,
        pred_offset_xy: true,
        scale_min: 1e-5,
        scale_max: 30.0,
    });
    net
}

/// The architecture of an official preset name (the `-1.1` checkpoints use the same presets).
pub fn preset(name: &str) -> Result<ModelConfig> {
    let name = name.to_ascii_lowercase();
    Ok(match name.as_str() {
        "da3-small" => ModelConfig::Single(any_view_preset("vits", [5, 7, 9, 11], 4, (768, 64, [48, 96, 192, 384]))),
        "da3-base" => ModelConfig::Single(any_view_preset("vitb", [5, 7, 9, 11], 4, (1536, 128, [96, 192, 384, 768]))),
        "da3-large" => ModelConfig::Single(any_view_preset("vitl", [11, 15, 19, 23], 8, (2048, 256, [256, 512, 1024, 1024]))),
        "da3-giant" => ModelConfig::Single(giant_preset()),
        "da3metric-large" | "da3mono-large" => ModelConfig::Single(metric_preset()),
        "da3nested-giant-large" => ModelConfig::Nested { anyview: giant_preset(), metric: metric_preset() },
        other => bail!("unknown DA3 preset `{other}` (known: {})", PRESETS.join(", ")),
    })
}

/// Preset name from an HF repo id such as `depth-anything/DA3-LARGE-1.1`.
pub fn preset_for_repo(repo: &str) -> Option<&'static str> {
    let base = repo.rsplit('/').next()?.to_ascii_lowercase();
    let base = base.strip_suffix("-1.1").unwrap_or(&base);
    PRESETS.iter().copied().find(|p| *p == base)
}

impl ModelConfig {
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read model config {}", path.display()))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// [`ModelConfig::from_file`] on the file's bytes; `name` labels errors.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let json: Value = serde_json::from_slice(bytes).with_context(|| format!("{name} is not valid JSON"))?;
        Self::from_json(&json).with_context(|| format!("invalid model config {name}"))
    }

    pub fn from_json(json: &Value) -> Result<Self> {
        if let Some(cfg) = json.get("config").filter(|c| c.is_object()) {
            return match parse_model(cfg)? {
                ModelConfig::Single(mut net) => {
                    apply_rgc(json, &mut net)?;
                    Ok(ModelConfig::Single(net))
                }
                _ if json.get("rgc").is_some() => bail!("`rgc` is not supported on nested models"),
                nested => Ok(nested),
            };
        }
        let name = json
            .get("model_name")
            .and_then(Value::as_str)
            .ok_or_else(|| anyhow!("neither `config` nor `model_name` is given"))?;
        match preset(name)? {
            ModelConfig::Single(mut net) => {
                apply_rgc(json, &mut net)?;
                Ok(ModelConfig::Single(net))
            }
            _ if json.get("rgc").is_some() => bail!("`rgc` is not supported on nested models ({name})"),
            nested => Ok(nested),
        }
    }

    /// The any-view net (the main one for nested models).
    pub fn main_net(&self) -> &NetConfig {
        match self {
            ModelConfig::Single(n) => n,
            ModelConfig::Nested { anyview, .. } => anyview,
        }
    }
}

fn object_name(v: &Value) -> Option<&str> {
    v.get("__object__")?.get("name")?.as_str()
}

/// `__inherit__: depth_anything_3.configs.<preset>` pulls in an official preset.
fn inherited(v: &Value) -> Result<Option<NetConfig>> {
    let Some(path) = v.get("__inherit__").and_then(Value::as_str) else { return Ok(None) };
    let name = path.rsplit('.').next().unwrap_or(path).trim_end_matches(".yaml");
    match preset(name)? {
        ModelConfig::Single(n) => Ok(Some(n)),
        ModelConfig::Nested { .. } => bail!("`__inherit__: {path}` names a nested preset inside a nested model"),
    }
}

fn parse_model(cfg: &Value) -> Result<ModelConfig> {
    match object_name(cfg) {
        Some("NestedDepthAnything3Net") => {
            let part = |key: &str| -> Result<NetConfig> {
                let v = cfg.get(key).ok_or_else(|| anyhow!("nested config lacks `{key}`"))?;
                match inherited(v)? {
                    Some(n) => Ok(n),
                    None => parse_net(v).with_context(|| format!("in `{key}`")),
                }
            };
            Ok(ModelConfig::Nested { anyview: part("anyview")?, metric: part("metric")? })
        }
        Some("DepthAnything3Net") | None => match inherited(cfg)? {
            Some(n) => Ok(ModelConfig::Single(n)),
            None => Ok(ModelConfig::Single(parse_net(cfg)?)),
        },
        Some(other) => bail!("unsupported model class `{other}`"),
    }
}

/// Bound of every size and index in a config: the largest preset's sizes are in the thousands, and keeping
/// them below 2^24 keeps every product the model derives from them (4 * embed_dim, channel sums) in range.
const MAX_CONFIG_INT: u64 = 1 << 24;

/// A size or index of a config (see [`MAX_CONFIG_INT`]).
fn config_int(x: &Value, key: &str) -> Result<usize> {
    match x.as_u64() {
        Some(u) if u <= MAX_CONFIG_INT => Ok(u as usize),
        Some(u) => bail!("`{key}` = {u} is implausibly large (at most {MAX_CONFIG_INT})"),
        None => bail!("`{key}` must hold non-negative integers, got {x}"),
    }
}

fn get_usize(v: &Value, key: &str) -> Result<Option<usize>> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(x) => config_int(x, key).map(Some),
    }
}

fn req_usize(v: &Value, key: &str) -> Result<usize> {
    get_usize(v, key)?.ok_or_else(|| anyhow!("missing `{key}`"))
}

/// -1 (or absent) disables a start index.
fn start_index(v: &Value, key: &str) -> Result<Option<usize>> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(x) => match x.as_i64() {
            Some(-1) => Ok(None),
            Some(i) if i >= 0 => config_int(x, key).map(Some),
            _ => bail!("`{key}` must be -1 or a block index, got {x}"),
        },
    }
}

fn usize_list(v: &Value, key: &str) -> Result<Vec<usize>> {
    let arr = v.get(key).and_then(Value::as_array).ok_or_else(|| anyhow!("missing list `{key}`"))?;
    arr.iter().map(|x| config_int(x, key)).collect()
}

fn parse_backbone(v: &Value) -> Result<BackboneConfig> {
    let vit = v.get("name").and_then(Value::as_str);
    let table = vit.and_then(vit_size);
    if let (Some(name), None) = (vit, table) {
        // Unknown size names are fine only when every size is explicit.
        if v.get("embed_dim").is_none() {
            bail!("unknown ViT `{name}` and no explicit `embed_dim`/`depth`/`num_heads`");
        }
    }
    let pick = |key: &str, from_table: Option<usize>| -> Result<usize> {
        get_usize(v, key)?.or(from_table).ok_or_else(|| anyhow!("net: missing `{key}`"))
    };
    let embed_dim = pick("embed_dim", table.map(|t| t.0))?;
    let depth = pick("depth", table.map(|t| t.1))?;
    let num_heads = pick("num_heads", table.map(|t| t.2))?;
    let ffn = match v.get("ffn_layer").and_then(Value::as_str) {
        Some("mlp") => FfnKind::Mlp,
        Some("swiglufused") | Some("swiglu") => FfnKind::SwiGlu,
        Some(other) => bail!("net: unsupported ffn_layer `{other}` (mlp | swiglufused)"),
        None => table.map(|t| t.3).unwrap_or(FfnKind::Mlp),
    };
    if num_heads == 0 || embed_dim % num_heads != 0 {
        bail!("net: embed_dim {embed_dim} is not divisible by num_heads {num_heads}");
    }
    let out_layers = usize_list(v, "out_layers")?;
    if out_layers.len() != 4 || out_layers.iter().any(|&l| l >= depth) {
        bail!("net: out_layers {out_layers:?} must be 4 block indices below depth {depth}");
    }
    let alt_start = start_index(v, "alt_start")?;
    if alt_start == Some(0) {
        bail!("net: alt_start 0 is not supported (the reference needs a local block before it)");
    }
    Ok(BackboneConfig {
        embed_dim,
        depth,
        num_heads,
        ffn,
        patch_size: get_usize(v, "patch_size")?.unwrap_or(14),
        img_size: get_usize(v, "img_size")?.unwrap_or(518),
        out_layers,
        alt_start,
        qknorm_start: start_index(v, "qknorm_start")?,
        rope_start: start_index(v, "rope_start")?,
        cat_token: v.get("cat_token").and_then(Value::as_bool).unwrap_or(true),
    })
}

fn parse_head(v: &Value, default_kind: HeadKind) -> Result<HeadConfig> {
    let kind = match object_name(v) {
        Some("DualDPT") => HeadKind::DualDpt,
        Some("DPT") => HeadKind::Dpt,
        Some("GSDPT") => HeadKind::GsDpt,
        Some(other) => bail!("unsupported head class `{other}`"),
        None => default_kind,
    };
    let oc = usize_list(v, "out_channels")?;
    let out_channels: [usize; 4] =
        oc.as_slice().try_into().map_err(|_| anyhow!("head: out_channels must have 4 entries, got {oc:?}"))?;
    Ok(HeadConfig {
        kind,
        dim_in: req_usize(v, "dim_in")?,
        output_dim: req_usize(v, "output_dim")?,
        features: req_usize(v, "features")?,
        out_channels,
    })
}

fn parse_net(cfg: &Value) -> Result<NetConfig> {
    let backbone = parse_backbone(cfg.get("net").ok_or_else(|| anyhow!("missing `net`"))?).context("in `net`")?;
    let head_v = cfg.get("head").ok_or_else(|| anyhow!("missing `head`"))?;
    let head = parse_head(head_v, HeadKind::DualDpt).context("in `head`")?;
    if head.dim_in != backbone.feature_dim() {
        bail!("head.dim_in {} does not match the backbone's feature size {}", head.dim_in, backbone.feature_dim());
    }
    let cam_dec = match cfg.get("cam_dec").filter(|v| !v.is_null()) {
        Some(v) => Some(req_usize(v, "dim_in").context("in `cam_dec`")?),
        None => None,
    };
    // The reference builds the camera encoder exactly when a camera decoder exists.
    let cam_enc = match (cam_dec, cfg.get("cam_enc").filter(|v| !v.is_null())) {
        (Some(_), Some(v)) => Some(req_usize(v, "dim_out").context("in `cam_enc`")?),
        (Some(_), None) => bail!("`cam_dec` without `cam_enc`"),
        (None, _) => None,
    };
    let gs_adapter = match cfg.get("gs_adapter").filter(|v| !v.is_null()) {
        Some(v) => Some(GsAdapterConfig {
            sh_degree: get_usize(v, "sh_degree")?.unwrap_or(2),
            pred_color: v.get("pred_color").and_then(Value::as_bool).unwrap_or(false),
            pred_offset_depth: v.get("pred_offset_depth").and_then(Value::as_bool).unwrap_or(true),
            pred_offset_xy: v.get("pred_offset_xy").and_then(Value::as_bool).unwrap_or(true),
            scale_min: v.get("gaussian_scale_min").and_then(Value::as_f64).unwrap_or(1e-5),
            scale_max: v.get("gaussian_scale_max").and_then(Value::as_f64).unwrap_or(30.0),
        }),
        None => None,
    };
    let gs_head = match (cfg.get("gs_head").filter(|v| !v.is_null()), &gs_adapter) {
        (Some(v), Some(_)) => Some(parse_head(v, HeadKind::GsDpt).context("in `gs_head`")?),
        _ => None,
    };
    let mut net = NetConfig { backbone, head, cam_dec, cam_enc, gs_head, gs_adapter, rgc: None };
    apply_rgc(cfg, &mut net)?;
    Ok(net)
}

/// An RGC checkpoint's config.json adds `"rgc": {"sh_degree", "colour_residual", "skip_channels", "kept_head"}` and,
/// when the base model has no Gaussian head, `"gs_head": {"dim_in", "output_dim", "features", "out_channels"}` (at the
/// top level next to `model_name`, or inside `config`).
fn apply_rgc(json: &Value, net: &mut NetConfig) -> Result<()> {
    let Some(v) = json.get("rgc").filter(|v| !v.is_null()) else { return Ok(()) };
    let colour_residual = v.get("colour_residual").and_then(Value::as_bool).unwrap_or(true);
    let kept_head = match v.get("kept_head").filter(|b| !b.is_null()) {
        Some(b) => b.as_bool().context("`rgc.kept_head` must be true or false")?,
        // checkpoints written before the flag: DA3-GIANT's kept head is the one with an adapter and no colour residual
        None => net.gs_adapter.is_some() && !colour_residual,
    };
    let rgc = RgcConfig {
        sh_degree: get_usize(v, "sh_degree").context("in `rgc`")?.unwrap_or(0),
        colour_residual,
        skip_channels: get_usize(v, "skip_channels").context("in `rgc`")?.unwrap_or(0),
        kept_head,
    };
    if let Some(h) = json.get("gs_head").filter(|v| !v.is_null()) {
        net.gs_head = Some(parse_head(h, HeadKind::GsDpt).context("in `gs_head`")?);
    }
    let Some(h) = &net.gs_head else { bail!("`rgc` needs a `gs_head`") };
    if rgc.sh_degree > 3 {
        bail!("rgc.sh_degree {} is not supported (0..=3)", rgc.sh_degree);
    }
    let need = rgc.skip_channels + 3 + 4 + 3 * (rgc.sh_degree + 1).pow(2) + 1;
    if h.output_dim < need {
        bail!("gs_head.output_dim {} is too small for rgc (needs {need})", h.output_dim);
    }
    if h.dim_in != net.backbone.feature_dim() {
        bail!("gs_head.dim_in {} does not match the backbone's feature size {}", h.dim_in, net.backbone.feature_dim());
    }
    if rgc.kept_head {
        check_kept_head(&rgc, net.gs_adapter.as_ref(), h.output_dim)?;
    }
    net.rgc = Some(rgc);
    Ok(())
}

/// A kept head is read with its adapter's channel layout: the RGC settings must be the adapter's, and the head must
/// put out exactly the adapter's channels (+ the opacity logit).
fn check_kept_head(rgc: &RgcConfig, adapter: Option<&GsAdapterConfig>, output_dim: usize) -> Result<()> {
    let Some(a) = adapter else { bail!("`rgc.kept_head` needs the model's `gs_adapter`") };
    let raw = 2 * a.pred_offset_xy as usize + 3 + 4 + 3 * (a.sh_degree + 1).pow(2) + a.pred_offset_depth as usize;
    if a.sh_degree > 2 || rgc.sh_degree != a.sh_degree || rgc.skip_channels != 2 * a.pred_offset_xy as usize || output_dim != raw + 1 {
        bail!(
            "rgc (kept head: sh_degree {}, skip_channels {}) does not match gs_adapter (sh_degree {}, offsets xy {} depth {}) \
             and gs_head.output_dim {output_dim}",
            rgc.sh_degree,
            rgc.skip_channels,
            a.sh_degree,
            a.pred_offset_xy,
            a.pred_offset_depth
        );
    }
    Ok(())
}
