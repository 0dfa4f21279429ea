//! `nodrift3r metrics`: image metrics of a folder of predictions against a folder of ground truth, and/or pose
//! metrics of a predicted cameras.json against a true one.
//!
//! Images are matched by file name without the extension (`view_3.png` ↔ `view_3.jpg`, so `render` output can be
//! compared with the original photos); a name without a partner, two files with one name in a folder, or two
//! partners of different sizes are errors that name the files. Cameras are matched by `name`; the true file's
//! order is the order of the views (its first camera is the "first view").

/// The `metrics` command: its clap arguments and the function that runs them.
pub mod cli;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use nalgebra::Matrix4;
use serde_json::{json, Map, Value};

use super::image_metrics::{mean_metrics, ImageEvaluator, ImageMetrics, RgbImageF64};
use super::pose_metrics::{pose_metrics, PoseMetrics};
use crate::export::cameras::read_cameras;
use crate::preprocess::IMAGE_EXTENSIONS;

#[derive(Clone, Debug, Default)]
pub struct MetricsOptions {
    pub pred: Option<PathBuf>,
    pub gt: Option<PathBuf>,
    pub pred_cameras: Option<PathBuf>,
    pub gt_cameras: Option<PathBuf>,
    pub output: Option<PathBuf>,
    /// skip LPIPS (no weights needed; the `lpips_*` values are null)
    pub no_lpips: bool,
}

/// One matched image pair.
#[derive(Clone, Debug, PartialEq)]
pub struct ImagePair {
    pub name: String,
    pub pred: PathBuf,
    pub gt: PathBuf,
}

/// The command's results.
#[derive(Clone, Debug, Default)]
pub struct MetricsReport {
    pub images: Vec<(String, ImageMetrics)>,
    pub poses: Option<PoseMetrics>,
}

fn images_by_stem(dir: &Path, side: &str) -> Result<BTreeMap<String, PathBuf>> {
    let meta = std::fs::metadata(dir).with_context(|| format!("cannot read the {side} folder {}", dir.display()))?;
    ensure!(meta.is_dir(), "the {side} path {} is not a directory", dir.display());
    let mut out: BTreeMap<String, PathBuf> = BTreeMap::new();
    let entries = std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?;
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for p in paths {
        let is_image = p.is_file()
            && p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
        if !is_image {
            continue;
        }
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        if let Some(prev) = out.get(&stem) {
            bail!(
                "{side} folder {}: {} and {} have the same name `{stem}`; images are matched by name without the \
                 extension, keep one",
                dir.display(),
                prev.display(),
                p.display()
            );
        }
        out.insert(stem, p);
    }
    ensure!(!out.is_empty(), "the {side} folder {} holds no images ({})", dir.display(), IMAGE_EXTENSIONS.join(", "));
    Ok(out)
}

fn list_names(names: &[&String], dir: &BTreeMap<String, PathBuf>) -> String {
    const SHOWN: usize = 10;
    let mut s: Vec<String> = names.iter().take(SHOWN).map(|n| dir[*n].display().to_string()).collect();
    if names.len() > SHOWN {
        s.push(format!("... ({} more)", names.len() - SHOWN));
    }
    s.join(", ")
}

/// Pairs the images of two folders by file stem (sorted by name); errors list every unmatched file.
pub fn match_images(pred_dir: &Path, gt_dir: &Path) -> Result<Vec<ImagePair>> {
    let pred = images_by_stem(pred_dir, "prediction")?;
    let gt = images_by_stem(gt_dir, "ground-truth")?;
    let pred_only: Vec<&String> = pred.keys().filter(|k| !gt.contains_key(*k)).collect();
    let gt_only: Vec<&String> = gt.keys().filter(|k| !pred.contains_key(*k)).collect();
    if !pred_only.is_empty() || !gt_only.is_empty() {
        let mut msg = String::from("the image folders do not match (images are paired by name without the extension):");
        if !pred_only.is_empty() {
            let _ = write!(msg, "\n  no ground truth in {} for: {}", gt_dir.display(), list_names(&pred_only, &pred));
        }
        if !gt_only.is_empty() {
            let _ = write!(msg, "\n  no prediction in {} for: {}", pred_dir.display(), list_names(&gt_only, &gt));
        }
        bail!(msg);
    }
    Ok(pred.into_iter().map(|(name, p)| ImagePair { gt: gt[&name].clone(), name, pred: p }).collect())
}

