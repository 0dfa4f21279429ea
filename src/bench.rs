//! `nodrift3r bench`: times a real-sized DA3 network with random in-memory weights, per stage, with the
//! peak resident memory of each configuration. Compare with `scripts/bench_reference.py`, run on the
//! same machine with the same threads.

/// The `bench` command: its clap arguments and the function that runs them.
pub mod cli;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use std::time::{Duration, Instant};

use crate::config::preset;
use crate::model::net::{Da3Model, NetOptions, NetOutput};
use crate::weights::RandomWeights;

#[derive(Debug, Clone)]
pub struct BenchRow {
    pub views: usize,
    pub resolution: usize,
    /// best run: per-stage times
    pub stages: Vec<(&'static str, Duration)>,
    pub total: Duration,
    pub peak_rss_bytes: Option<u64>,
}

/// Resets the kernel's peak-RSS counter of this process (Linux), so each configuration reports its own peak.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// VmRSS of this process now (Linux).
pub fn rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// VmHWM of this process (Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Times `preset_name` on `device`. On CUDA every stage waits for its kernels, the first run of each
/// configuration also pays for loading the kernels (the best of `repeats` is reported), and the peak RSS is the
/// host's, not the GPU's memory.
pub fn run(preset_name: &str, views: &[usize], resolution: usize, repeats: usize, device: &Device) -> Result<Vec<BenchRow>> {
    let device = device.clone();
    let cfg = preset(preset_name)?;
    let t = Instant::now();
    let model = Da3Model::new(RandomWeights::new(0, 0.02).var_builder(&device), &cfg)
        .with_context(|| format!("building {preset_name} with random weights"))?;
    eprintln!("built {preset_name} with random weights in {:.1}s", t.elapsed().as_secs_f64());
    let side = resolution / 14 * 14;
    let mut rows = Vec::new();
    for &s in views {
        reset_peak_rss();
        let images = Tensor::randn(0f32, 1.0, (s, 3, side, side), &device)?;
        let (total, stages) = best_of(repeats, || {
            let out = model.forward(&images, None, &NetOptions::default(), None)?;
            device.synchronize()?;
            Ok(out.timings)
        })?;
        if crate::model::blas::precision() != crate::model::blas::Precision::F32 {
            eprintln!("{}", low_precision_accuracy(&model, &images)?);
        }
        let row = BenchRow { views: s, resolution: side, stages, total, peak_rss_bytes: peak_rss_bytes() };
        eprintln!("{}", format_row(preset_name, &row));
        rows.push(row);
    }
    Ok(rows)
}

/// Runs `images` once more with f32 products and compares with the run at the precision set (bf16 or int8).
fn low_precision_accuracy(model: &Da3Model, images: &Tensor) -> Result<String> {
    use crate::model::blas::{precision, set_precision, Precision};
    let p = precision();
    let low = model.forward(images, None, &NetOptions::default(), None)?;
    set_precision(Precision::F32)?;
    let full = model.forward(images, None, &NetOptions::default(), None);
    set_precision(p)?;
    Ok(format!("{p:?} vs f32: {}", PrecisionGap::between(&low, &full?)?))
}

/// How far a run with lower-precision products (`low`) is from the f32 run (`full`): depth relative error (median and
/// 99th percentile over pixels), the largest ray-direction angle, camera rotation angle and translation difference.
#[derive(Debug, Clone, Copy)]
pub struct PrecisionGap {
    pub depth_median: f32,
    pub depth_p99: f32,
    pub ray_max_deg: Option<f32>,
    pub rotation_max_deg: Option<f64>,
    pub translation_max: Option<f64>,
}

impl PrecisionGap {
    pub fn between(low: &NetOutput, full: &NetOutput) -> Result<Self> {
        let rel = ((&low.depth - &full.depth)?.abs()? / full.depth.abs()?.clamp(1e-6, f64::MAX)?)?;
        let mut rel: Vec<f32> = rel.flatten_all()?.to_vec1()?;
        rel.sort_by(f32::total_cmp);
        let at = |q: f64| rel[((rel.len() - 1) as f64 * q).round() as usize];
        let mut gap = Self { depth_median: at(0.5), depth_p99: at(0.99), ray_max_deg: None, rotation_max_deg: None, translation_max: None };
        if let (Some(a), Some(b)) = (&low.ray, &full.ray) {
            let dir = |r: &Tensor| -> Result<Tensor> { let d = r.narrow(3, 3, 3)?; Ok(d.broadcast_div(&d.sqr()?.sum_keepdim(3)?.sqrt()?)?) };
            let cos: Vec<f32> = (dir(a)? * dir(b)?)?.sum(3)?.flatten_all()?.to_vec1()?;
            gap.ray_max_deg = Some(cos.iter().map(|c| c.clamp(-1.0, 1.0).acos().to_degrees()).fold(0f32, f32::max));
        }
        if let (Some(a), Some(b)) = (&low.pose_enc, &full.pose_enc) {
            let (a, b): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (a.to_vec2()?, b.to_vec2()?);
            let (mut rot, mut trans) = (0f64, 0f64);
            for (pa, pb) in a.iter().zip(&b) {
                let dot: f64 = (3..7).map(|i| (pa[i] * pb[i]) as f64).sum::<f64>().abs();
                let norms = (3..7).map(|i| (pa[i] * pa[i]) as f64).sum::<f64>().sqrt() * (3..7).map(|i| (pb[i] * pb[i]) as f64).sum::<f64>().sqrt();
                rot = rot.max(2.0 * (dot / norms).clamp(-1.0, 1.0).acos().to_degrees());
                trans = trans.max((0..3).map(|i| ((pa[i] - pb[i]) as f64).powi(2)).sum::<f64>().sqrt());
            }
            (gap.rotation_max_deg, gap.translation_max) = (Some(rot), Some(trans));
        }
        Ok(gap)
    }
}

impl std::fmt::Display for PrecisionGap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "depth rel. error median {:.2e}, p99 {:.2e}", self.depth_median, self.depth_p99)?;
        if let Some(r) = self.ray_max_deg {
            write!(f, ", ray direction max {r:.3} deg")?;
        }
        if let (Some(r), Some(t)) = (self.rotation_max_deg, self.translation_max) {
            write!(f, ", camera rotation max {r:.3} deg, translation max {t:.2e}")?;
        }
        Ok(())
    }
}

