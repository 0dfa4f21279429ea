//! `nodrift3r`: the command-line front end.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

use nodrift3r::export::{self, ExportFormat};
use nodrift3r::inputs::{video::Sampling, InputOptions};
use nodrift3r::pipeline::{ComputeDevice, Engine, ReconstructOptions};
use nodrift3r::weights::DEFAULT_MODEL;

#[global_allocator]
static ALLOCATOR: nodrift3r::hugepages::HugePageAlloc = nodrift3r::hugepages::HugePageAlloc;

#[derive(Parser)]
#[command(name = "nodrift3r", version, about = "Pose-free feed-forward 3D reconstruction (Depth Anything 3 on candle)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict depth, cameras and points for a set of views.
    Reconstruct(ReconstructArgs),
    /// Render a Gaussian scene (.ply) for the cameras of a cameras.json and/or an orbit.
    Render(RenderArgs),
    /// Time a real-sized network with random weights (per stage, with peak memory).
    Bench(BenchArgs),
    /// Turn a DA3 checkpoint into a Raymap-Guided Coupling (RGC) checkpoint: Gaussians lifted from rays and depth.
    RgcInit(RgcInitArgs),
    /// Write a synthetic scene with exact cameras (a textured room rendered along a camera path) as cameras.json + PNGs.
    Synthesize(SynthesizeArgs),
    /// Fine-tune a DA3 or RGC model with the paper's objective and viewpoint schedule on posed scenes.
    Finetune(FinetuneArgs),
    /// Image metrics (PSNR, SSIM, LPIPS) of predicted views against ground truth, and/or pose metrics (AUC, RRA/RTA,
    /// ATE) of predicted cameras against true ones.
    Metrics(MetricsArgs),
    /// Evaluate models on posed scenes at several view counts: pose accuracy (both protocols), rendering quality of
    /// held-out views, depth accuracy; writes metrics.json, table.md, drift.png and the renders.
    Eval(EvalArgs),
    /// Serve a local web page showing a reconstruction folder's Gaussians (or points) and cameras.
    View(ViewArgs),
}

#[derive(Args)]
struct ViewArgs {
    /// The folder `reconstruct -o` wrote: gaussians.ply (else points.ply) and cameras.json.
    out: PathBuf,
    /// Address to listen on (127.0.0.1: this machine only).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0: any free port).
    #[arg(long, default_value_t = 8080)]
    port: u16,
}

fn view(a: ViewArgs) -> Result<()> {
    let scene = nodrift3r::view::SceneFiles::discover(&a.out)?;
    let (kind, count, cameras) = (scene.kind.file_name(), scene.count, scene.cameras);
    let server = nodrift3r::view::serve(scene, &a.host, a.port)?;
    let addr = server.local_addr()?;
    match cameras {
        Some(n) => eprintln!("serving {} ({count} vertices) and {n} cameras from {}; Ctrl-C stops", kind, a.out.display()),
        None => eprintln!("serving {} ({count} vertices) from {} (no cameras.json); Ctrl-C stops", kind, a.out.display()),
    }
    println!("http://{addr}/");
    server.run()
}