/// Measures every pair; errors name the two files. A metric an image is too small for is `None`, with a warning on
/// stderr that names the image and the metric.
pub fn evaluate_pairs(pairs: &[ImagePair], evaluator: &ImageEvaluator) -> Result<Vec<(String, ImageMetrics)>> {
    pairs
        .iter()
        .map(|p| {
            let ctx = || format!("{} vs {}", p.pred.display(), p.gt.display());
            let pred = RgbImageF64::load(&p.pred)?;
            let gt = RgbImageF64::load(&p.gt)?;
            if (pred.width, pred.height) != (gt.width, gt.height) {
                bail!(
                    "image sizes differ: {} is {}x{} but {} is {}x{} (width x height)",
                    p.pred.display(),
                    pred.width,
                    pred.height,
                    p.gt.display(),
                    gt.width,
                    gt.height
                );
            }
            for (metric, side) in evaluator.too_small_for(gt.width, gt.height) {
                eprintln!(
                    "warning: {} is {}x{}, too small for {metric} (it needs at least {side}x{side} pixels): its {metric} is null",
                    p.pred.display(),
                    gt.width,
                    gt.height
                );
            }
            let m = evaluator.evaluate(&gt, &pred).with_context(ctx)?;
            Ok((p.name.clone(), m))
        })
        .collect()
}

/// Reads both camera files and returns (names, predicted w2c, true w2c) in the true file's order.
pub fn matched_cameras(pred_path: &Path, gt_path: &Path) -> Result<(Vec<String>, Vec<Matrix4<f64>>, Vec<Matrix4<f64>>)> {
    let pred = read_cameras(pred_path)?;
    let gt = read_cameras(gt_path)?;
    let by_name = |file: &crate::export::cameras::CameraFile, path: &Path| -> Result<BTreeMap<String, Matrix4<f64>>> {
        let mut m = BTreeMap::new();
        for c in &file.cameras {
            let w2c = Matrix4::from_fn(|r, k| c.w2c[r][k]);
            if m.insert(c.name.clone(), w2c).is_some() {
                bail!("{}: camera name `{}` appears twice", path.display(), c.name);
            }
        }
        Ok(m)
    };
    let p = by_name(&pred, pred_path)?;
    let g = by_name(&gt, gt_path)?;
    let pred_only: Vec<&String> = pred.cameras.iter().map(|c| &c.name).filter(|n| !g.contains_key(*n)).collect();
    let gt_only: Vec<&String> = gt.cameras.iter().map(|c| &c.name).filter(|n| !p.contains_key(*n)).collect();
    if !pred_only.is_empty() || !gt_only.is_empty() {
        let show = |v: &[&String]| v.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ");
        let mut msg = String::from("the camera files do not match (cameras are paired by `name`):");
        if !pred_only.is_empty() {
            let _ = write!(msg, "\n  not in {}: {}", gt_path.display(), show(&pred_only));
        }
        if !gt_only.is_empty() {
            let _ = write!(msg, "\n  not in {}: {}", pred_path.display(), show(&gt_only));
        }
        bail!(msg);
    }
    ensure!(gt.cameras.len() >= 2, "pose metrics need at least 2 cameras, {} has {}", gt_path.display(), gt.cameras.len());
    let names: Vec<String> = gt.cameras.iter().map(|c| c.name.clone()).collect();
    let pw = names.iter().map(|n| p[n]).collect();
    let gw = names.iter().map(|n| g[n]).collect();
    Ok((names, pw, gw))
}

