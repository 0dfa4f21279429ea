//! nerfstudio `transforms.json`: `frames[].file_path` (relative to the json's folder) and `transform_matrix`
//! (camera-to-world in OpenGL/Blender axes: x right, y up, z back), with the intrinsics `fl_x fl_y cx cy w h`
//! at the top level, per frame, or both (a frame's own values win).
//!
//! Downsampled images (DL3DV ships `images_4/` while `transforms.json` describes the full-resolution
//! `images/`): when `file_path` points into `images/` and that file is missing, `images_2/`, `images_4/` and
//! `images_8/` (nerfstudio's downscale folders) are tried in turn. Whenever the image on disk is smaller than
//! `w` x `h` by an integer factor n (each side within one pixel of `w / n`, `h / n`: same aspect), the
//! intrinsics are scaled to the actual image size per axis; any other mismatch is kept and `validate`
//! reports it.

use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Matrix4, RowVector4};
use serde::Deserialize;
use std::path::{Component, Path, PathBuf};

use super::{file_name, image_size, natural_cmp, pinhole};
use crate::data::{Frame, Scene};

/// Fields allowed at the top level and per frame.
#[derive(Deserialize, Default)]
struct Intrinsics {
    fl_x: Option<f64>,
    fl_y: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    w: Option<f64>,
    h: Option<f64>,
    camera_model: Option<String>,
    k1: Option<f64>,
    k2: Option<f64>,
    k3: Option<f64>,
    k4: Option<f64>,
    p1: Option<f64>,
    p2: Option<f64>,
}

#[derive(Deserialize)]
struct FrameRecord {
    file_path: String,
    transform_matrix: Vec<Vec<f64>>,
    #[serde(flatten)]
    own: Intrinsics,
}

/// A parsed `transforms.json`, frames sorted by file name (no file is touched).
#[derive(Deserialize)]
pub struct Transforms {
    frames: Vec<FrameRecord>,
    #[serde(flatten)]
    shared: Intrinsics,
    /// labels errors
    #[serde(skip)]
    name: String,
}

/// Reads `path` (a `transforms.json`, or the folder holding one); frames sorted by file name.
pub fn read(path: &Path) -> Result<Scene> {
    let file = if path.is_dir() { path.join("transforms.json") } else { path.to_path_buf() };
    let dir = file.parent().unwrap_or(Path::new(".")).to_path_buf();
    let bytes = std::fs::read(&file).with_context(|| format!("cannot read {}", file.display()))?;
    let frames = parse(&bytes, &file.display().to_string())?.frames(|file_path| {
        let image = locate(&dir, file_path)?;
        let size = image_size(&image)?;
        Ok((image, size))
    })?;
    Ok(Scene { name: file_name(&dir), source: dir, frames })
}

/// Parses a `transforms.json`'s bytes; `name` labels errors.
pub fn parse(bytes: &[u8], name: &str) -> Result<Transforms> {
    let mut t: Transforms =
        serde_json::from_slice(bytes).with_context(|| format!("{name} is not a valid transforms.json"))?;
    t.frames.sort_by(|a, b| natural_cmp(&a.file_path, &b.file_path));
    t.name = name.to_string();
    Ok(t)
}

impl Transforms {
    /// The frames; `image_of(file_path)` finds each frame's image and its stored (width, height).
    pub fn frames(&self, mut image_of: impl FnMut(&str) -> Result<(PathBuf, (usize, usize))>) -> Result<Vec<Frame>> {
        self.frames
            .iter()
            .map(|f| {
                image_of(&f.file_path)
                    .and_then(|(image, size)| frame(&self.shared, f, image, size))
                    .with_context(|| format!("{}: frame `{}`", self.name, f.file_path))
            })
            .collect()
    }
}