#[derive(Args)]
struct SynthesizeArgs {
    /// Output scene folder.
    #[arg(short, long)]
    output: PathBuf,
    #[arg(long, default_value_t = 128)]
    frames: usize,
    /// WIDTHxHEIGHT
    #[arg(long, default_value = "224x224")]
    size: String,
    /// forward | orbit | drift
    #[arg(long, default_value = "forward")]
    path: String,
    /// Horizontal field of view in degrees.
    #[arg(long, default_value_t = 70.0)]
    fov: f64,
    /// Photo that textures the room.
    #[arg(long, default_value = "fixtures/examples/view_0.jpg")]
    texture: PathBuf,
    /// Gaussians across the room's width.
    #[arg(long, default_value_t = 160)]
    density: usize,
    /// cameras (cameras.json) | transforms (nerfstudio transforms.json) | colmap (images/ + sparse/0 text);
    /// cameras.json and depth.safetensors are always written.
    #[arg(long, default_value = "cameras")]
    layout: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn synthesize(a: SynthesizeArgs) -> Result<()> {
    let (w, h) = a
        .size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .with_context(|| format!("--size `{}`: expected WIDTHxHEIGHT", a.size))?;
    anyhow::ensure!(a.density >= 4, "--density must be at least 4");
    let spec = nodrift3r::data::synthetic::SyntheticSpec {
        frames: a.frames,
        width: w,
        height: h,
        path: a.path.parse()?,
        fov_deg: a.fov,
        texture: a.texture,
        resolution: a.density,
        seed: a.seed,
    };
    let cams = nodrift3r::data::synthetic::generate_as(&spec, &a.output, a.layout.parse()?)?;
    eprintln!("wrote {} frames of {w}x{h} and cameras.json", cams.cameras.len());
    println!("{}", a.output.display());
    Ok(())
}

#[derive(Args)]
struct FinetuneArgs {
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
fn finetune_world(a: &FinetuneArgs, device: &candle_core::Device) -> Result<Box<dyn nodrift3r::train::distributed::Collective>> {
    if a.world_size <= 1 {
        anyhow::ensure!(a.world_size == 1, "--world-size must be at least 1");
        anyhow::ensure!(a.rank == 0, "--rank {} needs --world-size above it", a.rank);
        anyhow::ensure!(a.rendezvous.is_none(), "--rendezvous is for data-parallel runs (--world-size > 1)");
        return Ok(Box::new(nodrift3r::train::distributed::SingleProcess));
    }
    anyhow::ensure!(a.rank < a.world_size, "--rank {} is not in a world of {} (0..{})", a.rank, a.world_size, a.world_size);
    let Some(rendezvous) = &a.rendezvous else {
        anyhow::bail!("--world-size {} needs --rendezvous FILE (a path every rank sees)", a.world_size)
    };
    #[cfg(feature = "cuda")]
    {
        anyhow::ensure!(device.is_cuda(), "data-parallel training runs on CUDA devices: pass --device cuda:N");
        let world = nodrift3r::train::distributed::NcclWorld::new(a.rank, a.world_size, rendezvous, device)?;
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

fn finetune(a: FinetuneArgs) -> Result<()> {
    use nodrift3r::train::finetune::{prepare_distributed, run_distributed, FinetuneConfig};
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
    let schedule = nodrift3r::train::viewpoints::ViewpointSchedule {
        curriculum: !a.no_curriculum,
        replay: !a.no_replay,
        g_max: a.g_max,
        ..Default::default()
    };
    anyhow::ensure!(a.g_max >= 1, "--g-max must be at least 1");
    anyhow::ensure!(a.res >= 14, "--res must be at least 14");
    let weights = nodrift3r::train::losses::LossWeights { mse: a.mse_weight, lpips: a.lpips_weight, cam: a.cam_weight, ray: a.ray_weight };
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

#[derive(Args)]
struct RgcInitArgs {
    /// DA3 any-view model: a folder with config.json + model.safetensors, or an HF repo id.
    #[arg(long)]
    model: String,
    /// Output model folder (config.json + model.safetensors).
    #[arg(short, long)]
    output: PathBuf,
    /// SH degree of a new Gaussian head (DA3-GIANT keeps its own).
    #[arg(long, default_value_t = 0)]
    sh_degree: usize,
    /// Seeds the initialisation of the new layers.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn rgc_init(args: RgcInitArgs) -> Result<()> {
    let init = nodrift3r::model::rgc_init::init_checkpoint(&args.model, &args.output, args.sh_degree, args.seed)?;
    let head = if init.rgc.kept_head {
        "kept DA3-GIANT's Gaussian head and its adapter's parameterisation".to_string()
    } else {
        format!("{} Gaussian-head tensors copied from the depth head, {} initialised", init.copied.len(), init.initialised.len())
    };
    println!(
        "wrote the RGC model {} (SH degree {}, colour residual {}): {head}",
        args.output.display(),
        init.rgc.sh_degree,
        init.rgc.colour_residual
    );
    Ok(())
}

#[derive(Args)]
struct RenderArgs {
    /// 3DGS .ply (INRIA layout; SH degree 0-3 or DC only, or red/green/blue colours).
    scene: PathBuf,
    /// cameras.json as `reconstruct --export cameras` writes it.
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// Output directory: <name>.png per camera.
    #[arg(short, long)]
    output: PathBuf,
    /// Also write <name>_depth.png (16-bit; scale in depth_scale.json).
    #[arg(long)]
    depth: bool,
    /// Background colour R,G,B in [0, 1].
    #[arg(long, default_value = "0,0,0")]
    background: String,
    /// Render N frames circling the scene (starting at the first camera) and an animated orbit.gif.
    #[arg(long)]
    orbit: Option<usize>,
    /// auto (GPU adapter, else CPU reference) | gpu | cpu
    #[arg(long, default_value = "auto")]
    renderer: String,
}

fn render(args: RenderArgs) -> Result<()> {
    use nodrift3r::render::{camera_of, parse_background, run, Rasterizer, RenderJob};
    let background = parse_background(&args.background)?;
    let backend = args.renderer.parse()?;
    if args.cameras.is_none() && args.orbit.is_none() {
        anyhow::bail!("nothing to render: give --cameras CAMERAS.json and/or --orbit N");
    }
    anyhow::ensure!(args.orbit != Some(0), "--orbit needs at least one frame");
    if args.output.exists() && !args.output.is_dir() {
        anyhow::bail!("output {} exists and is not a directory", args.output.display());
    }
    let scene = splat_wgpu::ply::read_ply(&args.scene)?;
    let cameras = match &args.cameras {
        Some(p) => export::cameras::read_cameras(p)?.cameras.iter().map(|c| (c.name.clone(), camera_of(c))).collect(),
        None => Vec::new(),
    };
    let rasterizer = Rasterizer::new(backend)?;
    let options = splat_wgpu::RenderOptions { background, ..Default::default() };
    let job = RenderJob { scene: &scene, cameras, orbit: args.orbit, depth: args.depth, options };
    let t = std::time::Instant::now();
    let done = run(&job, &rasterizer, &args.output)?;
    eprintln!(
        "rendered {} Gaussians into {} file(s) in {:.2}s with {}",
        scene.len(),
        done.files.len(),
        t.elapsed().as_secs_f64(),
        rasterizer.describe()
    );
    for f in done.files {
        println!("{}", f.display());
    }
    Ok(())
}

#[derive(Args)]
struct BenchArgs {
    /// Preset to build with random weights.
    #[arg(long, default_value = "da3-large")]
    preset: String,
    /// Comma list of view counts.
    #[arg(long, default_value = "6,12,24")]
    views: String,
    /// Square input side in pixels (rounded down to a multiple of 14).
    #[arg(long, default_value_t = 224)]
    res: usize,
    /// Runs per configuration; the best is reported.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    #[arg(long)]
    threads: Option<usize>,
    /// Precision of the network's matrix products: f32, or bf16 (bf16 operands, f32 accumulation; needs an MKL
    /// build and a CPU with AMX-BF16 or AVX512-BF16).
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// `cpu`, or `cuda[:N]` when built with `--features cuda` (inference, and with --train the training step).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// With a CUDA device: let f32 matmuls use TF32 tensor cores (candle's default, as torch's, is full f32).
    #[arg(long)]
    tf32: bool,
    /// Time one RGC training step (forward, render, losses, backward) instead of inference.
    #[arg(long)]
    train: bool,
    /// With --train: render on the wgpu adapter (with a CUDA --device: the same GPU, matched by PCI bus id) instead
    /// of the CPU reference.
    #[arg(long)]
    gpu: bool,
    /// Instead of timing: write the preset with random weights as a model folder (for timing `finetune`).
    #[arg(long)]
    write_model: Option<PathBuf>,
    /// Time the pieces of one backbone block (linears, GELU, LayerNorm, both attentions) instead of the network;
    /// `scripts/bench_ops_reference.py` times the same shapes in torch.
    #[arg(long)]
    ops: bool,
}

/// A `--views` comma list of counts.
fn parse_view_counts(list: &str) -> Result<Vec<usize>> {
    list.split(',').map(|v| v.trim().parse::<usize>().with_context(|| format!("--views: `{v}` is not a number"))).collect()
}

fn bench(args: BenchArgs) -> Result<()> {
    set_threads(args.threads)?;
    let views = parse_view_counts(&args.views)?;
    anyhow::ensure!(views.iter().all(|&v| v > 0), "--views must be positive");
    let device: ComputeDevice = args.device.parse()?;
    set_precision(&args.dtype, device)?;
    anyhow::ensure!(!args.tf32 || device != ComputeDevice::Cpu, "--tf32 is for a CUDA device");
    if let Some(dir) = &args.write_model {
        let n = nodrift3r::bench::write_random_model(&args.preset, dir, 0)?;
        eprintln!("wrote {} with {n} random parameters", args.preset);
        println!("{}", dir.display());
        return Ok(());
    }
    if args.ops {
        anyhow::ensure!(device == ComputeDevice::Cpu && !args.train, "--ops times the CPU inference kernels");
        for &v in &views {
            for (name, t) in nodrift3r::bench::run_ops(&args.preset, v, args.res, args.repeats)? {
                println!("{} ops, {v} views: {name:24} {:9.2} ms", args.preset, t.as_secs_f64() * 1e3);
            }
        }
        return Ok(());
    }
    if args.train {
        candle_core::cuda::set_gemm_reduced_precision_f32(args.tf32);
        let device = device.candle()?;
        for row in nodrift3r::bench::run_train_step(&args.preset, &views, args.res, args.gpu, &device)? {
            println!("{}", nodrift3r::bench::format_train_row(&args.preset, &row));
        }
        return Ok(());
    }
    candle_core::cuda::set_gemm_reduced_precision_f32(args.tf32);
    let device = device.candle()?;
    for row in nodrift3r::bench::run(&args.preset, &views, args.res, args.repeats, &device)? {
        println!("{}", nodrift3r::bench::format_row(&args.preset, &row));
    }
    Ok(())
}

#[derive(Args)]
struct ReconstructArgs {
    /// Image files, directories of images (read in file-name order), video files (mp4, mov, webm, avi, mkv:
    /// sampled frames, decoded by the `ffmpeg` program), or one posed scene: a COLMAP folder or a nerfstudio
    /// transforms.json (its images; its cameras with --use-known-cameras).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Model folder (config.json + model.safetensors) or an HF repo id.
    #[arg(long, default_value = DEFAULT_MODEL)]
    model: String,
    /// Output directory.
    #[arg(short, long)]
    output: PathBuf,
    /// Size bound of the processed images in pixels.
    #[arg(long, default_value_t = 504)]
    process_res: usize,
    /// upper_bound_resize | upper_bound_crop | lower_bound_resize | lower_bound_crop
    #[arg(long, default_value = "upper_bound_resize")]
    process_res_method: String,
    /// first | middle | saddle_balanced | saddle_sim_range
    #[arg(long, default_value = "saddle_balanced")]
    ref_view_strategy: String,
    /// Solve the cameras from the predicted ray maps instead of the camera decoder.
    #[arg(long)]
    use_ray_pose: bool,
    /// Comma list of what to write (npz: results.npz, cameras: cameras.json, points: points.ply, gs_ply:
    /// gaussians.ply, glb: scene.glb, spz: gaussians.spz, splat: gaussians.splat, colmap: OUT/colmap with images +
    /// sparse/0 binary model, transforms: OUT/transforms with images + nerfstudio transforms.json + sparse_pc.ply).
    #[arg(long, default_value = "npz,cameras,points")]
    export: String,
    /// With `--export colmap`, also write the model as text (cameras.txt, images.txt, points3D.txt).
    #[arg(long)]
    colmap_text: bool,
    /// Known cameras (a cameras.json for the input images) that condition the model.
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// Condition the model on the cameras of the scene input (a COLMAP folder or transforms.json), as --cameras.
    #[arg(long, conflicts_with = "cameras")]
    use_known_cameras: bool,
    /// Video input: frames per second of video time to take.
    #[arg(long, conflicts_with = "max_frames")]
    fps: Option<f64>,
    /// Video input: take at most N frames, evenly spaced over the whole video (default: 32; all frames of a
    /// shorter video).
    #[arg(long)]
    max_frames: Option<usize>,
    /// CPU threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Precision of the network's matrix products: f32, or bf16 (bf16 operands, f32 accumulation; needs an MKL
    /// build and a CPU with AMX-BF16 or AVX512-BF16).
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// cpu, or cuda[:N] when built with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seed of the RANSAC ray-pose solver and point subsampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        anyhow::ensure!(n > 0, "--threads must be at least 1");
        // candle's CPU kernels and gemm size their pools from RAYON_NUM_THREADS.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("cannot size the thread pool")?;
    }
    nodrift3r::model::blas::init_threads(rayon::current_num_threads());
    Ok(())
}

fn set_precision(dtype: &str, device: ComputeDevice) -> Result<()> {
    let p: nodrift3r::model::blas::Precision = dtype.parse().context("--dtype")?;
    // bf16 is the CPU's bf16 product path; CUDA runs the network in f32 (TF32 products with `bench --tf32`)
    anyhow::ensure!(
        p != nodrift3r::model::blas::Precision::Bf16 || device == ComputeDevice::Cpu,
        "--dtype bf16 is the CPU's bf16 path (an MKL build on a CPU with AMX-BF16 or AVX512-BF16); on {device:?} the \
         network runs in f32: leave --dtype at f32"
    );
    if p == nodrift3r::model::blas::Precision::Bf16 {
        eprintln!("matrix products in bf16 (f32 accumulation); everything else in f32");
    }
    nodrift3r::model::blas::set_precision(p)
}

fn reconstruct(args: ReconstructArgs) -> Result<()> {
    set_threads(args.threads)?;
    let device: ComputeDevice = args.device.parse()?;
    set_precision(&args.dtype, device)?;
    let formats = export::parse_formats(&args.export)?;
    anyhow::ensure!(!args.colmap_text || formats.contains(&ExportFormat::Colmap), "--colmap-text needs `colmap` in --export");
    let options = ReconstructOptions {
        process_res: args.process_res,
        method: args.process_res_method.parse()?,
        strategy: args.ref_view_strategy.parse()?,
        use_ray_pose: args.use_ray_pose,
        infer_gs: formats.iter().any(|f| f.needs_gaussians()),
        seed: args.seed,
    };
    anyhow::ensure!(args.process_res >= 14, "--process-res must be at least 14");
    if args.output.exists() && !args.output.is_dir() {
        anyhow::bail!("output {} exists and is not a directory", args.output.display());
    }
    let sampling = match (args.fps, args.max_frames) {
        (Some(f), _) => Sampling::Fps(f),
        (None, Some(n)) => Sampling::MaxFrames(n),
        (None, None) => Sampling::default(),
    };
    let input_options = InputOptions { sampling, use_known_cameras: args.use_known_cameras };
    let conditioning = match &args.cameras {
        Some(p) => Some(export::cameras::read_cameras(p)?),
        None => None,
    };
    let views = nodrift3r::inputs::collect(&args.inputs, &input_options)?;
    let engine = Engine::load(&args.model, device)?;
    eprintln!("loaded model {} in {:.2}s", engine.origin, engine.load_time.as_secs_f64());
    // an RGC model's Gaussians are its product: results.npz carries them whenever it is written
    let options = ReconstructOptions {
        infer_gs: options.infer_gs || (formats.contains(&ExportFormat::Npz) && engine.model.main_net().config().rgc.is_some()),
        ..options
    };
    let known = conditioning.as_ref().or(views.cameras.as_ref());
    let run = engine.reconstruct_views(&views.paths, &views.names, known, &options)?;
    std::fs::create_dir_all(&args.output).with_context(|| format!("cannot create {}", args.output.display()))?;
    let export_opts = export::ExportOptions { seed: args.seed, colmap_text: args.colmap_text };
    let written = run.export(&args.output, &formats, &export_opts)?;
    eprintln!("{}", run.summary());
    for w in written {
        println!("{}", w.display());
    }
    Ok(())
}

#[derive(Args)]
struct EvalArgs {
    /// Model folder or HF repo id; repeat for a comparison (one line per model in drift.png).
    #[arg(long, required = true)]
    model: Vec<String>,
    /// Scene folders, folders of scenes or list files (the formats `finetune` reads).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Comma list of context-view counts.
    #[arg(long, default_value = "6,12,24")]
    views: String,
    /// Held-out target views per scene and view count.
    #[arg(long, default_value_t = 4)]
    targets: usize,
    #[arg(long, default_value_t = 224)]
    res: usize,
    #[arg(long, default_value = "upper_bound_resize")]
    resize: String,
    /// aligned (true target poses through the context cameras' Sim(3)) | refine (then optimised photometrically)
    #[arg(long, default_value = "aligned")]
    target_cameras: String,
    /// Iterations of the target-pose refinement.
    #[arg(long, default_value_t = 100)]
    refine_steps: usize,
    /// Skip LPIPS (PSNR and SSIM only).
    #[arg(long)]
    no_lpips: bool,
    /// Rasterizer: auto | gpu | cpu
    #[arg(long, default_value = "auto")]
    renderer: String,
    /// wgpu adapter of the rasterizer (as finetune's --render-adapter).
    #[arg(long)]
    render_adapter: Option<String>,
    #[arg(short, long)]
    output: PathBuf,
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn eval(a: EvalArgs) -> Result<()> {
    use nodrift3r::eval::benchmark::{run, EvalConfig};
    set_threads(a.threads)?;
    let views = parse_view_counts(&a.views)?;
    anyhow::ensure!(views.iter().all(|&v| v >= 2), "--views: every count must be at least 2");
    anyhow::ensure!(a.res >= 14, "--res must be at least 14");
    if a.output.exists() && !a.output.is_dir() {
        anyhow::bail!("output {} exists and is not a directory", a.output.display());
    }
    let device: ComputeDevice = a.device.parse()?;
    let cfg = EvalConfig {
        models: a.model,
        views: views.clone(),
        targets: a.targets,
        res: a.res,
        resize: a.resize.parse()?,
        route: a.target_cameras.parse()?,
        refine: nodrift3r::eval::refine::RefineOptions { iterations: a.refine_steps, ..Default::default() },
        lpips: !a.no_lpips,
        backend: nodrift3r::train::finetune::make_renderer(a.renderer.parse()?, &device.candle()?, a.render_adapter.as_deref())?,
        out: a.output,
        seed: a.seed,
    };
    let scenes = nodrift3r::data::dataset::load_dataset(&a.data)?;
    nodrift3r::data::dataset::validate(&scenes, *views.iter().min().unwrap())?;
    let results = run(&cfg, &scenes, device)?;
    print!("{}", nodrift3r::eval::benchmark::table(&cfg, &results));
    eprintln!("wrote {}", cfg.out.join("metrics.json").display());
    Ok(())
}

#[derive(Args)]
struct MetricsArgs {
    /// Folder of predicted (rendered) images; paired with --gt by file name without the extension.
    #[arg(long)]
    pred: Option<PathBuf>,
    /// Folder of ground-truth images.
    #[arg(long)]
    gt: Option<PathBuf>,
    /// Predicted cameras.json; paired with --gt-cameras by camera name (the true file's order is the view order).
    #[arg(long)]
    pred_cameras: Option<PathBuf>,
    /// True cameras.json.
    #[arg(long)]
    gt_cameras: Option<PathBuf>,
    /// Write the metrics as JSON to this file.
    #[arg(short = 'o', long)]
    output: Option<PathBuf>,
    /// Skip LPIPS (needs no weights; the lpips values are null).
    #[arg(long)]
    no_lpips: bool,
}

fn metrics(a: MetricsArgs) -> Result<()> {
    let opts = nodrift3r::eval::metrics_cmd::MetricsOptions {
        pred: a.pred,
        gt: a.gt,
        pred_cameras: a.pred_cameras,
        gt_cameras: a.gt_cameras,
        output: a.output,
        no_lpips: a.no_lpips,
    };
    let report = nodrift3r::eval::metrics_cmd::run(&opts)?;
    print!("{}", report.table());
    if let Some(out) = &opts.output {
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Reconstruct(a) => reconstruct(a),
        Command::Render(a) => render(a),
        Command::Bench(a) => bench(a),
        Command::RgcInit(a) => rgc_init(a),
        Command::Finetune(a) => finetune(a),
        Command::Synthesize(a) => synthesize(a),
        Command::Metrics(a) => metrics(a),
        Command::Eval(a) => eval(a),
        Command::View(a) => view(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
