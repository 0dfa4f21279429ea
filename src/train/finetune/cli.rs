//! `nodrift3r finetune`: its arguments (the run's options and its place in a data-parallel world) and the function
//! that turns them into a [`FinetuneConfig`] and runs it.

use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

use super::{prepare_distributed, run_distributed, FinetuneConfig};
use crate::cli::set_threads;
use crate::device::ComputeDevice;
use crate::train::distributed::{Collective, SingleProcess};
use crate::train::losses::LossWeights;
use crate::train::viewpoints::ViewpointSchedule;

#[derive(Args)]
pub struct FinetuneArgs {
    /// DA3 any-view model or RGC model: a folder (config.json + model.safetensors) or an HF repo id. A DA3 model is
    /// first turned into an RGC model under OUT/init/.
    #[arg(long)]
    model: String,
    /// Scene folders (COLMAP, transforms.json, cameras.json, RealEstate10K .txt), folders of scenes, or list files.
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Output folder: log.jsonl, curves.png, val/, checkpoints/, model/.
    #[arg(short, long)]
    output: PathBuf,
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Context views per clip: N, or MIN-MAX drawn per step.
    #[arg(long, default_value = "6")]
    views: String,
    /// Held-out target views per clip (frames between the context views), rendered from their true cameras.
    #[arg(long, default_value_t = 2)]
    targets: usize,
    /// Training resolution (the longest side, as `reconstruct --process-res`).
    #[arg(long, default_value_t = 224)]
    res: usize,
    /// upper_bound_resize | upper_bound_crop | lower_bound_resize | lower_bound_crop
    #[arg(long, default_value = "upper_bound_resize")]
    resize: String,
    /// Learning rate of the heads.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// The backbone's learning rate as a fraction of --lr.
    #[arg(long, default_value_t = 0.1)]
    backbone_lr_scale: f64,
    #[arg(long, default_value_t = 0.05)]
    weight_decay: f64,
    /// Linear warm-up steps (default: 5% of --steps).
    #[arg(long)]
    warmup: Option<usize>,
    /// Final learning rate of the cosine, as a fraction of the peak.
    #[arg(long, default_value_t = 0.01)]
    final_lr: f64,
    /// Global gradient-norm clip (0: off).
    #[arg(long, default_value_t = 1.0)]
    clip_grad: f64,
    /// Clips per optimizer step (gradient accumulation).
    #[arg(long, default_value_t = 1)]
    accumulate: usize,
    /// backbone | heads | none
    #[arg(long, default_value = "none")]
    freeze: String,
    #[arg(long, default_value_t = 1.0)]
    mse_weight: f64,
    #[arg(long, default_value_t = 0.05)]
    lpips_weight: f64,
    #[arg(long, default_value_t = 0.5)]
    cam_weight: f64,
    #[arg(long, default_value_t = 1.0)]
    ray_weight: f64,
    /// LPIPS backbone: vgg | alex
    #[arg(long, default_value = "vgg")]
    lpips_net: String,
    /// Turn off the overlap curriculum (the interval is --g-max throughout).
    #[arg(long)]
    no_curriculum: bool,
    /// Turn off the short-interval replay of the second half.
    #[arg(long)]
    no_replay: bool,
    /// Largest curriculum interval.
    #[arg(long, default_value_t = 15)]
    g_max: usize,
    /// DINOv2 checkpoint (HF layout folder or repo id) for the overlap scores; default: facebook/dinov2-small.
    #[arg(long)]
    overlap_model: Option<String>,
    #[arg(long, default_value_t = 500)]
    save_every: usize,
    /// Checkpoints kept.
    #[arg(long, default_value_t = 3)]
    keep: usize,
    /// Validation image every N steps (0: only at the end).
    #[arg(long, default_value_t = 100)]
    val_every: usize,
    /// Rasterizer: auto (GPU adapter, else CPU) | gpu | cpu
    #[arg(long, default_value = "auto")]
    renderer: String,
    /// wgpu adapter of the rasterizer: #N (index), pci:DOMAIN:BUS:DEV.FN, or a name substring. Default:
    /// SPLAT_WGPU_ADAPTER, else the GPU of the CUDA --device (matched by PCI bus id), else the best adapter.
    #[arg(long)]
    render_adapter: Option<String>,
    /// SH degree of a new Gaussian head.
    #[arg(long, default_value_t = 0)]
    sh_degree: usize,
    /// Continue the run in OUT from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    #[arg(long)]
    threads: Option<usize>,
    /// cpu, or cuda[:N] when built with the `cuda` feature. Default: cpu; in a data-parallel world (--world-size),
    /// cuda:$LOCAL_RANK when that variable is set, else cuda:RANK.
    #[arg(long)]
    device: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Data-parallel training: the number of processes (one per GPU; needs the `cuda` feature). Each accumulates
    /// --accumulate clips per step, so a step trains on WORLD_SIZE x ACCUMULATE clips.
    #[arg(long, default_value_t = 1)]
    world_size: usize,
    /// This process's rank in the world, 0..WORLD_SIZE (rank 0 writes every output).
    #[arg(long, default_value_t = 0)]
    rank: usize,
    /// File through which rank 0 hands the NCCL id to the other ranks: a path every rank sees (a shared
    /// filesystem across nodes) that does not exist yet; rank 0 removes it once the world is connected.
    #[arg(long)]
    rendezvous: Option<PathBuf>,
}

