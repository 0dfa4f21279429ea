//! What the commands' `cli` modules share: the `--threads` pool, the `--dtype` precision and `--views` lists.
//!
//! Each command's clap arguments and the function that runs them live in a `cli` child of the module whose code the
//! command runs (`pipeline::cli` for `reconstruct`, `train::finetune::cli` for `finetune`, ...); `main.rs` only
//! parses and dispatches.

use anyhow::{Context, Result};

use crate::device::ComputeDevice;
use crate::model::blas::{self, Precision};

/// The compute options `reconstruct` and `bench` share (flattened into their arguments).
#[derive(clap::Args, Debug, Clone)]
pub struct ComputeArgs {
    /// CPU threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Precision of the network's matrix products: f32; bf16 (bf16 operands, f32 accumulation; needs an MKL build
    /// and a CPU with AMX-BF16 or AVX512-BF16); or int8 (the linears as int8 products: weights per output channel, activations per token; CPU only).
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// cpu, or cuda[:N] when built with `--features cuda`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

impl ComputeArgs {
    /// Sizes the thread pool and sets the precision; the device the command runs on.
    pub fn apply(&self) -> Result<ComputeDevice> {
        set_threads(self.threads)?;
        let device: ComputeDevice = self.device.parse()?;
        set_precision(&self.dtype, device)?;
        Ok(device)
    }
}

pub fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        anyhow::ensure!(n > 0, "--threads must be at least 1");
        // candle's CPU kernels and gemm size their pools from RAYON_NUM_THREADS.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("cannot size the thread pool")?;
    }
    blas::init_threads(rayon::current_num_threads());
    Ok(())
}

pub fn set_precision(dtype: &str, device: ComputeDevice) -> Result<()> {
    let p: Precision = dtype.parse().context("--dtype")?;
    // bf16 is the CPU's bf16 product path; CUDA runs the network in f32 (TF32 products with `bench --tf32`)
    anyhow::ensure!(
        p != Precision::Bf16 || device == ComputeDevice::Cpu,
        "--dtype bf16 is the CPU's bf16 path (an MKL build on a CPU with AMX-BF16 or AVX512-BF16); on {device:?} the \
         network runs in f32: leave --dtype at f32"
    );
    anyhow::ensure!(
        p != Precision::Int8 || device == ComputeDevice::Cpu,
        "--dtype int8 is the CPU's int8 path; on {device:?} the network runs in f32: leave --dtype at f32"
    );
    if p == Precision::Bf16 {
        eprintln!("matrix products in bf16 (f32 accumulation); everything else in f32");
    }
    if p == Precision::Int8 {
        let kernel = crate::model::int8::Kernel::chosen().map_err(anyhow::Error::msg)?;
        eprintln!("linears as int8 products (weights per output channel, activations per token, {} integer sums); everything else in f32", kernel.name());
    }
    blas::set_precision(p)
}

/// A `--views` comma list of counts.
pub fn parse_view_counts(list: &str) -> Result<Vec<usize>> {
    list.split(',').map(|v| v.trim().parse::<usize>().with_context(|| format!("--views: `{v}` is not a number"))).collect()
}