pub fn format_row(preset_name: &str, r: &BenchRow) -> String {
    let stages: Vec<String> = r.stages.iter().map(|(n, d)| format!("{n} {:.2}s", d.as_secs_f64())).collect();
    format!(
        "{preset_name} {} views x {}x{}: total {:.2}s ({}), peak RSS {}",
        r.views,
        r.resolution,
        r.resolution,
        r.total.as_secs_f64(),
        stages.join(", "),
        r.peak_rss_bytes.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)).unwrap_or_else(|| "n/a".into())
    )
}

/// One training step of an RGC model with random weights: forward, render, losses, backward, with the peak RSS.
#[derive(Debug, Clone)]
pub struct TrainStepRow {
    pub views: usize,
    pub resolution: usize,
    pub stages: Vec<(&'static str, Duration)>,
    pub backward: Duration,
    /// the backward's time inside checkpointed pieces per stage (backbone blocks, head views), then the rest
    pub backward_stages: Vec<(&'static str, Duration)>,
    pub total: Duration,
    /// resident memory once the forward (with its graph) is built
    pub rss_after_forward: Option<u64>,
    pub peak_rss_bytes: Option<u64>,
}

/// `nodrift3r bench --train`: a training step of `preset` turned into an RGC model (a fresh Gaussian head of the
/// depth head's sizes, SH degree 0), random trainable weights, rendered on the CPU reference in f32 (or the GPU
/// when `gpu`), the paper's loss weights; LPIPS joins when its weights are installed.
pub fn run_train_step(preset_name: &str, views: &[usize], resolution: usize, gpu: bool, device: &Device) -> Result<Vec<TrainStepRow>> {
    use crate::config::{HeadConfig, HeadKind, ModelConfig, RgcConfig};
    use crate::train::objective::{Clip, Objective};
    use crate::train::render_op::{RasterBackend, SplatRenderer};
    let ModelConfig::Single(mut net) = preset(preset_name)? else { anyhow::bail!("{preset_name}: nested models cannot be trained as RGC models") };
    let rgc = RgcConfig { sh_degree: 0, colour_residual: true, skip_channels: 0, kept_head: false };
    net.gs_head = Some(HeadConfig { kind: HeadKind::GsDpt, output_dim: crate::model::rgc::fresh_head_output_dim(&rgc), ..net.head.clone() });
    net.gs_adapter = None;
    net.rgc = Some(rgc);
    let (backend, vars) = crate::weights::Trainable::new(RandomWeights::new(0, 0.02));
    let model = Da3Model::new(backend.var_builder(candle_core::DType::F32, device), &ModelConfig::Single(net))?;
    let lpips = crate::lpips::Lpips::load_default(crate::lpips::Net::Vgg, device).ok();
    if lpips.is_none() {
        eprintln!("LPIPS weights not installed (scripts/fetch_lpips_weights.sh): timing without the LPIPS term");
    }
    let backend = if gpu { crate::train::finetune::make_renderer(crate::train::finetune::RendererChoice::Gpu, device, None)? } else { RasterBackend::CpuF32 };
    let objective = Objective {
        weights: Default::default(),
        renderer: SplatRenderer { backend, options: Default::default(), width: 0, height: 0 },
        lpips,
    };
    let side = resolution / 14 * 14;
    let mut rows = Vec::new();
    for &s in views {
        reset_peak_rss();
        let target = Tensor::rand(0f32, 1.0, (s, side, side, 3), device)?;
        let images = target.permute((0, 3, 1, 2))?.affine(4.0, -2.0)?.contiguous()?;
        let t = Instant::now();
        let terms = objective.evaluate(&model, &Clip { images: &images, target_rgb: &target, gt_pose: None, gt_rays: None, targets: None }, &Default::default())?;
        let after_forward = rss_bytes();
        let tb = Instant::now();
        let grads = crate::model::checkpoint::backward(&terms.total, &vars.vars())?;
        let backward = tb.elapsed();
        drop(grads);
        let mut backward_stages = crate::model::checkpoint::backward_stage_times();
        let inside: Duration = backward_stages.iter().map(|(_, d)| *d).sum();
        backward_stages.push(("rest", backward.saturating_sub(inside)));
        let row = TrainStepRow {
            views: s,
            resolution: side,
            stages: terms.timings,
            backward,
            backward_stages,
            total: t.elapsed(),
            rss_after_forward: after_forward,
            peak_rss_bytes: peak_rss_bytes(),
        };
        eprintln!("{}", format_train_row(preset_name, &row));
        rows.push(row);
    }
    Ok(rows)
}

pub fn format_train_row(preset_name: &str, r: &TrainStepRow) -> String {
    let seconds = |parts: &[(&str, Duration)]| parts.iter().map(|(n, d)| format!("{n} {:.2}s", d.as_secs_f64())).collect::<Vec<_>>();
    format!(
        "{preset_name} RGC training step, {} views x {}x{}: total {:.2}s ({}, backward {:.2}s = {}), RSS after forward {}, peak RSS {}",
        r.views,
        r.resolution,
        r.resolution,
        r.total.as_secs_f64(),
        seconds(&r.stages).join(", "),
        r.backward.as_secs_f64(),
        seconds(&r.backward_stages).join(" + "),
        gib(r.rss_after_forward),
        gib(r.peak_rss_bytes)
    )
}

fn gib(b: Option<u64>) -> String {
    b.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)).unwrap_or_else(|| "n/a".into())
}

