//! `--export colmap` and `--export transforms`: the reconstruction as a posed dataset that splatting trainers start
//! from (gsplat's simple_trainer, nerfstudio's splatfacto, the INRIA trainer). Each holds the processed images the
//! model saw (PNG, at the processed size the intrinsics describe), the cameras, and an initial point cloud from the
//! confidence-filtered depth (the `points` export's filter, subsampled to [`INIT_MAX_POINTS`]).
//!
//! - `colmap/images/<view>.png`, `colmap/sparse/0/{cameras,images,points3D}.bin` (+ `.txt` when asked): one PINHOLE
//!   camera per image; every point's track is the one pixel it was lifted from, at the integer pixel coordinates the
//!   lifting used (so it reprojects there exactly).
//! - `transforms/images/<view>.png`, `transforms/transforms.json` (c2w in OpenGL axes, per-frame `fl_x fl_y cx cy w h`,
//!   `ply_file_path`), `transforms/sparse_pc.ply` (float xyz + uchar rgb, the name nerfstudio's own tools use).

use std::path::PathBuf;

use anyhow::{Context, Result};

use super::cameras::{cameras_of, CameraRecord};
use super::points::{colored_points, points_ply_bytes, ColoredPoints, PointsOptions};
use super::scene_files::{transforms_json, SparseModel, SparsePoint};
use crate::prediction::Prediction;

/// Enough points to seed a splatting run (COLMAP's own sparse clouds are 10^4-10^5 points) while keeping the
/// files small; fewer survive the confidence filter on small inputs.
pub const INIT_MAX_POINTS: usize = 300_000;

/// Files to write, paths relative to the output folder.
pub type Payload = Vec<(PathBuf, Vec<u8>)>;

fn image_name(c: &CameraRecord) -> String {
    format!("{}.png", c.name)
}

fn init_points(pred: &Prediction, seed: u64) -> Result<ColoredPoints> {
    colored_points(pred, &PointsOptions { seed, max_points: INIT_MAX_POINTS, ..Default::default() })
}

/// The processed views as `dir/images/<view>.png`.
fn image_files(pred: &Prediction, cameras: &[CameraRecord], dir: &str) -> Result<Payload> {
    pred.images
        .iter()
        .zip(cameras)
        .map(|(im, c)| {
            let mut png = Vec::new();
            im.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                .with_context(|| format!("cannot encode view `{}` as PNG", c.name))?;
            Ok((PathBuf::from(dir).join("images").join(image_name(c)), png))
        })
        .collect()
}

/// `colmap/`: images and `sparse/0` binary, plus text when `text`.
pub fn colmap_files(pred: &Prediction, seed: u64, text: bool) -> Result<Payload> {
    let cams = cameras_of(pred)?.cameras;
    let pts = init_points(pred, seed)?;
    let w = pred.width;
    let points = pts
        .xyz
        .iter()
        .zip(&pts.rgb)
        .zip(&pts.pixel)
        .map(|((xyz, rgb), &(view, p))| SparsePoint {
            xyz: xyz.map(f64::from),
            rgb: *rgb,
            image: view,
            uv: [(p % w) as f64, (p / w) as f64],
        })
        .collect();
    let model = SparseModel { cameras: &cams, image_names: cams.iter().map(image_name).collect(), points };
    let mut files: Vec<_> = model.binary()?.into_iter().collect();
    if text {
        files.extend(model.text()?);
    }
    let mut out: Payload = files.into_iter().map(|(name, b)| (PathBuf::from("colmap/sparse/0").join(name), b)).collect();
    out.extend(image_files(pred, &cams, "colmap")?);
    Ok(out)
}

/// `transforms/`: images, `transforms.json` and the init cloud it points at.
pub fn transforms_files(pred: &Prediction, seed: u64) -> Result<Payload> {
    const PLY: &str = "sparse_pc.ply";
    let cams = cameras_of(pred)?.cameras;
    let json = transforms_json(&cams, |c| format!("images/{}", image_name(c)), 1.0, Some(PLY))?;
    let mut out = vec![
        (PathBuf::from("transforms/transforms.json"), json),
        (PathBuf::from("transforms").join(PLY), points_ply_bytes(&init_points(pred, seed)?)),
    ];
    out.extend(image_files(pred, &cams, "transforms")?);
    Ok(out)
}
