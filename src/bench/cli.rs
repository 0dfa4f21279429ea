//! `nodrift3r bench`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

use crate::cli::{parse_view_counts, ComputeArgs};
use crate::device::ComputeDevice;

#[derive(Args)]
pub struct BenchArgs {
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
    #[command(flatten)]
    compute: ComputeArgs,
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
    /// Instead of timing: stitching measured against exact truth. A scene `nodrift3r synthesize` wrote is replayed
    /// in chunks behind the network's interface (each chunk in a random similarity frame, with the faults below),
    /// stitched with and without loop closure and as one pass; prints ATE, RPE and AUC@30 of each and writes a
    /// top-down trajectory plot.
    #[arg(long, value_name = "SCENE")]
    stream: Option<PathBuf>,
    /// --stream: camera rotation noise (standard deviation, degrees).
    #[arg(long, default_value_t = 0.0)]
    noise_deg: f64,
    /// --stream: camera centre noise (standard deviation per axis, scene units).
    #[arg(long, default_value_t = 0.0)]
    noise_trans: f64,
    /// --stream: a bend inside every chunk that grows by this many degrees per frame (drift once chained).
    #[arg(long, default_value_t = 0.0)]
    drift_deg: f64,
    /// --stream: frames per chunk.
    #[arg(long, default_value_t = 120)]
    chunk: usize,
    /// --stream: frames neighbouring chunks share.
    #[arg(long, default_value_t = 60)]
    overlap: usize,
    /// --stream: skip the loop-closed run.
    #[arg(long)]
    no_loop_closure: bool,
    /// --stream: seeds the chunks' random frames and the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// --stream: write the figures as JSON here (and the plot beside it as FILE.png).
    #[arg(short, long)]
    output: Option<PathBuf>,
}

/// Runs `nodrift3r bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    let views = parse_view_counts(&args.views)?;
    anyhow::ensure!(views.iter().all(|&v| v > 0), "--views must be positive");
    let device = args.compute.apply()?;
    anyhow::ensure!(!args.tf32 || device != ComputeDevice::Cpu, "--tf32 is for a CUDA device");
    if let Some(scene) = &args.stream {
        return bench_stream_cli(&args, scene);
    }
    if let Some(dir) = &args.write_model {
        let n = super::write_random_model(&args.preset, dir, 0)?;
        eprintln!("wrote {} with {n} random parameters", args.preset);
        println!("{}", dir.display());
        return Ok(());
    }
    if args.ops {
        anyhow::ensure!(device == ComputeDevice::Cpu && !args.train, "--ops times the CPU inference kernels");
        for &v in &views {
            for (name, t) in super::run_ops(&args.preset, v, args.res, args.repeats)? {
                println!("{} ops, {v} views: {name:24} {:9.2} ms", args.preset, t.as_secs_f64() * 1e3);
            }
        }
        return Ok(());
    }
    if args.train {
        candle_core::cuda::set_gemm_reduced_precision_f32(args.tf32);
        let device = device.candle()?;
        for row in super::run_train_step(&args.preset, &views, args.res, args.gpu, &device)? {
            println!("{}", super::format_train_row(&args.preset, &row));
        }
        return Ok(());
    }
    candle_core::cuda::set_gemm_reduced_precision_f32(args.tf32);
    let device = device.candle()?;
    for row in super::run(&args.preset, &views, args.res, args.repeats, &device)? {
        println!("{}", super::format_row(&args.preset, &row));
    }
    Ok(())
}

/// `bench --stream SCENE`.
fn bench_stream_cli(args: &BenchArgs, scene: &std::path::Path) -> Result<()> {
    use crate::stream::bench::{bench_stream, StreamBenchOptions};
    use crate::stream::source::{ReplayChunks, ReplayFaults};
    anyhow::ensure!(
        scene.join("depth.safetensors").is_file(),
        "{} is not a scene `nodrift3r synthesize` wrote (no depth.safetensors): the replay needs the synthetic room's exact depth",
        scene.display()
    );
    let frames = crate::data::dataset::load_dataset(&[scene.to_path_buf()])?.remove(0).frames;
    let faults = ReplayFaults { noise_deg: args.noise_deg, noise_trans: args.noise_trans, drift_deg: args.drift_deg };
    let plot = match &args.output {
        Some(o) => o.with_extension("png"),
        None => PathBuf::from("trajectory.png"),
    };
    let opts = StreamBenchOptions {
        faults,
        shape: crate::stream::plan::ChunkShape { chunk: args.chunk, overlap: args.overlap },
        seed: args.seed,
        single_pass_max: 100_000,
        loop_closure: !args.no_loop_closure,
        plot: plot.clone(),
    };
    opts.shape.validate()?;
    let descriptors = match opts.loop_closure {
        true => Some(crate::stream::descriptors::Dinov2Descriptors {
            model: crate::model::dinov2::Dinov2::from_hf(&crate::model::dinov2::resolve_dinov2(None)?, &candle_core::Device::Cpu)?,
            kind: crate::stream::retrieval::Descriptor::default(),
        }),
        false => None,
    };
    let replay = ReplayChunks { frames, faults, seed: args.seed };
    let work = tempdir_for(scene)?;
    let result = bench_stream(&replay, &work, &opts, descriptors.as_ref().map(|d| d as &dyn crate::stream::descriptors::FrameDescriptors));
    let _ = std::fs::remove_dir_all(&work);
    let b = result?;
    print!("{}", b.table());
    eprintln!("wrote {}", plot.display());
    if let Some(o) = &args.output {
        let bytes = serde_json::to_vec_pretty(&b.to_json())?;
        crate::atomic_file::write_atomically(o, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
        println!("{}", o.display());
    }
    Ok(())
}

/// A fresh work folder for the replayed chunks (removed afterwards).
fn tempdir_for(scene: &std::path::Path) -> Result<PathBuf> {
    let name = scene.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let dir = std::env::temp_dir().join(format!("nodrift3r-bench-stream-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