/// Writes a model folder (config.json naming the preset + model.safetensors) of a preset with random weights
/// (N(0, 0.02²), seeded): a real-sized checkpoint for timing `finetune` and `reconstruct` where no trained weights
/// can be downloaded.
pub fn write_random_model(preset_name: &str, dir: &std::path::Path, seed: u64) -> Result<usize> {
    use rand::{rngs::StdRng, SeedableRng};
    use rand_distr::Distribution;
    let cfg = preset(preset_name)?;
    let recorder = crate::weights::KeyRecorder::default();
    Da3Model::new(recorder.var_builder(), &cfg).with_context(|| format!("building {preset_name}"))?;
    let mut rng = StdRng::seed_from_u64(seed);
    let normal = rand_distr::Normal::new(0f32, 0.02).expect("valid normal");
    let mut tensors = std::collections::HashMap::new();
    let mut count = 0;
    for (name, shape) in recorder.recorded() {
        let n: usize = shape.iter().product();
        count += n;
        let data: Vec<f32> = (0..n).map(|_| normal.sample(&mut rng)).collect();
        tensors.insert(name, Tensor::from_vec(data, shape, &Device::Cpu)?);
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    crate::export::write_atomically(&dir.join("model.safetensors"), |tmp| Ok(candle_core::safetensors::save(&tensors, tmp)?))?;
    let config = serde_json::json!({ "model_name": preset_name });
    crate::export::write_atomically(&dir.join("config.json"), |tmp| Ok(std::fs::write(tmp, serde_json::to_string_pretty(&config)?)?))?;
    Ok(count)
}

/// The fastest of `repeats` runs of `f` (at least one): its wall time and what it returned.
fn best_of<T>(repeats: usize, mut f: impl FnMut() -> Result<T>) -> Result<(Duration, T)> {
    let mut best: Option<(Duration, T)> = None;
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        let value = f()?;
        let elapsed = t.elapsed();
        if best.as_ref().is_none_or(|b| elapsed < b.0) {
            best = Some((elapsed, value));
        }
    }
    Ok(best.expect("at least one run"))
}

