//! `nodrift3r`: the command-line front end.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

use nodrift3r::export::{self, ExportFormat};
use nodrift3r::pipeline::{ComputeDevice, Engine, ReconstructOptions};
use nodrift3r::weights::DEFAULT_MODEL;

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
    println!(
        "wrote the RGC model {} (SH degree {}, colour residual {}): {} Gaussian-head tensors copied from the depth head, {} initialised",
        args.output.display(),
        init.rgc.sh_degree,
        init.rgc.colour_residual,
        init.copied.len(),
        init.initialised.len()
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
    /// Time one RGC training step (forward, render, losses, backward) instead of inference.
    #[arg(long)]
    train: bool,
    /// With --train: render on the wgpu adapter instead of the CPU reference.
    #[arg(long)]
    gpu: bool,
}

fn bench(args: BenchArgs) -> Result<()> {
    set_threads(args.threads)?;
    let views = args
        .views
        .split(',')
        .map(|v| v.trim().parse::<usize>().with_context(|| format!("--views: `{v}` is not a number")))
        .collect::<Result<Vec<_>>>()?;
    anyhow::ensure!(views.iter().all(|&v| v > 0), "--views must be positive");
    if args.train {
        for row in nodrift3r::bench::run_train_step(&args.preset, &views, args.res, args.gpu)? {
            println!("{}", nodrift3r::bench::format_train_row(&args.preset, &row));
        }
        return Ok(());
    }
    for row in nodrift3r::bench::run(&args.preset, &views, args.res, args.repeats)? {
        println!("{}", nodrift3r::bench::format_row(&args.preset, &row));
    }
    Ok(())
}

#[derive(Args)]
struct ReconstructArgs {
    /// Image files and/or directories of images (a directory is read in file-name order).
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
    /// Comma list of npz, cameras, points, gs_ply.
    #[arg(long, default_value = "npz,cameras,points")]
    export: String,
    /// Known cameras (a cameras.json for the input images) that condition the model.
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// CPU threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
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
    Ok(())
}

fn reconstruct(args: ReconstructArgs) -> Result<()> {
    set_threads(args.threads)?;
    let formats = export::parse_formats(&args.export)?;
    let options = ReconstructOptions {
        process_res: args.process_res,
        method: args.process_res_method.parse()?,
        strategy: args.ref_view_strategy.parse()?,
        use_ray_pose: args.use_ray_pose,
        infer_gs: formats.contains(&ExportFormat::Gaussians),
        seed: args.seed,
    };
    anyhow::ensure!(args.process_res >= 14, "--process-res must be at least 14");
    let device: ComputeDevice = args.device.parse()?;
    if args.output.exists() && !args.output.is_dir() {
        anyhow::bail!("output {} exists and is not a directory", args.output.display());
    }
    let paths = nodrift3r::inputs::collect_images(&args.inputs)?;
    let engine = Engine::load(&args.model, device)?;
    eprintln!("loaded model {} in {:.2}s", engine.origin, engine.load_time.as_secs_f64());
    let conditioning = match &args.cameras {
        Some(p) => Some(export::cameras::read_cameras(p)?),
        None => None,
    };
    let run = engine.reconstruct_files(&paths, conditioning.as_ref(), &options)?;
    std::fs::create_dir_all(&args.output).with_context(|| format!("cannot create {}", args.output.display()))?;
    let written = run.export(&args.output, &formats, args.seed)?;
    eprintln!("{}", run.summary());
    for w in written {
        println!("{}", w.display());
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
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