fn num(v: f64) -> Value {
    // JSON has no inf / NaN: they are written as null
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

fn opt(v: Option<f64>) -> Value {
    v.map_or(Value::Null, num)
}

impl MetricsReport {
    /// `{"images": [{"name", "psnr", "ssim", "lpips_vgg", "lpips_alex"}], "mean": {..., "count", "counts"}}` and/or
    /// the pose keys of [`PoseMetrics::to_json`] at the top level. Non-finite values (the PSNR of identical images)
    /// and metrics an image is too small for are null; `mean.counts` says how many images each mean covers and
    /// `mean.count` how many images there are.
    pub fn to_json(&self) -> Value {
        let mut out = Map::new();
        if !self.images.is_empty() {
            let row = |psnr: f64, ssim: Option<f64>, vgg: Option<f64>, alex: Option<f64>| {
                let mut o = Map::new();
                o.insert("psnr".into(), num(psnr));
                o.insert("ssim".into(), opt(ssim));
                o.insert("lpips_vgg".into(), opt(vgg));
                o.insert("lpips_alex".into(), opt(alex));
                o
            };
            let images: Vec<Value> = self
                .images
                .iter()
                .map(|(name, m)| {
                    let mut o = Map::new();
                    o.insert("name".into(), json!(name));
                    o.extend(row(m.psnr, m.ssim, m.lpips_vgg, m.lpips_alex));
                    Value::Object(o)
                })
                .collect();
            out.insert("images".into(), Value::Array(images));
            let metrics: Vec<ImageMetrics> = self.images.iter().map(|(_, m)| m.clone()).collect();
            let m = mean_metrics(&metrics).expect("non-empty");
            let mut mean = row(m.psnr, m.ssim, m.lpips_vgg, m.lpips_alex);
            mean.insert("count".into(), json!(metrics.len()));
            mean.insert("counts".into(), json!(m.counts));
            out.insert("mean".into(), Value::Object(mean));
        }
        if let Some(p) = &self.poses {
            out.extend(p.to_json());
        }
        Value::Object(out)
    }

    /// Whether any image has the metric (so it was run).
    fn has(&self, metric: impl Fn(&ImageMetrics) -> Option<f64>) -> bool {
        self.images.iter().any(|(_, m)| metric(m).is_some())
    }

    /// The human-readable tables.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let f = |v: Option<f64>, prec: usize| v.map_or("-".to_string(), |v| format!("{v:.prec$}"));
        if !self.images.is_empty() {
            let w = self.images.iter().map(|(n, _)| n.len()).max().unwrap_or(4).max(4);
            let _ = writeln!(s, "{:<w$}  {:>8}  {:>7}  {:>9}  {:>10}", "image", "PSNR", "SSIM", "LPIPS-VGG", "LPIPS-Alex");
            let mut line = |name: &str, psnr: f64, ssim: Option<f64>, vgg: Option<f64>, alex: Option<f64>| {
                let _ = writeln!(s, "{:<w$}  {:>8}  {:>7}  {:>9}  {:>10}", name, f(Some(psnr), 3), f(ssim, 4), f(vgg, 4), f(alex, 4));
            };
            for (n, m) in &self.images {
                line(n, m.psnr, m.ssim, m.lpips_vgg, m.lpips_alex);
            }
            let metrics: Vec<ImageMetrics> = self.images.iter().map(|(_, m)| m.clone()).collect();
            let m = mean_metrics(&metrics).expect("non-empty");
            line(&format!("mean ({})", metrics.len()), m.psnr, m.ssim, m.lpips_vgg, m.lpips_alex);
            let c = m.counts;
            let partial: Vec<String> = [("SSIM", c.ssim, self.has(|m| m.ssim)), ("LPIPS-VGG", c.lpips_vgg, self.has(|m| m.lpips_vgg)), ("LPIPS-Alex", c.lpips_alex, self.has(|m| m.lpips_alex))]
                .iter()
                .filter(|(_, n, run)| *run && *n < metrics.len())
                .map(|(name, n, _)| format!("{name} over {n} of {}", metrics.len()))
                .collect();
            if !partial.is_empty() {
                let _ = writeln!(s, "  (means: {}; the other images are too small for it)", partial.join(", "));
            }
        }
        if let Some(p) = &self.poses {
            if !s.is_empty() {
                s.push('\n');
            }
            let _ = writeln!(s, "poses: {} cameras", p.cameras);
            let aucs = p.all_pairs_auc.iter().map(|(t, v)| format!("AUC@{t} {v:.4}")).collect::<Vec<_>>().join("  ");
            let _ = writeln!(s, "  all pairs ({} pairs, DA3/VGGT histogram AUC): {aucs}", p.pairs.len());
            let fv = &p.first_view;
            let aucs = p
                .first_view_thresholds
                .iter()
                .zip(&fv.auc)
                .map(|(t, v)| format!("AUC@{t} {v:.4}"))
                .collect::<Vec<_>>()
                .join("  ");
            let _ = writeln!(
                s,
                "  first view ({} pairs, YoNoSplat/NoPoSplat trapezoid AUC): mean error {:.3} deg (rot {:.3}, trans {:.3})  {aucs}",
                fv.errors.len(),
                fv.mean_error_deg,
                fv.mean_rot_deg,
                fv.mean_trans_deg
            );
            let acc = p
                .accuracy
                .iter()
                .map(|(t, rra, rta, rpa)| format!("RRA@{t} {rra:.4}  RTA@{t} {rta:.4}  RPA@{t} {rpa:.4}"))
                .collect::<Vec<_>>()
                .join("\n    ");
            let _ = writeln!(s, "  accuracy over all pairs:\n    {acc}");
            match (&p.ate, &p.ate_note) {
                (Some(a), _) => {
                    let _ = writeln!(s, "  ATE (Sim(3)-aligned centres, RMSE): {:.6} (alignment scale {:.6})", a.rmse, a.sim3.scale);
                }
                (None, note) => {
                    let _ = writeln!(s, "  ATE: n/a ({})", note.as_deref().unwrap_or("degenerate alignment"));
                }
            }
        }
        s
    }
}

