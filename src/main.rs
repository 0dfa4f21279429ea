//! `nodrift3r`: the command-line front end. This file parses the command line and dispatches; each command's
//! arguments (its clap `Args` struct) and the function that runs them live beside the command's code, in a `cli`
//! module: `pipeline::cli` (reconstruct), `render::cli`, `bench::cli`, `model::rgc_init::cli` (rgc-init),
//! `data::synthetic::cli` (synthesize), `train::finetune::cli` (finetune), `eval::metrics_cmd::cli` (metrics),
//! `eval::benchmark::cli` (eval), `view::cli`; what they share (threads, --dtype, --views lists) is `nodrift3r::cli`.

use clap::{Parser, Subcommand};

use nodrift3r::bench::cli::BenchArgs;
use nodrift3r::data::synthetic::cli::SynthesizeArgs;
use nodrift3r::eval::benchmark::cli::EvalArgs;
use nodrift3r::eval::metrics_cmd::cli::MetricsArgs;
use nodrift3r::model::rgc_init::cli::RgcInitArgs;
use nodrift3r::pipeline::cli::ReconstructArgs;
use nodrift3r::render::cli::RenderArgs;
use nodrift3r::train::finetune::cli::FinetuneArgs;
use nodrift3r::view::cli::ViewArgs;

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

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Reconstruct(a) => nodrift3r::pipeline::cli::run(a),
        Command::Render(a) => nodrift3r::render::cli::run(a),
        Command::Bench(a) => nodrift3r::bench::cli::run(a),
        Command::RgcInit(a) => nodrift3r::model::rgc_init::cli::run(a),
        Command::Finetune(a) => nodrift3r::train::finetune::cli::run(a),
        Command::Synthesize(a) => nodrift3r::data::synthetic::cli::run(a),
        Command::Metrics(a) => nodrift3r::eval::metrics_cmd::cli::run(a),
        Command::Eval(a) => nodrift3r::eval::benchmark::cli::run(a),
        Command::View(a) => nodrift3r::view::cli::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
