//! Coloured point cloud `.ply` from depth, filtered by confidence like the reference's GLB exporter:
//! keep pixels with finite depth > 0 and conf >= clamp(1.05, p40(conf), p90(conf)), at most
//! `max_points` (a seeded uniform subsample). Points are in the world frame (OpenCV axes).

use crate::geometry::quantile::quantile;
use anyhow::{bail, Result};
use rand::{rngs::StdRng, seq::index::sample, SeedableRng};

use crate::geometry::extrinsics::depth_to_world_points;
use crate::prediction::Prediction;

#[derive(Debug, Clone)]
pub struct PointsOptions {
    pub conf_thresh: f64,
    pub conf_percentile: f64,
    pub ensure_percentile: f64,
    pub max_points: usize,
    pub seed: u64,
}

impl Default for PointsOptions {
    fn default() -> Self {
        Self { conf_thresh: 1.05, conf_percentile: 40.0, ensure_percentile: 90.0, max_points: 1_000_000, seed: 0 }
    }
}

/// numpy's default (linear) percentile, in f64; NaN for an empty or NaN-holding input.
pub fn percentile(values: &[f32], q: f64) -> f64 {
    let v: Vec<f64> = values.iter().map(|&x| x as f64).collect();
    quantile(&v, q / 100.0).unwrap_or(f64::NAN)
}

/// The reference's adaptive threshold over all views' confidences: clamp(conf_thresh, p_lower, p_upper).
pub fn conf_threshold(conf: &[f32], opts: &PointsOptions) -> f64 {
    let lower = percentile(conf, opts.conf_percentile);
    let upper = percentile(conf, opts.ensure_percentile);
    opts.conf_thresh.max(lower).min(upper)
}

pub struct ColoredPoints {
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
    /// where each point came from: (view, row * width + column), for exports that record observations
    pub pixel: Vec<(usize, usize)>,
}

pub fn colored_points(pred: &Prediction, opts: &PointsOptions) -> Result<ColoredPoints> {
    let (Some(ext), Some(ks)) = (&pred.extrinsics, &pred.intrinsics) else {
        bail!("this model predicts no cameras, so depth cannot be placed in a common frame; drop `points` from --export");
    };
    let (h, w) = (pred.height, pred.width);
    let depth = pred.depth.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
    let conf = pred.conf.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
    let thr = conf_threshold(&conf, opts);
    let mut out = ColoredPoints { xyz: Vec::new(), rgb: Vec::new(), pixel: Vec::new() };
    for (i, image) in pred.images.iter().enumerate() {
        let d = &depth[i * h * w..(i + 1) * h * w];
        let c = &conf[i * h * w..(i + 1) * h * w];
        let world = depth_to_world_points(d, &ext[i], &ks[i], h, w)?;
        for (p, ((&dv, &cv), xyz)) in d.iter().zip(c).zip(world).enumerate() {
            if dv.is_finite() && dv > 0.0 && cv as f64 >= thr && xyz.iter().all(|v| v.is_finite()) {
                out.xyz.push(xyz);
                out.rgb.push(image.as_raw()[3 * p..3 * p + 3].try_into().unwrap());
                out.pixel.push((i, p));
            }
        }
    }
    if let Some(keep) = subsample(out.xyz.len(), opts.max_points, opts.seed) {
        out.xyz = keep.iter().map(|&k| out.xyz[k]).collect();
        out.rgb = keep.iter().map(|&k| out.rgb[k]).collect();
        out.pixel = keep.iter().map(|&k| out.pixel[k]).collect();
    }
    Ok(out)
}

/// A seeded uniform subsample of `n` items down to `max`, as increasing indices; `None` when all `n` fit.
pub fn subsample(n: usize, max: usize, seed: u64) -> Option<Vec<usize>> {
    (n > max).then(|| {
        let mut keep = sample(&mut StdRng::seed_from_u64(seed), n, max).into_vec();
        keep.sort_unstable();
        keep
    })
}

/// Binary little-endian PLY with float x/y/z and uchar red/green/blue.
pub fn points_ply_bytes(points: &ColoredPoints) -> Vec<u8> {
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by nodrift3r\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.xyz.len()
    )
    .into_bytes();
    out.reserve(points.xyz.len() * 15);
    for (p, c) in points.xyz.iter().zip(&points.rgb) {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    out
}
