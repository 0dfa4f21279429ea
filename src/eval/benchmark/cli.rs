//! `nodrift3r eval`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

use super::EvalConfig;
use crate::cli::{parse_view_counts, set_threads};
use crate::device::ComputeDevice;

#[derive(Args)]
pub struct EvalArgs {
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
    /// Reconstruct the context views in chunks of N frames, stitched and loop-closed as `reconstruct --chunk`
    /// does, to measure drift on streamed reconstructions (view counts up to N stay one pass).
    #[arg(long)]
    chunk: Option<usize>,
    /// With --chunk: frames neighbouring chunks share (default: half the chunk).
    #[arg(long, requires = "chunk")]
    overlap: Option<usize>,
}

/// Runs `nodrift3r eval`.
pub fn run(a: EvalArgs) -> Result<()> {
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
        refine: crate::eval::refine::RefineOptions { iterations: a.refine_steps, ..Default::default() },
        lpips: !a.no_lpips,
        backend: crate::train::finetune::make_renderer(a.renderer.parse()?, &device.candle()?, a.render_adapter.as_deref())?,
        out: a.output,
        seed: a.seed,
        stream: match a.chunk {
            Some(chunk) => {
                let shape = crate::stream::plan::ChunkShape { chunk, overlap: a.overlap.unwrap_or(chunk / 2) };
                shape.validate()?;
                Some(shape)
            }
            None => None,
        },
    };
    let scenes = crate::data::dataset::load_dataset(&a.data)?;
    crate::data::dataset::validate(&scenes, *views.iter().min().unwrap())?;
    let results = super::run(&cfg, &scenes, device)?;
    print!("{}", super::table(&cfg, &results));
    eprintln!("wrote {}", cfg.out.join("metrics.json").display());
    Ok(())
}
