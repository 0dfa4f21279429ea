//! `nodrift3r bench`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

use crate::cli::{parse_view_counts, set_precision, set_threads};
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

/// Runs `nodrift3r bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    set_threads(args.threads)?;
    let views = parse_view_counts(&args.views)?;
    anyhow::ensure!(views.iter().all(|&v| v > 0), "--views must be positive");
    let device: ComputeDevice = args.device.parse()?;
    set_precision(&args.dtype, device)?;
    anyhow::ensure!(!args.tf32 || device != ComputeDevice::Cpu, "--tf32 is for a CUDA device");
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
