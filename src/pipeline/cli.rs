//! `nodrift3r reconstruct`: its arguments and the function that runs them.

use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

use super::{Engine, ReconstructOptions};
use crate::cli::ComputeArgs;
use crate::export::{self, ExportFormat};
use crate::inputs::{self, video::Sampling, InputOptions};
use crate::stream::{self, plan::ChunkShape, retrieval::Descriptor, StreamRequest};
use crate::weights::DEFAULT_MODEL;

#[derive(Args)]
pub struct ReconstructArgs {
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
    /// (default: npz,cameras,points; a streamed run: cameras,points)
    #[arg(long)]
    export: Option<String>,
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
    /// Video input: take at most N frames, evenly spaced over the whole video (default: 32, or every frame with
    /// --chunk; 0: every frame).
    #[arg(long)]
    max_frames: Option<usize>,
    /// Stream the sequence in chunks of N frames, each one forward pass, aligned on the frames neighbours share
    /// and loop-closed (default 120; a run with more frames than this streams by itself). The chunks' outputs go to
    /// OUT/stream/, and rerunning the same command resumes from the finished ones.
    #[arg(long)]
    chunk: Option<usize>,
    /// Frames that neighbouring chunks share (default 60).
    #[arg(long)]
    overlap: Option<usize>,
    /// Streaming: no loop closure (chained neighbour alignments only).
    #[arg(long)]
    no_loop_closure: bool,
    /// Streaming: the loop-retrieval descriptor from DINOv2-S, gem (GeM, p = 3, over the patch tokens; gem:P for
    /// another power) or cls (the CLS token).
    #[arg(long, default_value = "gem")]
    loop_descriptor: String,
    /// Streaming: at most this many points in points.ply (voxel-downsampled; the voxel grows to fit).
    #[arg(long, default_value_t = 2_000_000)]
    max_points: usize,
    #[command(flatten)]
    compute: ComputeArgs,
    /// Seed of the RANSAC ray-pose solver and point subsampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Runs `nodrift3r reconstruct`.
pub fn run(args: ReconstructArgs) -> Result<()> {
    let device = args.compute.apply()?;
    let shape = ChunkShape { chunk: args.chunk.unwrap_or(ChunkShape::default().chunk), overlap: args.overlap.unwrap_or(ChunkShape::default().overlap) };
    shape.validate()?;
    let descriptor: Descriptor = args.loop_descriptor.parse()?;
    let formats = export::parse_formats(args.export.as_deref().unwrap_or("npz,cameras,points"))?;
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
        (None, Some(0)) => Sampling::MaxFrames(usize::MAX),
        (None, Some(n)) => Sampling::MaxFrames(n),
        // asked to stream: the whole video
        (None, None) if args.chunk.is_some() => Sampling::MaxFrames(usize::MAX),
        (None, None) => Sampling::default(),
    };
    let input_options = InputOptions { sampling, use_known_cameras: args.use_known_cameras };
    let conditioning = match &args.cameras {
        Some(p) => Some(export::cameras::read_cameras(p)?),
        None => None,
    };
    let views = inputs::collect(&args.inputs, &input_options)?;
    let engine = Engine::load(&args.model, device)?;
    eprintln!("loaded model {} in {:.2}s", engine.origin, engine.load_time.as_secs_f64());
    // an RGC model's Gaussians are its product: results.npz carries them whenever it is written
    let options = ReconstructOptions {
        infer_gs: options.infer_gs || (formats.contains(&ExportFormat::Npz) && engine.model.main_net().config().rgc.is_some()),
        ..options
    };
    let export_opts = export::ExportOptions { seed: args.seed, colmap_text: args.colmap_text };
    if views.paths.len() > shape.chunk {
        anyhow::ensure!(
            conditioning.is_none() && !args.use_known_cameras,
            "known cameras condition single-pass runs only: {} frames stream in chunks of {}",
            views.paths.len(),
            shape.chunk
        );
        let formats = if args.export.is_none() { vec![ExportFormat::Cameras, ExportFormat::Points] } else { formats };
        let options = ReconstructOptions { infer_gs: formats.iter().any(|f| f.needs_gaussians()), ..options };
        let request = StreamRequest { shape, loop_closure: !args.no_loop_closure, descriptor, max_points: args.max_points, export: export_opts };
        let inputs = stream::describe_inputs(&args.inputs, &format!("{sampling:?}"));
        let (result, written) = stream::reconstruct_streamed(&engine, &views.paths, &views.names, &options, &request, &formats, inputs, &args.output)?;
        eprintln!("{}", stream::summary(&result));
        for w in written {
            println!("{}", w.display());
        }
        return Ok(());
    }
    let known = conditioning.as_ref().or(views.cameras.as_ref());
    let run = engine.reconstruct_views(&views.paths, &views.names, known, &options)?;
    std::fs::create_dir_all(&args.output).with_context(|| format!("cannot create {}", args.output.display()))?;
    let written = run.export(&args.output, &formats, &export_opts)?;
    eprintln!("{}", run.summary());
    for w in written {
        println!("{}", w.display());
    }
    Ok(())
}
