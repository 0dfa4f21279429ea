//! `nodrift3r rgc-init`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

use super::init_checkpoint;

#[derive(Args)]
pub struct RgcInitArgs {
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

/// Runs `nodrift3r rgc-init`.
pub fn run(args: RgcInitArgs) -> Result<()> {
    let init = init_checkpoint(&args.model, &args.output, args.sh_degree, args.seed)?;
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