/// The world this process trains in: one process, or (with the `cuda` feature) one NCCL rank.
fn finetune_world(a: &FinetuneArgs, device: &candle_core::Device) -> Result<Box<dyn Collective>> {
    if a.world_size <= 1 {
        anyhow::ensure!(a.world_size == 1, "--world-size must be at least 1");
        anyhow::ensure!(a.rank == 0, "--rank {} needs --world-size above it", a.rank);
        anyhow::ensure!(a.rendezvous.is_none(), "--rendezvous is for data-parallel runs (--world-size > 1)");
        return Ok(Box::new(SingleProcess));
    }
    anyhow::ensure!(a.rank < a.world_size, "--rank {} is not in a world of {} (0..{})", a.rank, a.world_size, a.world_size);
    let Some(rendezvous) = &a.rendezvous else {
        anyhow::bail!("--world-size {} needs --rendezvous FILE (a path every rank sees)", a.world_size)
    };
    #[cfg(feature = "cuda")]
    {
        anyhow::ensure!(device.is_cuda(), "data-parallel training runs on CUDA devices: pass --device cuda:N");
        let world = crate::train::distributed::NcclWorld::new(a.rank, a.world_size, rendezvous, device)?;
        Ok(Box::new(world))
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = (rendezvous, device);
        anyhow::bail!(
            "--world-size {}: data-parallel training uses NCCL on CUDA GPUs; this binary was built without it \
             (build with `cargo build --release --features cuda` on a machine with the CUDA toolkit and NCCL)",
            a.world_size
        )
    }
}

/// Runs `nodrift3r finetune`.
pub fn run(a: FinetuneArgs) -> Result<()> {
    set_threads(a.threads)?;
    let device: ComputeDevice = match (&a.device, a.world_size > 1) {
        (Some(d), _) => d.parse()?,
        (None, false) => ComputeDevice::Cpu,
        (None, true) => {
            let local = std::env::var("LOCAL_RANK").ok().map(|v| v.parse::<usize>()).transpose();
            ComputeDevice::Cuda(local.context("LOCAL_RANK is not a number")?.unwrap_or(a.rank))
        }
    };
    #[cfg(not(feature = "cuda"))]
    if a.world_size > 1 {
        // say why before trying to open a CUDA device this build cannot have
        finetune_world(&a, &candle_core::Device::Cpu)?;
    }
    let candle_device = device.candle()?;
    let world = finetune_world(&a, &candle_device)?;
    let schedule = ViewpointSchedule {
        curriculum: !a.no_curriculum,
        replay: !a.no_replay,
        g_max: a.g_max,
        ..Default::default()
    };
    anyhow::ensure!(a.g_max >= 1, "--g-max must be at least 1");
    anyhow::ensure!(a.res >= 14, "--res must be at least 14");
    let weights = LossWeights { mse: a.mse_weight, lpips: a.lpips_weight, cam: a.cam_weight, ray: a.ray_weight };
    anyhow::ensure!(
        [weights.mse, weights.lpips, weights.cam, weights.ray].iter().all(|w| w.is_finite() && *w >= 0.0),
        "loss weights must be finite and non-negative"
    );
    let cfg = FinetuneConfig {
        model: a.model,
        data: a.data,
        out: a.output,
        steps: a.steps,
        views: a.views.parse()?,
        targets: a.targets,
        res: a.res,
        resize: a.resize.parse()?,
        lr: a.lr,
        backbone_lr_scale: a.backbone_lr_scale,
        weight_decay: a.weight_decay,
        warmup: a.warmup.unwrap_or(a.steps / 20),
        final_lr_factor: a.final_lr,
        clip_grad: (a.clip_grad > 0.0).then_some(a.clip_grad),
        accumulate: a.accumulate,
        freeze: a.freeze.parse()?,
        weights,
        lpips_net: a.lpips_net.parse()?,
        schedule,
        overlap_model: a.overlap_model,
        save_every: a.save_every,
        keep_checkpoints: a.keep,
        val_every: a.val_every,
        renderer: a.renderer.parse()?,
        render_adapter: a.render_adapter,
        sh_degree: a.sh_degree,
        seed: a.seed,
        resume: a.resume,
        device: candle_device,
    };
    if cfg.out.exists() && !cfg.out.is_dir() {
        anyhow::bail!("output {} exists and is not a directory", cfg.out.display());
    }
    let world = world.as_ref();
    let (scenes, oracle) = prepare_distributed(&cfg, world)?;
    let frames: usize = scenes.iter().map(|s| s.frames.len()).sum();
    if world.is_main() {
        eprintln!("dataset: {} scene(s), {frames} frames", scenes.len());
        if world.world_size() > 1 {
            eprintln!(
                "data-parallel: {} ranks x {} clips = {} clips per step",
                world.world_size(),
                cfg.accumulate,
                world.world_size() * cfg.accumulate
            );
        }
    }
    let summary = run_distributed(&cfg, &scenes, oracle.as_ref(), world)?;
    if world.is_main() {
        if let Some(r) = &summary.last {
            eprintln!("last step {}: loss {:.5}, context PSNR {:.2} dB", r.step + 1, r.loss, r.psnr);
        }
        println!("{}", summary.model_dir.display());
    }
    Ok(())
}
