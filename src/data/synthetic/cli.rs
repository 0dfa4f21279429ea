//! `nodrift3r synthesize`: its arguments and the function that runs them.

use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

use super::{generate_as, SyntheticSpec};

#[derive(Args)]
pub struct SynthesizeArgs {
    /// Output scene folder.
    #[arg(short, long)]
    output: PathBuf,
    #[arg(long, default_value_t = 128)]
    frames: usize,
    /// WIDTHxHEIGHT
    #[arg(long, default_value = "224x224")]
    size: String,
    /// forward | orbit | drift | loop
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

/// Runs `nodrift3r synthesize`.
pub fn run(a: SynthesizeArgs) -> Result<()> {
    let (w, h) = a
        .size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .with_context(|| format!("--size `{}`: expected WIDTHxHEIGHT", a.size))?;
    anyhow::ensure!(a.density >= 4, "--density must be at least 4");
    let spec = SyntheticSpec {
        frames: a.frames,
        width: w,
        height: h,
        path: a.path.parse()?,
        fov_deg: a.fov,
        texture: a.texture,
        resolution: a.density,
        seed: a.seed,
    };
    let cams = generate_as(&spec, &a.output, a.layout.parse()?)?;
    eprintln!("wrote {} frames of {w}x{h} and cameras.json", cams.cameras.len());
    println!("{}", a.output.display());
    Ok(())
}
