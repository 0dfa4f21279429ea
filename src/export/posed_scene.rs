//! `--export colmap` and `--export transforms`: the reconstruction as a posed dataset that splatting trainers start
//! from (gsplat's simple_trainer, nerfstudio's splatfacto, the INRIA trainer). Each holds the processed images the
//! model saw (PNG, at the processed size the intrinsics describe), the cameras, and an initial point cloud from the
//! confidence-filtered depth (the `points` export's filter, subsampled to [`INIT_MAX_POINTS`]).
//!
//! - `colmap/images/<view>.png`, `colmap/sparse/0/{cameras,images,points3D}.bin` (+ `.txt` when asked): one PINHOLE
//!   camera per image; every point's track is multi-view ([`super::tracks`]): the pixel it was lifted from (at the
//!   integer pixel coordinates the lifting used), then its projection into every other view that sees it in front,
//!   inside the image, and at that view's own depth within [`TRACK_REL_TOL`] (bilinear, over pixels that pass the
//!   same confidence threshold as the cloud). Points no other view confirms are left out ([`MIN_TRACK_LENGTH`]).
//!   Every observation is the point's projection, so the model reprojects exactly as written.
//! - `transforms/images/<view>.png`, `transforms/transforms.json` (c2w in OpenGL axes, per-frame `fl_x fl_y cx cy w h`,
//!   `ply_file_path`), `transforms/sparse_pc.ply` (float xyz + uchar rgb, the name nerfstudio's own tools use).

use std::path::PathBuf;

use anyhow::{Context, Result};

use super::cameras::{cameras_of, CameraRecord};
use super::points::{colored_points, conf_threshold, points_ply_bytes, ColoredPoints, PointsOptions};
use super::scene_files::{transforms_json, SparseModel, SparsePoint};
use super::tracks::{multiview_tracks, ViewGeometry, TRACK_REL_TOL};
use crate::prediction::Prediction;

/// Enough points to seed a splatting run (COLMAP's own sparse clouds are 10^4-10^5 points) while keeping the
/// files small; fewer survive the confidence filter on small inputs.
pub const INIT_MAX_POINTS: usize = 300_000;

/// The COLMAP model keeps the points at least this many views see: COLMAP's own models only hold triangulated
/// points, and its bundle adjuster refuses a point with a single observation (`Check failed:
/// point3D.track.Length() > 1`), so one such point makes the whole model unusable for BA. (A single view keeps
/// all its points: there is nothing to bundle-adjust, and a trainer still needs its initial cloud.)
pub const MIN_TRACK_LENGTH: usize = 2;

/// Files to write, paths relative to the output folder.
pub type Payload = Vec<(PathBuf, Vec<u8>)>;

/// A view's image file name in the `colmap/` and `transforms/` folders.
pub fn image_name(c: &CameraRecord) -> String {
    format!("{}.png", c.name)
}

fn init_options(seed: u64) -> PointsOptions {
    PointsOptions { seed, max_points: INIT_MAX_POINTS, ..Default::default() }
}

fn init_points(pred: &Prediction, seed: u64) -> Result<ColoredPoints> {
    colored_points(pred, &init_options(seed))
}

/// Per point of `pts` (made by [`init_points`]), its multi-view track over `pred`'s views: depth where the
/// confidence passes the cloud's own threshold, NaN (never confirms) elsewhere.
fn init_tracks(pred: &Prediction, seed: u64, pts: &ColoredPoints) -> Result<Vec<Vec<(usize, [f64; 2])>>> {
    let (Some(ext), Some(ks)) = (&pred.extrinsics, &pred.intrinsics) else {
        anyhow::bail!("this model predicts no cameras, so its points have no tracks");
    };
    let f32s = |t: &candle_core::Tensor| t.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>();
    let (mut depth, conf) = (f32s(&pred.depth)?, f32s(&pred.conf)?);
    let thr = conf_threshold(&conf, &init_options(seed));
    depth.iter_mut().zip(&conf).filter(|(_, &c)| !(c as f64 >= thr)).for_each(|(d, _)| *d = f32::NAN);
    let n = pred.width * pred.height;
    let views: Vec<ViewGeometry> = ext
        .iter()
        .zip(ks)
        .zip(depth.chunks_exact(n))
        .map(|((e, k), d)| ViewGeometry { w2c: *e, k: *k, width: pred.width, height: pred.height, depth: d })
        .collect();
    multiview_tracks(&pts.xyz, &pts.pixel, &views, TRACK_REL_TOL)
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
    let tracks = init_tracks(pred, seed, &pts)?;
    let points = pts
        .xyz
        .iter()
        .zip(&pts.rgb)
        .zip(tracks)
        .filter(|(_, track)| track.len() >= MIN_TRACK_LENGTH.min(cams.len()))
        .map(|((xyz, rgb), track)| SparsePoint { xyz: xyz.map(f64::from), rgb: *rgb, track })
        .collect();
    let model = SparseModel { cameras: &cams, image_names: cams.iter().map(image_name).collect(), points };
    let mut out: Payload = model.files(text)?.into_iter().map(|(name, b)| (PathBuf::from("colmap/sparse/0").join(name), b)).collect();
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
