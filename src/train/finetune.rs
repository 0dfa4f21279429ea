//! `nodrift3r finetune`: the paper's training recipe (§3.2-3.3) as one resumable loop.
//!
//! Per step: draw a scene, a view count and an interval (Dual-Frequency Viewpoint Scheduling), load the clip,
//! evaluate the objective (context views rendered from the predicted cameras, targets from their true ones), back-
//! propagate through the checkpointed network and the rasterizer, and take an AdamW step (backbone and heads in two
//! groups, warm-up + cosine, global-norm clipping, accumulation). Every `save_every` steps a checkpoint; at the end
//! `OUT/model/` (config.json + model.safetensors), a normal RGC model folder.
//!
//! [`run_distributed`] is the same loop as one rank of a data-parallel world (`train::distributed`): each rank
//! draws its share of the step's clips, the gradients are summed over the ranks, and every rank takes the step.

/// The `finetune` command: its clap arguments and the function that runs them.
pub mod cli;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::Rng;
use serde_json::json;

use super::distributed::{agree, Collective, SingleProcess};
use crate::lpips::{Lpips, Net};
use super::objective::{Clip, Objective, RenderIntrinsics, Targets};
use super::optimizer::{accumulate, named_gradients, AdamW, Gradients, Group, LrSchedule};
use super::render_op::{RasterBackend, SplatRenderer};
use super::report::{plot_curves, register_fonts, save_validation, StepLog, StepRecord};
use super::state::{self, step_rng, CheckpointState};
use super::viewpoints::{IntervalSource, ViewpointSchedule};
use crate::config::ModelConfig;
use super::clip::{load_clip, sample_clip, ClipFrames, ClipTensors};
use crate::data::Scene;
use crate::export::write_atomically;
use crate::model::checkpoint::backward;
use crate::model::net::Da3Model;
use crate::model::rgc_init::init_checkpoint;
use crate::preprocess::ResizeMethod;
use crate::train::losses::LossWeights;
use crate::weights::{resolve_model, StrictLoader, TrainableVars};

/// Which parameters train.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Freeze {
    None,
    Backbone,
    Heads,
}

impl std::str::FromStr for Freeze {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "none" => Self::None,
            "backbone" => Self::Backbone,
            "heads" => Self::Heads,
            _ => bail!("unknown --freeze `{s}` (backbone | heads | none)"),
        })
    }
}

/// Number of context views: fixed or drawn uniformly per step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ViewCount {
    pub min: usize,
    pub max: usize,
}

impl std::str::FromStr for ViewCount {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let parse = |t: &str| t.trim().parse::<usize>().with_context(|| format!("--views `{s}`: expected N or MIN-MAX"));
        let (min, max) = match s.split_once('-') {
            Some((a, b)) => (parse(a)?, parse(b)?),
            None => (parse(s)?, parse(s)?),
        };
        ensure!(min >= 2 && min <= max, "--views `{s}`: needs 2 <= MIN <= MAX (one view has no relative pose)");
        Ok(Self { min, max })
    }
}

/// How the rasterizer runs inside the training step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RendererChoice {
    Auto,
    Gpu,
    Cpu,
}

impl std::str::FromStr for RendererChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "auto" => Self::Auto,
            "gpu" => Self::Gpu,
            "cpu" => Self::Cpu,
            _ => bail!("unknown --renderer `{s}` (auto | gpu | cpu)"),
        })
    }
}

/// Everything a run is configured by.
#[derive(Clone, Debug)]
pub struct FinetuneConfig {
    pub model: String,
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    pub steps: usize,
    pub views: ViewCount,
    /// held-out views per clip (between the context views)
    pub targets: usize,
    pub res: usize,
    pub resize: ResizeMethod,
    /// heads' learning rate; the backbone's is `lr * backbone_lr_scale`
    pub lr: f64,
    pub backbone_lr_scale: f64,
    pub weight_decay: f64,
    pub warmup: usize,
    pub final_lr_factor: f64,
    pub clip_grad: Option<f64>,
    pub accumulate: usize,
    pub freeze: Freeze,
    pub weights: LossWeights,
    pub lpips_net: Net,
    pub schedule: ViewpointSchedule,
    /// DINOv2 checkpoint for the overlap scores (folder or repo id); `None`: the default
    pub overlap_model: Option<String>,
    pub save_every: usize,
    pub keep_checkpoints: usize,
    pub val_every: usize,
    pub renderer: RendererChoice,
    /// the wgpu adapter (`#N`, `pci:ID` or a name; see `splat_wgpu::AdapterChoice`); `None`: `SPLAT_WGPU_ADAPTER`,
    /// else the GPU of a CUDA `device`, else the best adapter
    pub render_adapter: Option<String>,
    pub sh_degree: usize,
    pub seed: u64,
    pub resume: bool,
    pub device: Device,
}