fn frame(shared: &Intrinsics, f: &FrameRecord, image: PathBuf, (iw, ih): (usize, usize)) -> Result<Frame> {
    let (own, sh) = (&f.own, shared);
    let pick = |a: Option<f64>, b: Option<f64>| a.or(b);
    let model = f.own.camera_model.as_deref().or(shared.camera_model.as_deref()).unwrap_or("PINHOLE");
    ensure!(
        matches!(model, "OPENCV" | "PINHOLE"),
        "camera_model {model} is not a pinhole camera; only undistorted OPENCV/PINHOLE cameras are read"
    );
    let distortion = [
        ("k1", pick(own.k1, sh.k1)),
        ("k2", pick(own.k2, sh.k2)),
        ("k3", pick(own.k3, sh.k3)),
        ("k4", pick(own.k4, sh.k4)),
        ("p1", pick(own.p1, sh.p1)),
        ("p2", pick(own.p2, sh.p2)),
    ];
    if let Some((key, v)) = distortion.iter().find(|(_, v)| v.is_some_and(|v| v != 0.0)) {
        bail!("distortion {key} = {} is not zero; undistort the images first (we do not undistort)", v.unwrap());
    }
    let need = |name: &str, v: Option<f64>| v.with_context(|| format!("no `{name}` (top level or per frame)"));
    let (mut fx, mut fy) = (need("fl_x", pick(own.fl_x, sh.fl_x))?, need("fl_y", pick(own.fl_y, sh.fl_y))?);
    let (mut cx, mut cy) = (need("cx", pick(own.cx, sh.cx))?, need("cy", pick(own.cy, sh.cy))?);

    let (w, h) = match (pick(own.w, sh.w), pick(own.h, sh.h)) {
        (Some(w), Some(h)) => {
            ensure!(w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0, "bad image size w={w} h={h}");
            (w, h)
        }
        (None, None) => (iw as f64, ih as f64), // no size given: the intrinsics are for the image as stored
        _ => bail!("gives only one of `w` and `h`"),
    };
    let (mut width, mut height) = (w as usize, h as usize);
    let n = (w / iw as f64).round();
    if n >= 2.0 && (iw as f64 - w / n).abs() <= 1.0 && (ih as f64 - h / n).abs() <= 1.0 {
        let (sx, sy) = (iw as f64 / w, ih as f64 / h);
        (fx, cx, fy, cy) = (fx * sx, cx * sx, fy * sy, cy * sy);
        (width, height) = (iw, ih);
    }
    let c2w_gl = matrix(&f.transform_matrix)?;
    // OpenGL -> OpenCV camera axes: flip the camera's y and z (columns of c2w)
    let c2w = c2w_gl * crate::geometry::cv_gl_flip();
    let mut w2c = c2w.try_inverse().context("transform_matrix is singular")?;
    w2c.set_row(3, &RowVector4::new(0.0, 0.0, 0.0, 1.0)); // exact again after the inverse's rounding
    let name = Path::new(&f.file_path).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Frame { name, image, width, height, k: pinhole(fx, fy, cx, cy), w2c })
}

/// `dir/file_path`, or the same file in a downscale folder `images_{2,4,8}/` when it is missing from `images/`.
fn locate(dir: &Path, file_path: &str) -> Result<PathBuf> {
    let rel = Path::new(file_path);
    let direct = dir.join(rel);
    if direct.is_file() {
        return Ok(direct);
    }
    let mut parts = rel.components().skip_while(|c| matches!(c, Component::CurDir));
    if parts.next() == Some(Component::Normal("images".as_ref())) {
        let rest: PathBuf = parts.collect();
        if let Some(found) = [2, 4, 8].iter().map(|n| dir.join(format!("images_{n}")).join(&rest)).find(|p| p.is_file())
        {
            return Ok(found);
        }
        bail!("no image {} (nor in images_2/, images_4/, images_8/)", direct.display());
    }
    bail!("no image {}", direct.display())
}

/// A 4x4 (or 3x4, last row implied) row-major rigid-shaped matrix (last row [0, 0, 0, 1]) with finite entries.
fn matrix(rows: &[Vec<f64>]) -> Result<Matrix4<f64>> {
    ensure!(
        matches!(rows.len(), 3 | 4) && rows.iter().all(|r| r.len() == 4),
        "transform_matrix must be 4x4 (or 3x4), got {} rows",
        rows.len()
    );
    ensure!(rows.iter().flatten().all(|v| v.is_finite()), "transform_matrix has non-finite entries");
    ensure!(rows.len() == 3 || rows[3] == [0.0, 0.0, 0.0, 1.0], "the last transform_matrix row must be [0, 0, 0, 1]");
    let mut m = Matrix4::identity();
    for (i, r) in rows.iter().enumerate() {
        m.set_row(i, &RowVector4::new(r[0], r[1], r[2], r[3]));
    }
    Ok(m)
}
