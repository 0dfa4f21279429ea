//! `nodrift3r render`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

use super::{camera_of, parse_background, Rasterizer, RenderJob};
use crate::export;

#[derive(Args)]
pub struct RenderArgs {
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

/// Runs `nodrift3r render`.
pub fn run(args: RenderArgs) -> Result<()> {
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
    let done = super::run(&job, &rasterizer, &args.output)?;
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
