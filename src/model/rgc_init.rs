//! Turning a DA3 checkpoint into an RGC checkpoint (a normal model folder whose config.json says `"rgc"`).
//!
//! - DA3-GIANT (it has a GSDPT): the head **and its adapter's parameterisation** are kept (`kept_head`): scales,
//!   rotations, SH and opacities are DA3's own, turned to the world frame by the predicted camera; only the centres
//!   come from the rays and depth (the xy offsets are ignored). Its SH already carry the colour, so
//!   `colour_residual` is off.
//! - Every other any-view model gets a new GSDPT of its own DPT head's sizes. Every tensor it shares in name and
//!   shape with the depth head (projections, resize layers, `layer*_rn`, RefineNet chain, `output_conv1`, the 3×3
//!   conv of `output_conv2`) is **copied from the depth head**: already tuned to this backbone's features, so the
//!   Gaussian head starts from features that know the scene's geometry. The new layers (the image merger) get
//!   He-normal weights, and the last 1×1 conv, whose output channels are new: weights N(0, 1e-3²)
//!   (small, not zero, so gradients reach the layers before it from the first step) and biases 0 except the
//!   opacity logit, 2 (α ≈ 0.88). With `colour_residual` on, such a head starts with pixel-sized, opaque Gaussians of
//!   the pixels' own colours: it renders its input views from step 0.

/// The `rgc-init` command: its clap arguments and the function that runs them.
pub mod cli;

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::{rngs::StdRng, Rng, SeedableRng};
use serde_json::{json, Value};

use super::dpt::GsDpt;
use crate::config::{HeadKind, ModelConfig, RgcConfig};
use crate::atomic_file::write_atomically;
use crate::weights::{resolve_model, KeyRecorder};

/// Opacity logit bias of a fresh Gaussian head.
const FRESH_OPACITY_LOGIT: f32 = 2.0;
/// Standard deviation of a fresh head's last-layer weights.
const FRESH_LAST_LAYER_STD: f64 = 1e-3;

/// What `init_checkpoint` did.
#[derive(Debug, Clone)]
pub struct RgcInit {
    pub rgc: RgcConfig,
    /// gs_head tensors copied from the depth head
    pub copied: Vec<String>,
    /// gs_head tensors initialised afresh
    pub initialised: Vec<String>,
}

/// Writes an RGC checkpoint for `model` (folder or repo id) into `out` (config.json + model.safetensors).
/// `sh_degree` applies to fresh Gaussian heads (DA3-GIANT keeps its own degree).
pub fn init_checkpoint(model: &str, out: &Path, sh_degree: usize, seed: u64) -> Result<RgcInit> {
    ensure!(sh_degree <= 3, "SH degree {sh_degree} is not supported (0..=3)");
    let files = resolve_model(model)?;
    let text = std::fs::read_to_string(&files.config).with_context(|| format!("cannot read {}", files.config.display()))?;
    let mut cfg_json: Value = serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", files.config.display()))?;
    let ModelConfig::Single(net) = ModelConfig::from_json(&cfg_json).with_context(|| format!("invalid model config {}", files.config.display()))? else {
        bail!("{}: nested models cannot become RGC models", files.config.display());
    };
    ensure!(net.rgc.is_none(), "{} is already an RGC model", files.config.display());
    ensure!(net.head.kind == HeadKind::DualDpt, "{}: RGC needs an any-view model (DualDPT depth + ray head)", files.config.display());
    let mut tensors: HashMap<String, Tensor> = candle_core::safetensors::load(&files.weights, &Device::Cpu)
        .with_context(|| format!("cannot read {}", files.weights.display()))?;
    let (rgc, copied, initialised) = match (&net.gs_head, &net.gs_adapter) {
        (Some(_), Some(a)) => {
            let rgc = RgcConfig { sh_degree: a.sh_degree, colour_residual: false, skip_channels: 2 * a.pred_offset_xy as usize, kept_head: true };
            (rgc, Vec::new(), Vec::new())
        }
        _ => {
            let rgc = RgcConfig { sh_degree, colour_residual: true, skip_channels: 0, kept_head: false };
            let head = crate::config::HeadConfig { kind: HeadKind::GsDpt, output_dim: super::rgc::fresh_head_output_dim(&rgc), ..net.head.clone() };
            cfg_json["gs_head"] = json!({
                "dim_in": head.dim_in, "output_dim": head.output_dim, "features": head.features, "out_channels": head.out_channels,
            });
            let keys = KeyRecorder::default();
            GsDpt::new(keys.var_builder().pp("model.gs_head"), &super::net::dpt_config(&head, net.backbone.patch_size))?;
            let mut rng = StdRng::seed_from_u64(seed);
            let (mut copied, mut initialised) = (Vec::new(), Vec::new());
            for (key, shape) in keys.recorded() {
                let source = key.replacen("model.gs_head.", "model.head.", 1);
                let t = match tensors.get(&source) {
                    Some(t) if t.dims() == shape.as_slice() => {
                        copied.push(key.clone());
                        t.clone()
                    }
                    _ => {
                        initialised.push(key.clone());
                        fresh_tensor(&key, &shape, &mut rng)?
                    }
                };
                tensors.insert(key, t);
            }
            (rgc, copied, initialised)
        }
    };
    cfg_json["rgc"] = json!({
        "sh_degree": rgc.sh_degree, "colour_residual": rgc.colour_residual, "skip_channels": rgc.skip_channels, "kept_head": rgc.kept_head,
    });
    // everything is built before the first file is written; the config goes last, so a folder without it is
    // never taken for a model
    let config_text = serde_json::to_string_pretty(&cfg_json)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    write_atomically(&out.join("model.safetensors"), |p| Ok(candle_core::safetensors::save(&tensors, p)?))?;
    write_atomically(&out.join("config.json"), |p| Ok(std::fs::write(p, &config_text)?))?;
    Ok(RgcInit { rgc, copied, initialised })
}

/// Initial value of a new GSDPT tensor (see the module docs); unknown names are an error, not a silent default.
fn fresh_tensor(key: &str, shape: &[usize], rng: &mut StdRng) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let normal = |rng: &mut StdRng, std: f64| -> f32 {
        // Box-Muller
        let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
        (std * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    };
    let last = key.ends_with("scratch.output_conv2.2.weight") || key.ends_with("scratch.output_conv2.2.bias");
    let data: Vec<f32> = if key.ends_with(".bias") {
        let mut b = vec![0f32; n];
        if last {
            b[n - 1] = FRESH_OPACITY_LOGIT;
        }
        b
    } else if key.ends_with(".weight") && shape.len() == 4 {
        let fan_in = (shape[1] * shape[2] * shape[3]) as f64;
        let std = if last { FRESH_LAST_LAYER_STD } else { (2.0 / fan_in).sqrt() };
        (0..n).map(|_| normal(rng, std)).collect()
    } else {
        bail!("no initialisation rule for the new Gaussian-head tensor `{key}` {shape:?}");
    };
    Ok(Tensor::from_vec(data, shape, &Device::Cpu)?.to_dtype(DType::F32)?)
}
