//! `nodrift3r bench`: times a real-sized DA3 network with random in-memory weights, per stage, with the
//! peak resident memory of each configuration. Compare with `scripts/bench_reference.py`, run on the
//! same machine with the same threads.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use std::time::{Duration, Instant};

use crate::config::preset;
use crate::model::net::{Da3Model, NetOptions};
use crate::weights::RandomWeights;

#[derive(Debug, Clone)]
pub struct BenchRow {
    pub views: usize,
    pub resolution: usize,
    /// best run: per-stage times
    pub stages: Vec<(&'static str, Duration)>,
    pub total: Duration,
    pub peak_rss_bytes: Option<u64>,
}

/// Resets the kernel's peak-RSS counter of this process (Linux), so each configuration reports its own peak.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// VmHWM of this process (Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(preset_name: &str, views: &[usize], resolution: usize, repeats: usize) -> Result<Vec<BenchRow>> {
    let device = Device::Cpu;
    let cfg = preset(preset_name)?;
    let t = Instant::now();
    let model = Da3Model::new(RandomWeights::new(0, 0.02).var_builder(&device), &cfg)
        .with_context(|| format!("building {preset_name} with random weights"))?;
    eprintln!("built {preset_name} with random weights in {:.1}s", t.elapsed().as_secs_f64());
    let side = resolution / 14 * 14;
    let mut rows = Vec::new();
    for &s in views {
        reset_peak_rss();
        let images = Tensor::randn(0f32, 1.0, (s, 3, side, side), &device)?;
        let mut best: Option<(Duration, Vec<(&'static str, Duration)>)> = None;
        for _ in 0..repeats.max(1) {
            let t = Instant::now();
            let out = model.forward(&images, None, &NetOptions::default(), None)?;
            let total = t.elapsed();
            if best.as_ref().map(|b| total < b.0).unwrap_or(true) {
                best = Some((total, out.timings));
            }
        }
        let (total, stages) = best.expect("at least one run");
        let row = BenchRow { views: s, resolution: side, stages, total, peak_rss_bytes: peak_rss_bytes() };
        eprintln!("{}", format_row(preset_name, &row));
        rows.push(row);
    }
    Ok(rows)
}

pub fn format_row(preset_name: &str, r: &BenchRow) -> String {
    let stages: Vec<String> = r.stages.iter().map(|(n, d)| format!("{n} {:.2}s", d.as_secs_f64())).collect();
    format!(
        "{preset_name} {} views x {}x{}: total {:.2}s ({}), peak RSS {}",
        r.views,
        r.resolution,
        r.resolution,
        r.total.as_secs_f64(),
        stages.join(", "),
        r.peak_rss_bytes.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)).unwrap_or_else(|| "n/a".into())
    )
}