/// Times the pieces of one backbone block of `preset_name` (random weights, QK-norm on, no RoPE) at `views` views
/// of `resolution`: the whole block per view and across views, its four linears, GELU, LayerNorm and both
/// attentions. `scripts/bench_ops_reference.py` runs the same shapes in torch.
pub fn run_ops(preset_name: &str, views: usize, resolution: usize, repeats: usize) -> Result<Vec<(&'static str, Duration)>> {
    use crate::model::attention::scaled_dot_product_attention;
    use crate::model::block::{Block, BlockOptions};
    use crate::model::ops::{gelu_erf, linear, LayerNorm};
    use candle_core::Module;
    let cfg = match preset(preset_name)? {
        crate::config::ModelConfig::Single(net) => net.backbone,
        crate::config::ModelConfig::Nested { anyview, .. } => anyview.backbone,
    };
    let dev = Device::Cpu;
    let (d, heads, hidden) = (cfg.embed_dim, cfg.num_heads, cfg.ffn_hidden());
    let vb = RandomWeights::new(0, 0.02).var_builder(&dev);
    let o = BlockOptions { dim: d, num_heads: heads, ffn: cfg.ffn, ffn_hidden: hidden, norm_eps: 1e-6, qk_norm: true };
    let block = Block::new(vb.pp("block"), &o)?;
    let (qkv, proj) = (linear(vb.pp("qkv"), d, 3 * d)?, linear(vb.pp("proj"), d, d)?);
    let (fc1, fc2) = (linear(vb.pp("fc1"), d, hidden)?, linear(vb.pp("fc2"), hidden, d)?);
    let norm = LayerNorm::new(vb.pp("norm"), d, 1e-6)?;
    // candle's own int8 product (ggml's q8_0: blocks of 32 weights with one f32 scale, the activations quantised
    // to q8_0 on the fly), the library option for `--dtype int8`, on the same weights
    let q8 = |name: &str, rows: usize, cols: usize| -> Result<candle_core::quantized::QMatMul> {
        let w = vb.get((rows, cols), &format!("{name}.weight"))?;
        Ok(candle_core::quantized::QMatMul::from_qtensor(candle_core::quantized::QTensor::quantize(&w, candle_core::quantized::GgmlDType::Q8_0)?)?)
    };
    let (qkv_q8, fc1_q8) = (q8("qkv", 3 * d, d)?, q8("fc1", hidden, d)?);
    let tokens = 1 + (resolution / 14).pow(2);
    let x = Tensor::randn(0f32, 1.0, (views, tokens, d), &dev)?;
    let joint = x.reshape((1, views * tokens, d))?;
    let h = Tensor::randn(0f32, 1.0, (views, tokens, hidden), &dev)?;
    let q = Tensor::randn(0f32, 1.0, (views, heads, tokens, d / heads), &dev)?;
    let q_joint = q.reshape((1, heads, views * tokens, d / heads))?.contiguous()?;
    // our int8 product (`model::int8`), as `--dtype int8` runs it
    let int8 = |layer: &crate::model::ops::Linear, x: &Tensor| -> candle_core::Result<Tensor> {
        use crate::model::blas::{precision, set_precision, Precision};
        let before = precision();
        set_precision(Precision::Int8).map_err(candle_core::Error::wrap)?;
        let y = layer.forward(x);
        set_precision(before).map_err(candle_core::Error::wrap)?;
        y
    };
    // one warm-up run each (first-touch page faults, thread pool start), then the best of `repeats`
    let time = |f: &dyn Fn() -> candle_core::Result<Tensor>| -> Result<Duration> {
        f()?;
        Ok(best_of(repeats, || Ok(f()?))?.0)
    };
    Ok(vec![
        ("block per view", time(&|| block.forward(&x, None))?),
        ("block across views", time(&|| block.forward(&joint, None))?),
        ("qkv", time(&|| qkv.forward(&x))?),
        ("proj", time(&|| proj.forward(&x))?),
        ("fc1", time(&|| fc1.forward(&x))?),
        ("fc2", time(&|| fc2.forward(&h))?),
        ("qkv q8_0 (candle)", time(&|| qkv_q8.forward(&x))?),
        ("fc1 q8_0 (candle)", time(&|| fc1_q8.forward(&x))?),
        ("qkv int8 (ours)", time(&|| int8(&qkv, &x))?),
        ("fc1 int8 (ours)", time(&|| int8(&fc1, &x))?),
        ("proj int8 (ours)", time(&|| int8(&proj, &x))?),
        ("fc2 int8 (ours)", time(&|| int8(&fc2, &h))?),
        ("gelu", time(&|| gelu_erf(&h))?),
        ("layernorm", time(&|| norm.forward(&x))?),
        ("attention per view", time(&|| scaled_dot_product_attention(&q, &q, &q))?),
        ("attention across views", time(&|| scaled_dot_product_attention(&q_joint, &q_joint, &q_joint))?),
    ])
}