/// The settings a resumed run must share with the one it continues (the rest, e.g. `--steps`, may change).
/// `accumulate` is the effective one, clips per step over the whole world (W·A): a run may resume on another
/// number of GPUs as long as W·A stays the same, and then draws the same clips.
fn run_fingerprint(c: &FinetuneConfig, world_size: usize) -> serde_json::Value {
    json!({
        "model": c.model, "data": c.data, "views": [c.views.min, c.views.max], "targets": c.targets, "res": c.res,
        "resize": c.resize.name(), "lr": c.lr, "backbone_lr_scale": c.backbone_lr_scale, "weight_decay": c.weight_decay,
        "warmup": c.warmup, "accumulate": c.accumulate * world_size, "freeze": format!("{:?}", c.freeze),
        "weights": [c.weights.mse, c.weights.lpips, c.weights.cam, c.weights.ray], "seed": c.seed,
        "curriculum": c.schedule.curriculum, "replay": c.schedule.replay, "g_max": c.schedule.g_max,
    })
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct FinetuneSummary {
    pub steps_run: usize,
    pub resumed_from: Option<usize>,
    pub model_dir: PathBuf,
    pub last: Option<StepRecord>,
}

/// Per-scene `g_curr(τ)`: the largest interval whose overlap exceeds τ (see `train::overlap`).
pub trait IntervalOracle {
    fn g_curr(&self, scene: usize, threshold: f64) -> usize;
}

/// The model being trained with its parameters in optimizer groups.
struct Trainee {
    model: Da3Model,
    vars: TrainableVars,
    config_json: String,
}

fn is_backbone(name: &str) -> bool {
    name.starts_with("model.backbone.")
}

/// Loads (or first creates, from a plain DA3 model, under `OUT/init/`) the RGC model with trainable weights.
fn load_trainee(cfg: &FinetuneConfig) -> Result<Trainee> {
    let files = resolve_model(&cfg.model)?;
    let is_rgc = matches!(files.model_config()?, ModelConfig::Single(ref n) if n.rgc.is_some());
    let files = if is_rgc {
        files
    } else {
        let init = cfg.out.join("init");
        if !init.join("model.safetensors").is_file() || !init.join("config.json").is_file() {
            let r = init_checkpoint(&cfg.model, &init, cfg.sh_degree, cfg.seed)
                .with_context(|| format!("making an RGC model of {} in {}", cfg.model, init.display()))?;
            eprintln!(
                "{} is a DA3 model: its RGC version is {} ({} Gaussian-head tensors from the depth head, {} new)",
                cfg.model,
                init.display(),
                r.copied.len(),
                r.initialised.len()
            );
        }
        resolve_model(init.to_str().context("output path is not UTF-8")?)?
    };
    let mcfg = files.model_config()?;
    let (loader, vars) = StrictLoader::trainable(&files.weights, DType::F32, &cfg.device)?;
    let model = Da3Model::new(loader.vb.clone(), &mcfg)
        .with_context(|| format!("{} does not match the architecture in {}", files.weights.display(), files.config.display()))?;
    loader.finish()?;
    let config_json = std::fs::read_to_string(&files.config).with_context(|| format!("cannot read {}", files.config.display()))?;
    Ok(Trainee { model, vars, config_json })
}

/// The rasterizer backend a `--renderer` choice gives (auto: the GPU adapter, else the CPU with a warning), on the
/// adapter `adapter` names, else the one `SPLAT_WGPU_ADAPTER` names, else the physical GPU of a CUDA `device` (so each
/// rank of a data-parallel run rasterizes on its own GPU), else the best one.
pub fn make_renderer(choice: RendererChoice, device: &Device, adapter: Option<&str>) -> Result<RasterBackend> {
    let gpu = || -> Result<splat_wgpu::Renderer> {
        let chosen = match adapter {
            Some(a) => Some(splat_wgpu::AdapterChoice::parse(a)),
            None if std::env::var_os(splat_wgpu::gpu::ADAPTER_ENV).is_some_and(|v| !v.is_empty()) => None,
            None => crate::device::same_gpu_adapter(device)?,
        };
        let r = splat_wgpu::Renderer::with_config(&splat_wgpu::RendererConfig { adapter: chosen, ..Default::default() })?;
        // said on every device: which adapter rasterizes decides the run's numbers (a GPU's or lavapipe's floats)
        eprintln!("rasterizing on {} (pci {})", r.adapter_name(), r.pci_bus_id());
        Ok(r)
    };
    Ok(match choice {
        RendererChoice::Cpu => RasterBackend::CpuF32,
        RendererChoice::Gpu => RasterBackend::Gpu(Arc::new(gpu()?)),
        RendererChoice::Auto => match gpu() {
            Ok(r) => RasterBackend::Gpu(Arc::new(r)),
            Err(e) => {
                eprintln!("warning: no GPU adapter ({e:#}); rendering on the CPU");
                RasterBackend::CpuF32
            }
        },
    })
}

/// One drawn clip: which scene and frames, and why this interval.
#[derive(Clone, Debug, PartialEq)]
pub struct Draw {
    pub scene: usize,
    pub frames: ClipFrames,
    pub source: IntervalSource,
    pub threshold: f64,
}

/// The draw group (`step_rng`'s `sub`) of micro-step `micro` on rank `rank` when every rank accumulates
/// `accumulate` clips: `rank * accumulate + micro`. Rank r of a world of W takes groups rA..rA+A-1 of the W·A
/// groups a single process accumulating W·A clips draws from, so the world trains on the same clips.
pub fn shard_sub(rank: usize, accumulate: usize, micro: usize) -> u64 {
    (rank * accumulate + micro) as u64
}

fn draw_clip(cfg: &FinetuneConfig, scenes: &[Scene], oracle: &dyn IntervalOracle, step: usize, sub: u64) -> Result<Draw> {
    let mut rng = step_rng(cfg.seed, step, sub);
    let scene = rng.random_range(0..scenes.len());
    let views = rng.random_range(cfg.views.min..=cfg.views.max);
    let choice = cfg.schedule.choose(step, cfg.steps, |tau| oracle.g_curr(scene, tau), &mut rng);
    let frames = sample_clip(scenes[scene].frames.len(), views, choice.interval, cfg.targets, &mut rng)
        .with_context(|| format!("scene `{}`", scenes[scene].name))?;
    Ok(Draw { scene, frames, source: choice.source, threshold: choice.threshold })
}

/// The clips rank `rank` trains on in step `step`, one per micro-step (`cfg.accumulate` of them), as the training
/// loop draws them (see [`shard_sub`]).
pub fn rank_draws(cfg: &FinetuneConfig, scenes: &[Scene], oracle: &dyn IntervalOracle, step: usize, rank: usize) -> Result<Vec<Draw>> {
    (0..cfg.accumulate).map(|m| draw_clip(cfg, scenes, oracle, step, shard_sub(rank, cfg.accumulate, m))).collect()
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

fn psnr_of(rendered: &Tensor, target: &Tensor) -> Result<f64> {
    let m = scalar(&(rendered.to_dtype(DType::F64)? - target.to_dtype(DType::F64)?)?.sqr()?.mean_all()?)?;
    Ok(-10.0 * m.max(1e-12).log10())
}

/// Runs (or continues, with `resume`) a fine-tuning run on already loaded and validated scenes, in one process.
pub fn run(cfg: &FinetuneConfig, scenes: &[Scene], oracle: &dyn IntervalOracle) -> Result<FinetuneSummary> {
    run_distributed(cfg, scenes, oracle, &SingleProcess)
}

/// A 52-bit digest (exact in an f64) of the options every rank of a world must share (FNV-1a).
fn options_digest(cfg: &FinetuneConfig) -> u64 {
    let text = format!("{} {} {} {} {}", run_fingerprint(cfg, 1), cfg.steps, cfg.save_every, cfg.val_every, cfg.final_lr_factor);
    let h = text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    h >> 12
}

/// Gives every rank rank 0's weights (all of them, trained or frozen) and, after a resume (`start > 0`), its
/// optimizer moments and step count: the ranks start identical by construction, whatever each loaded.
fn sync_from_main(world: &dyn Collective, vars: &TrainableVars, opt: &mut AdamW, start: usize) -> Result<()> {
    let named = vars.named();
    let mut weights: Gradients = named.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
    world.broadcast_from_main(&mut weights)?;
    let main = world.is_main();
    if !main {
        for (n, v) in &named {
            v.set(&weights[n])?;
        }
    }
    if start > 0 {
        let mut moments = opt.state_tensors();
        world.broadcast_from_main(&mut moments)?;
        if !main {
            opt.load_state(&moments, start)?;
        }
    }
    Ok(())
}

/// [`run`] as one rank of a data-parallel world (see `train::distributed`). Every rank holds the whole model and
/// draws `cfg.accumulate` clips per step ([`rank_draws`]); the gradients are summed over the world and scaled by
/// 1/(W·A), so each optimizer step is the one a single process accumulating W·A clips takes, on the same clips.
/// Rank 0 alone touches `cfg.out`: it reads the checkpoint to resume from (and hands weights and moments to the
/// others), writes log.jsonl, curves, validation images, checkpoints and `OUT/model/`; the other ranks only read
/// `OUT/init/` when rank 0 made an RGC model of a DA3 one there. After every step the ranks agree on whether each
/// succeeded, so an error on one rank stops all of them at the same step. The summary's `last` record is rank 0's
/// on rank 0 (other ranks report their own first clip of the step in it).
///
/// The loop is the paper's recipe step by step; `world` is handed to [`Training::set_up`] once and every collective
/// goes through it from there.
pub fn run_distributed(cfg: &FinetuneConfig, scenes: &[Scene], oracle: &dyn IntervalOracle, world: &dyn Collective) -> Result<FinetuneSummary> {
    let mut run = Training::set_up(cfg, scenes, oracle, world)?;
    for step in run.start..cfg.steps {
        let t0 = Instant::now();
        // this rank's clips: each drawn by Dual-Frequency Viewpoint Scheduling (scene, view count, interval g(t)),
        // L = L_rgb + λ_cam·L_cam + λ_ray·L_ray evaluated on it and back-propagated, the gradients accumulated
        let mut batch = run.accumulate_clips(step)?;
        // the world's sums of the gradients and loss terms (nothing to do in one process)
        run.sum_over_world(step, &mut batch)?;
        // one AdamW step on the mean over the world's W·A clips (warm-up + cosine, global-norm clip)
        let record = run.optimizer_step(step, &batch, t0)?;
        // rank 0: log, validation image, checkpoint
        run.write_step(step, record, &batch)?;
    }
    run.finish()
}

/// One rank's run from [`Training::set_up`] to [`Training::finish`]: the world it runs in, the model with its
/// optimizer and objective, and (rank 0) the outputs.
struct Training<'a> {
    cfg: &'a FinetuneConfig,
    scenes: &'a [Scene],
    oracle: &'a dyn IntervalOracle,
    world: &'a dyn Collective,
    rank: usize,
    size: usize,
    main: bool,
    ckpt_root: PathBuf,
    trainee: Trainee,
    opt: AdamW,
    /// the trained parameters by name (the optimizer's), and their variables for the backward
    trained: Vec<(String, candle_core::Var)>,
    trained_vars: Vec<candle_core::Var>,
    /// the settings a resume must share (`run_fingerprint`), stored in every checkpoint
    fingerprint: serde_json::Value,
    objective: Objective,
    schedule: LrSchedule,
    /// the first step this run takes (after a resumed checkpoint's)
    start: usize,
    /// rank 0's log.jsonl
    log: Option<StepLog>,
    /// rank 0: every record of the run; the other ranks: the last step's
    records: Vec<StepRecord>,
    bar: Option<indicatif::ProgressBar>,
    /// the newest checkpoint, named in the message of a failed step
    last_good: Option<PathBuf>,
    warned_missing: bool,
    /// clips per step over the world (W·A)
    clips: f64,
}

/// One step's clips: their gradients and loss terms, this rank's until [`Training::sum_over_world`], the world's
/// after it.
struct StepBatch {
    grads: Gradients,
    /// loss, rgb, mse, lpips, cam, ray, summed over the clips
    sums: [f64; 6],
    /// whether any clip had an lpips, cam, ray term
    has: [bool; 3],
    /// context-view PSNR, summed over the clips
    psnr: f64,
    /// the step's first clip (its draw, tensors and rendered views), for the record and the validation image
    first: Option<(Draw, ClipTensors, Tensor)>,
}

impl<'a> Training<'a> {
    /// Everything before the first step, the ranks in step: rank 0 sets up `OUT` and every rank checks it runs rank
    /// 0's options; the model (rank 0 first); the optimizer; the step to start at (a checkpoint's, whose weights and
    /// moments then reach every rank); rank 0's log; the objective (LPIPS and the rasterizer).
    fn set_up(cfg: &'a FinetuneConfig, scenes: &'a [Scene], oracle: &'a dyn IntervalOracle, world: &'a dyn Collective) -> Result<Self> {
        ensure!(!scenes.is_empty(), "the dataset has no scenes");
        ensure!(cfg.steps > 0, "--steps must be positive");
        ensure!(cfg.accumulate >= 1, "--accumulate must be at least 1");
        ensure!(cfg.save_every >= 1, "--save-every must be at least 1");
        let (rank, size) = (world.rank(), world.world_size());
        ensure!(size >= 1 && rank < size, "rank {rank} in a world of {size}");
        let main = world.is_main();
        let ckpt_root = cfg.out.join("checkpoints");
        prepare_output(cfg, world, &ckpt_root)?;
        let trainee = load_trainee_on_every_rank(cfg, world)?;
        let mut opt = optimizer(cfg, &trainee.vars)?;
        let trained = opt.params();
        let trained_vars: Vec<candle_core::Var> = trained.iter().map(|(_, v)| v.clone()).collect();
        let fingerprint = run_fingerprint(cfg, size);
        let start = resume(cfg, world, &ckpt_root, &trainee.vars, &mut opt, &fingerprint)?;
        let opened = if main {
            StepLog::open(&cfg.out.join("log.jsonl"), Some(start.saturating_sub(1)).filter(|_| start > 0)).map(|(l, r)| (Some(l), r))
        } else {
            Ok((None, Vec::new()))
        };
        let (log, records) = agree(world, opened, "opening the log on rank 0")?;
        let objective = objective(cfg, world)?;
        let schedule = LrSchedule { warmup: cfg.warmup, total: cfg.steps, final_factor: cfg.final_lr_factor };
        let bar = if main { progress_bar(cfg.steps, start) } else { None };
        let last_good = if main { state::list(&ckpt_root).ok().and_then(|mut l| l.pop()).map(|(_, p)| p) } else { None };
        Ok(Self {
            cfg,
            scenes,
            oracle,
            world,
            rank,
            size,
            main,
            ckpt_root,
            trainee,
            opt,
            trained,
            trained_vars,
            fingerprint,
            objective,
            schedule,
            start,
            log,
            records,
            bar,
            last_good,
            warned_missing: false,
            clips: (size * cfg.accumulate) as f64,
        })
    }

    /// The newest checkpoint, for the message of a failed step.
    fn kept(&self) -> String {
        self.last_good.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none yet".into())
    }

    /// This rank's `cfg.accumulate` clips of step `step` ([`Training::train_on_clip`] each); then the ranks agree on
    /// whether every clip of every rank succeeded.
    fn accumulate_clips(&self, step: usize) -> Result<StepBatch> {
        let mut batch = StepBatch { grads: Gradients::new(), sums: [0f64; 6], has: [false; 3], psnr: 0.0, first: None };
        let outcome = (0..self.cfg.accumulate).try_for_each(|micro| self.train_on_clip(step, micro, &mut batch));
        agree(self.world, outcome, &format!("step {step}; stopped. Last good checkpoint: {}", self.kept()))?;
        Ok(batch)
    }

    /// Micro-step `micro` of step `step`: the clip the viewpoint schedule draws, the objective on it, and its
    /// gradients (through the checkpointed network and the rasterizer) and loss terms added to `batch`.
    fn train_on_clip(&self, step: usize, micro: usize, batch: &mut StepBatch) -> Result<()> {
        let (cfg, rank) = (self.cfg, self.rank);
        // Dual-Frequency Viewpoint Scheduling: the overlap curriculum's g(t) clipped at g_max, or (second half) the
        // small-interval replay
        let draw = draw_clip(cfg, self.scenes, self.oracle, step, shard_sub(rank, cfg.accumulate, micro))?;
        let scene = &self.scenes[draw.scene];
        let clip = load_clip(scene, &draw.frames, cfg.res, cfg.resize, DType::F32, &cfg.device)?;
        let on_rank = if self.size > 1 { format!(" (rank {rank})") } else { String::new() };
        // L = L_rgb + λ_cam·L_cam + λ_ray·L_ray: context views rendered from the predicted cameras, targets from their
        // true ones. A diverged model fails either here (e.g. non-finite cameras reach the rasterizer) or in the loss
        let terms = self.objective.evaluate(&self.trainee.model, &as_objective_clip(&clip), &RenderIntrinsics::Predicted).map_err(|e| {
            anyhow::anyhow!(
                "step {step} failed on scene `{}` (frames {:?}){on_rank}: {e:#}; stopped. Last good checkpoint: {}",
                scene.name,
                draw.frames.context,
                self.kept()
            )
        })?;
        let total = scalar(&terms.total)?;
        if !total.is_finite() {
            bail!(
                "step {step}: the loss is {total} on scene `{}` (frames {:?}){on_rank}; stopped. Last good checkpoint: {}",
                scene.name,
                draw.frames.context,
                self.kept()
            );
        }
        let store = backward(&terms.total, &self.trained_vars)?;
        accumulate(&mut batch.grads, named_gradients(&store, &self.trained))?;
        let opt_val = |t: &Option<Tensor>| -> Result<Option<f64>> { t.as_ref().map(scalar).transpose() };
        let (lp, cam, ray) = (opt_val(&terms.lpips)?, opt_val(&terms.cam)?, opt_val(&terms.ray)?);
        let mse = scalar(&terms.mse)?;
        batch.sums[0] += total;
        batch.sums[1] += cfg.weights.mse * mse + cfg.weights.lpips * lp.unwrap_or(0.0);
        batch.sums[2] += mse;
        for (i, v) in [lp, cam, ray].into_iter().enumerate() {
            if let Some(v) = v {
                batch.sums[3 + i] += v;
                batch.has[i] = true;
            }
        }
        batch.psnr += psnr_of(&terms.rendered.narrow(0, 0, terms.context_views)?, &clip.rgb)?;
        if micro == 0 {
            batch.first = Some((draw, clip, terms.rendered));
        }
        Ok(())
    }

    /// In a world of several ranks: the world's loss terms (summed in rank order), and which parameters got a
    /// gradient anywhere (a rank whose clips gave one none joins the sum with zeros, so every rank reduces the same
    /// tensors), then the gradients' sum.
    fn sum_over_world(&self, step: usize, batch: &mut StepBatch) -> Result<()> {
        if self.size > 1 {
            let mut stats: Vec<f64> = batch.sums.to_vec();
            stats.extend(batch.has.iter().map(|&h| h as u8 as f64));
            stats.push(batch.psnr);
            stats.extend(self.trained.iter().map(|(n, _)| batch.grads.contains_key(n) as u8 as f64));
            self.world.all_reduce_stats(&mut stats)?;
            batch.sums.copy_from_slice(&stats[..6]);
            batch.has.iter_mut().zip(&stats[6..9]).for_each(|(h, &s)| *h = s > 0.0);
            batch.psnr = stats[9];
            for ((name, var), &got) in self.trained.iter().zip(&stats[10..]) {
                if got > 0.0 && !batch.grads.contains_key(name) {
                    batch.grads.insert(name.clone(), var.as_tensor().zeros_like()?);
                }
            }
            self.world.all_reduce_sum(&mut batch.grads).with_context(|| format!("step {step}: summing the gradients over the world"))?;
        }
        Ok(())
    }

    /// AdamW (backbone and heads groups) on the gradients scaled by 1/(W·A), at the step's warm-up + cosine learning
    /// rate, clipped to `cfg.clip_grad`; the step's record.
    fn optimizer_step(&mut self, step: usize, batch: &StepBatch, t0: Instant) -> Result<StepRecord> {
        let cfg = self.cfg;
        if self.main && !self.warned_missing {
            let missing = self.opt.missing_gradients(&batch.grads);
            if !missing.is_empty() {
                eprintln!("note: {} trained tensors get no gradient from this objective (e.g. `{}`)", missing.len(), missing[0]);
            }
            self.warned_missing = true;
        }
        let factor = self.schedule.factor(step);
        let stepped = self.opt.step(&batch.grads, factor, 1.0 / self.clips, cfg.clip_grad);
        let stats = stepped.map_err(|e| {
            let scene = batch.first.as_ref().map(|(d, _, _)| self.scenes[d.scene].name.as_str()).unwrap_or("?");
            let kept = self.kept();
            anyhow::anyhow!("step {step} on scene `{scene}`: {e:#}; stopped. Last good checkpoint: {kept}")
        })?;
        let n = self.clips;
        let (draw, _, _) = batch.first.as_ref().expect("at least one micro-step");
        Ok(StepRecord {
            step,
            loss: batch.sums[0] / n,
            rgb: batch.sums[1] / n,
            mse: batch.sums[2] / n,
            lpips: batch.has[0].then(|| batch.sums[3] / n),
            cam: batch.has[1].then(|| batch.sums[4] / n),
            ray: batch.has[2].then(|| batch.sums[5] / n),
            psnr: batch.psnr / n,
            lr: cfg.lr * factor,
            interval: draw.frames.interval,
            interval_source: serde_json::to_value(draw.source)?.as_str().unwrap_or("").to_string(),
            threshold: draw.threshold,
            views: draw.frames.context.len(),
            targets: draw.frames.targets.len(),
            scene: self.scenes[draw.scene].name.clone(),
            grad_norm: stats.grad_norm,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }

    /// Rank 0's writes of step `step` ([`Training::write_on_main`]); the other ranks wait here (also around every
    /// checkpoint), learn whether they failed, and keep the step's record and checkpoint name.
    fn write_step(&mut self, step: usize, record: StepRecord, batch: &StepBatch) -> Result<()> {
        let cfg = self.cfg;
        let (_, clip, rendered) = batch.first.as_ref().expect("at least one micro-step");
        let done = step + 1;
        let save_due = done % cfg.save_every == 0 || done == cfg.steps;
        let written = self.write_on_main(done, save_due, &record, clip, rendered);
        agree(self.world, written, &format!("step {step}: writing the log or checkpoint on rank 0"))?;
        if !self.main {
            if save_due {
                self.last_good = Some(self.ckpt_root.join(format!("step-{done:07}"))); // rank 0 wrote it (state::save's name)
            }
            self.records.clear();
            self.records.push(record);
        }
        Ok(())
    }

    /// On rank 0 (the one with a log): the log line and progress, every `val_every` steps a validation image, and
    /// when `save_due` a checkpoint and the curves. Nothing on the other ranks.
    fn write_on_main(&mut self, done: usize, save_due: bool, record: &StepRecord, clip: &ClipTensors, rendered: &Tensor) -> Result<()> {
        let cfg = self.cfg;
        let Some(log) = self.log.as_mut() else { return Ok(()) };
        log.append(record)?;
        report_progress(&self.bar, record, cfg.steps);
        self.records.push(record.clone());
        if (cfg.val_every > 0 && done % cfg.val_every == 0) || done == cfg.steps {
            let mut all = clip.rgb.clone();
            if let Some(t) = &clip.targets {
                all = Tensor::cat(&[all, t.rgb.clone()], 0)?;
            }
            save_validation(&clip.rgb, rendered, &all, &cfg.out.join("val").join(format!("step-{done}.png")))?;
        }
        if save_due {
            let st = CheckpointState { step: done, seed: cfg.seed, run: self.fingerprint.clone() };
            self.last_good = Some(state::save(&self.ckpt_root, &self.trainee.vars, &self.opt, &st, cfg.keep_checkpoints)?);
            plot_curves(&self.records, &cfg.out.join("curves.png"))?;
        }
        Ok(())
    }

    /// After the last step: rank 0 writes `OUT/model/` and the final curves; the run's summary.
    fn finish(self) -> Result<FinetuneSummary> {
        let cfg = self.cfg;
        if let Some(b) = &self.bar {
            b.finish();
        }
        let model_dir = cfg.out.join("model");
        let written = if self.main {
            write_model(&model_dir, &self.trainee.vars, &self.trainee.config_json).and_then(|_| plot_curves(&self.records, &cfg.out.join("curves.png")))
        } else {
            Ok(())
        };
        agree(self.world, written, "writing the model on rank 0")?;
        let start = self.start;
        Ok(FinetuneSummary { steps_run: cfg.steps.saturating_sub(start), resumed_from: (start > 0).then_some(start), model_dir, last: self.records.last().cloned() })
    }
}

/// Rank 0 creates `OUT` (and refuses one that holds checkpoints unless resuming); in a world of several ranks, every
/// rank checks that it was started with rank 0's options.
fn prepare_output(cfg: &FinetuneConfig, world: &dyn Collective, ckpt_root: &Path) -> Result<()> {
    let (rank, size, main) = (world.rank(), world.world_size(), world.is_main());
    let setup = || -> Result<()> {
        if main {
            std::fs::create_dir_all(&cfg.out).with_context(|| format!("cannot create {}", cfg.out.display()))?;
            register_fonts();
            if !cfg.resume && !state::list(ckpt_root)?.is_empty() {
                bail!("{} already holds checkpoints: pass --resume to continue that run, or choose another -o", ckpt_root.display());
            }
        }
        Ok(())
    };
    agree(world, setup(), "setting up the output folder on rank 0")?;
    if size > 1 {
        // every rank must run the same loop (the same steps, clips and collectives): compare the options
        let mut seen = vec![0f64; size];
        seen[rank] = options_digest(cfg) as f64;
        world.all_reduce_stats(&mut seen)?;
        if let Some(r) = (1..size).find(|&r| seen[r] != seen[0]) {
            bail!("rank {r} was started with other training options than rank 0: start every rank with the same ones (only --rank differs)");
        }
    }
    Ok(())
}

/// The model on every rank, rank 0 first: it may have to make the RGC model under OUT/init/ that the others then load.
fn load_trainee_on_every_rank(cfg: &FinetuneConfig, world: &dyn Collective) -> Result<Trainee> {
    let first = if world.is_main() { load_trainee(cfg).map(Some) } else { Ok(None) };
    let first = agree(world, first, "loading the model on rank 0")?;
    let loaded = match first {
        Some(t) => Ok(t),
        None => load_trainee(cfg),
    };
    agree(world, loaded, "loading the model")
}

/// AdamW over the parameters `cfg.freeze` leaves trained, in two groups: the backbone at `lr · backbone_lr_scale`,
/// the heads at `lr`.
fn optimizer(cfg: &FinetuneConfig, vars: &TrainableVars) -> Result<AdamW> {
    let groups = vec![
        Group { name: "backbone".into(), lr: cfg.lr * cfg.backbone_lr_scale, weight_decay: cfg.weight_decay },
        Group { name: "heads".into(), lr: cfg.lr, weight_decay: cfg.weight_decay },
    ];
    let params: Vec<(String, candle_core::Var, usize)> = vars
        .named()
        .into_iter()
        .filter(|(n, _)| match cfg.freeze {
            Freeze::None => true,
            Freeze::Backbone => !is_backbone(n),
            Freeze::Heads => is_backbone(n),
        })
        .map(|(n, v)| {
            let g = if is_backbone(&n) { 0 } else { 1 };
            (n, v, g)
        })
        .collect();
    ensure!(!params.is_empty(), "--freeze {:?} leaves nothing to train", cfg.freeze);
    AdamW::new(params, groups)
}

/// The step to start at: 0, or with `--resume` the step of rank 0's newest checkpoint (written by a run with the
/// same `fingerprint`), restored into `vars` and `opt` on rank 0 and then handed to every rank.
fn resume(cfg: &FinetuneConfig, world: &dyn Collective, ckpt_root: &Path, vars: &TrainableVars, opt: &mut AdamW, fingerprint: &serde_json::Value) -> Result<usize> {
    let main = world.is_main();
    let restored = if main && cfg.resume { state::restore_latest(ckpt_root, vars, opt) } else { Ok(None) };
    let restored = restored.and_then(|s| match s {
        Some(s) if s.run != *fingerprint => bail!(
            "{}: the checkpoint was written by a run with other settings ({}); resume with the same options",
            ckpt_root.display(),
            s.run
        ),
        s => Ok(s),
    });
    let resumed = agree(world, restored, "restoring the checkpoint on rank 0")?;
    if main {
        if let Some(s) = &resumed {
            eprintln!("resuming after step {} from {}", s.step, ckpt_root.display());
        } else if cfg.resume {
            eprintln!("--resume: no checkpoint in {}, starting from step 0", ckpt_root.display());
        }
    }
    let mut start = [resumed.as_ref().map(|s| s.step).unwrap_or(0) as f64];
    world.all_reduce_stats(&mut start)?; // only rank 0 contributes
    let start = start[0] as usize;
    if world.world_size() > 1 {
        sync_from_main(world, vars, opt, start)?;
    }
    Ok(start)
}

/// The paper's objective `L = L_rgb + λ_cam·L_cam + λ_ray·L_ray` (`L_rgb = λ_mse·MSE + λ_lpips·LPIPS`) with its LPIPS
/// network (when weighted) and rasterizer, on every rank.
fn objective(cfg: &FinetuneConfig, world: &dyn Collective) -> Result<Objective> {
    let lpips = if cfg.weights.lpips > 0.0 {
        Some(Lpips::load_default(cfg.lpips_net, &cfg.device).context("the LPIPS term needs its weights (or pass --lpips-weight 0)"))
    } else {
        None
    };
    agree(world, lpips.transpose().and_then(|lpips| Ok((lpips, make_renderer(cfg.renderer, &cfg.device, cfg.render_adapter.as_deref())?))), "setting up the objective")
        .map(|(lpips, backend)| Objective {
            weights: cfg.weights,
            renderer: SplatRenderer { backend, options: Default::default(), width: 0, height: 0 },
            lpips,
        })
}

fn as_objective_clip(c: &ClipTensors) -> Clip<'_> {
    Clip {
        images: &c.images,
        target_rgb: &c.rgb,
        gt_pose: Some(&c.gt_pose),
        gt_rays: Some(&c.gt_rays),
        targets: c.targets.as_ref().map(|t| Targets { rgb: &t.rgb, w2c: &t.w2c, intrinsics: &t.intrinsics, context_w2c: &c.gt_w2c }),
    }
}

/// `OUT/model/`: the trained weights under their stored names and the RGC config (written last: a folder with a
/// config.json is complete).
pub fn write_model(dir: &Path, vars: &TrainableVars, config_json: &str) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let tensors: std::collections::HashMap<String, Tensor> = vars.named().into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    write_atomically(&dir.join("model.safetensors"), |tmp| Ok(candle_core::safetensors::save(&tensors, tmp)?))?;
    write_atomically(&dir.join("config.json"), |tmp| Ok(std::fs::write(tmp, config_json)?))
}

fn progress_bar(total: usize, start: usize) -> Option<indicatif::ProgressBar> {
    if !std::io::stderr().is_terminal() {
        return None;
    }
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{per_sec}, ETA {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(start as u64);
    Some(bar)
}

fn report_progress(bar: &Option<indicatif::ProgressBar>, r: &StepRecord, total: usize) {
    let opt = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into());
    let msg = format!(
        "loss {:.4} mse {:.4} lpips {} cam {} ray {} psnr {:.2} g {}",
        r.loss,
        r.mse,
        opt(r.lpips),
        opt(r.cam),
        opt(r.ray),
        r.psnr,
        r.interval
    );
    match bar {
        Some(b) => {
            b.set_message(msg);
            b.inc(1);
        }
        None => eprintln!("step {}/{total} {msg} ({:.2} s)", r.step + 1, r.seconds),
    }
}

/// `g_curr` from each scene's overlap matrix.
pub struct OverlapOracle(pub Vec<super::overlap::OverlapMatrix>);

impl IntervalOracle for OverlapOracle {
    fn g_curr(&self, scene: usize, threshold: f64) -> usize {
        self.0[scene].g_curr(threshold)
    }
}

/// The oracle of a run without the overlap curriculum (it is never asked).
pub struct NoCurriculum;

impl IntervalOracle for NoCurriculum {
    fn g_curr(&self, _: usize, _: f64) -> usize {
        1
    }
}

/// Loads and checks the dataset (every problem reported before any training) and, when the curriculum is on, the
/// overlap scores of every scene (cached under `OUT/overlap/`).
pub fn prepare(cfg: &FinetuneConfig) -> Result<(Vec<Scene>, Box<dyn IntervalOracle>)> {
    let scenes = crate::data::dataset::load_dataset(&cfg.data)?;
    crate::data::dataset::validate(&scenes, cfg.views.max)?;
    if !cfg.schedule.curriculum {
        return Ok((scenes, Box::new(NoCurriculum)));
    }
    let features = super::overlap::load_overlap_model(cfg.overlap_model.as_deref(), Some(&cfg.model), &cfg.device)?;
    let cache = cfg.out.join("overlap");
    let t = Instant::now();
    let matrices = scenes
        .iter()
        .map(|s| super::overlap::overlap_scores(s, &features, &cache))
        .collect::<Result<Vec<_>>>()?;
    eprintln!("overlap scores of {} scene(s) ready in {:.1}s ({})", scenes.len(), t.elapsed().as_secs_f64(), cache.display());
    Ok((scenes, Box::new(OverlapOracle(matrices))))
}

/// [`prepare`] on one rank of a data-parallel world: rank 0 first (it validates the dataset and computes the
/// overlap scores into `OUT/overlap/`), then the others (reading that cache); an error on any rank stops all.
pub fn prepare_distributed(cfg: &FinetuneConfig, world: &dyn Collective) -> Result<(Vec<Scene>, Box<dyn IntervalOracle>)> {
    let first = if world.is_main() { prepare(cfg).map(Some) } else { Ok(None) };
    let first = agree(world, first, "loading the dataset on rank 0")?;
    let prepared = match first {
        Some(p) => Ok(p),
        None => prepare(cfg),
    };
    agree(world, prepared, "loading the dataset")
}