/// Runs the command: measures, prints nothing, writes `-o` when given.
pub fn run(opts: &MetricsOptions) -> Result<MetricsReport> {
    let images = match (&opts.pred, &opts.gt) {
        (Some(_), None) | (None, Some(_)) => bail!("--pred and --gt go together (two folders of images)"),
        (Some(p), Some(g)) => Some((p, g)),
        (None, None) => None,
    };
    let cameras = match (&opts.pred_cameras, &opts.gt_cameras) {
        (Some(_), None) | (None, Some(_)) => bail!("--pred-cameras and --gt-cameras go together (two cameras.json files)"),
        (Some(p), Some(g)) => Some((p, g)),
        (None, None) => None,
    };
    ensure!(
        images.is_some() || cameras.is_some(),
        "nothing to measure: give --pred DIR --gt DIR (images) and/or --pred-cameras FILE --gt-cameras FILE (poses)"
    );
    if let Some(out) = &opts.output {
        ensure!(!out.is_dir(), "-o {} is a directory; give a file name such as metrics.json", out.display());
    }
    let mut report = MetricsReport::default();
    // poses first: cheap, and a mismatch is reported before the slow image work
    if let Some((p, g)) = cameras {
        let (_, pw, gw) = matched_cameras(p, g)?;
        report.poses = Some(pose_metrics(&pw, &gw)?);
    }
    if let Some((p, g)) = images {
        let pairs = match_images(p, g)?;
        let evaluator = if opts.no_lpips { ImageEvaluator::without_lpips() } else { ImageEvaluator::load_default()? };
        report.images = evaluate_pairs(&pairs, &evaluator)?;
    }
    if let Some(out) = &opts.output {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
        }
        let text = serde_json::to_string_pretty(&report.to_json())? + "\n";
        crate::export::write_atomically(out, |tmp| {
            std::fs::write(tmp, &text).with_context(|| format!("cannot write {}", tmp.display()))
        })?;
    }
    Ok(report)
}
