//! `nodrift3r metrics`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct MetricsArgs {
    /// Folder of predicted (rendered) images; paired with --gt by file name without the extension.
    #[arg(long)]
    pred: Option<PathBuf>,
    /// Folder of ground-truth images.
    #[arg(long)]
    gt: Option<PathBuf>,
    /// Predicted cameras.json; paired with --gt-cameras by camera name (the true file's order is the view order).
    #[arg(long)]
    pred_cameras: Option<PathBuf>,
    /// True cameras.json.
    #[arg(long)]
    gt_cameras: Option<PathBuf>,
    /// Write the metrics as JSON to this file.
    #[arg(short = 'o', long)]
    output: Option<PathBuf>,
    /// Skip LPIPS (needs no weights; the lpips values are null).
    #[arg(long)]
    no_lpips: bool,
}

/// Runs `nodrift3r metrics`.
pub fn run(a: MetricsArgs) -> Result<()> {
    let opts = super::MetricsOptions {
        pred: a.pred,
        gt: a.gt,
        pred_cameras: a.pred_cameras,
        gt_cameras: a.gt_cameras,
        output: a.output,
        no_lpips: a.no_lpips,
    };
    let report = super::run(&opts)?;
    print!("{}", report.table());
    if let Some(out) = &opts.output {
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}
