//! Posed-scene layouts other tools read: nerfstudio `transforms.json` (c2w in OpenGL axes, per-frame intrinsics,
//! optionally `ply_file_path`) and COLMAP sparse models, text or binary (one PINHOLE camera per image, `qvec`/`tvec`
//! of w2c, coloured points with their tracks). Cameras come in as this project's records (OpenCV axes, w2c). The
//! builders return file contents, so a caller can make every payload before it writes the first file.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{ensure, Result};
use nalgebra::{Matrix3, Matrix4};
use serde_json::json;

use super::cameras::CameraRecord;
use super::write_atomically;
use crate::geometry::{affine_inverse, colmap_qvec, cv_gl_flip};

/// A named file's contents.
pub type FileBytes = (&'static str, Vec<u8>);

fn w2c_of(c: &CameraRecord) -> Matrix4<f64> {
    Matrix4::from_fn(|r, k| c.w2c[r][k])
}

/// `transforms.json` for frames stored at `file_path(camera)` (relative to the json). `scale` multiplies the
/// declared image size and intrinsics (DL3DV declares full resolution while its `images_4/` frames are 4× smaller).
/// `ply_file_path` (relative to the json) names an initial point cloud, which nerfstudio's splatfacto reads.
pub fn transforms_json(
    cameras: &[CameraRecord],
    file_path: impl Fn(&CameraRecord) -> String,
    scale: f64,
    ply_file_path: Option<&str>,
) -> Result<Vec<u8>> {
    let frames: Vec<_> = cameras
        .iter()
        .map(|c| {
            let c2w = affine_inverse(&w2c_of(c)) * cv_gl_flip();
            let rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|k| c2w[(r, k)]).collect()).collect();
            json!({
                "file_path": file_path(c),
                "transform_matrix": rows,
                "fl_x": c.fx * scale, "fl_y": c.fy * scale, "cx": c.cx * scale, "cy": c.cy * scale,
                "w": (c.width as f64 * scale).round() as usize, "h": (c.height as f64 * scale).round() as usize,
            })
        })
        .collect();
    let mut doc = json!({ "camera_model": "PINHOLE", "frames": frames });
    if let Some(ply) = ply_file_path {
        doc["ply_file_path"] = json!(ply);
    }
    Ok(serde_json::to_vec_pretty(&doc)?)
}

pub fn write_transforms(path: &Path, cameras: &[CameraRecord], file_path: impl Fn(&CameraRecord) -> String, scale: f64) -> Result<()> {
    let bytes = transforms_json(cameras, file_path, scale, None)?;
    write_atomically(path, |tmp| Ok(std::fs::write(tmp, &bytes)?))
}

/// A 3D point of a sparse model and its track: (index into the model's cameras, pixel `[x, y]` in COLMAP image
/// coordinates), at most one observation per image.
#[derive(Debug, Clone, PartialEq)]
pub struct SparsePoint {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub track: Vec<(usize, [f64; 2])>,
}

/// A COLMAP model: camera and image `i` both get id `i + 1`, point `j` gets id `j + 1`. Every track element is a 2D
/// point of its image (the image lists its observations in point order, then track order), so both sides of the
/// correspondence agree.
pub struct SparseModel<'a> {
    pub cameras: &'a [CameraRecord],
    pub image_names: Vec<String>,
    pub points: Vec<SparsePoint>,
}

impl SparseModel<'_> {
    /// Per image, the observations it holds in 2D-point order as (point, track element); and per point, the index
    /// of each of its track elements in its image's list.
    fn observations(&self) -> Result<(Vec<Vec<(usize, usize)>>, Vec<Vec<usize>>)> {
        ensure!(self.image_names.len() == self.cameras.len(), "a sparse model needs one image name per camera");
        let mut per_image = vec![Vec::new(); self.cameras.len()];
        let mut slot = Vec::with_capacity(self.points.len());
        for (j, p) in self.points.iter().enumerate() {
            ensure!(!p.track.is_empty(), "point {j} has an empty track");
            let mut slots = Vec::with_capacity(p.track.len());
            for (t, &(image, _)) in p.track.iter().enumerate() {
                ensure!(image < per_image.len(), "point {j} is observed by image {image}, which does not exist");
                ensure!(p.track[..t].iter().all(|o| o.0 != image), "point {j} is observed twice by image {image}");
                slots.push(per_image[image].len());
                per_image[image].push((j, t));
            }
            slot.push(slots);
        }
        Ok((per_image, slot))
    }

    fn qvec_tvec(c: &CameraRecord) -> ([f64; 4], [f64; 3]) {
        let m = w2c_of(c);
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        (colmap_qvec(&r), [m[(0, 3)], m[(1, 3)], m[(2, 3)]])
    }

    /// The binary files, plus the text ones when `text` (what `--export colmap [--colmap-text]` writes to `sparse/0`).
    pub fn files(&self, text: bool) -> Result<Vec<FileBytes>> {
        let mut files: Vec<FileBytes> = self.binary()?.into_iter().collect();
        if text {
            files.extend(self.text()?);
        }
        Ok(files)
    }

    /// `cameras.txt`, `images.txt`, `points3D.txt` (numbers printed to round-trip exactly).
    pub fn text(&self) -> Result<[FileBytes; 3]> {
        let (per_image, slot) = self.observations()?;
        let mut cams = String::from("# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, fx, fy, cx, cy\n");
        let mut imgs = String::from(
            "# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME, then POINTS2D as (X, Y, POINT3D_ID)\n",
        );
        for (i, c) in self.cameras.iter().enumerate() {
            let id = i + 1;
            writeln!(cams, "{id} PINHOLE {} {} {} {} {} {}", c.width, c.height, c.fx, c.fy, c.cx, c.cy)?;
            let ([qw, qx, qy, qz], [tx, ty, tz]) = Self::qvec_tvec(c);
            writeln!(imgs, "{id} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {id} {}", self.image_names[i])?;
            let obs: Vec<String> = per_image[i]
                .iter()
                .map(|&(j, t)| {
                    let [x, y] = self.points[j].track[t].1;
                    format!("{x} {y} {}", j + 1)
                })
                .collect();
            writeln!(imgs, "{}", obs.join(" "))?;
        }
        let mut pts = String::from("# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
        for (j, p) in self.points.iter().enumerate() {
            let ([x, y, z], [r, g, b]) = (p.xyz, p.rgb);
            write!(pts, "{} {x} {y} {z} {r} {g} {b} 0", j + 1)?;
            for (&(image, _), s) in p.track.iter().zip(&slot[j]) {
                write!(pts, " {} {s}", image + 1)?;
            }
            pts.push('\n');
        }
        Ok([("cameras.txt", cams.into_bytes()), ("images.txt", imgs.into_bytes()), ("points3D.txt", pts.into_bytes())])
    }

    /// `cameras.bin`, `images.bin`, `points3D.bin` in COLMAP's little-endian layout (what `read_write_model.py`,
    /// pycolmap and the trainers' own parsers read).
    pub fn binary(&self) -> Result<[FileBytes; 3]> {
        const PINHOLE: i32 = 1;
        let (per_image, slot) = self.observations()?;
        let count = |n: usize| (n as u64).to_le_bytes();
        let (mut cams, mut imgs, mut pts) = (count(self.cameras.len()).to_vec(), count(self.cameras.len()).to_vec(), count(self.points.len()).to_vec());
        for (i, c) in self.cameras.iter().enumerate() {
            let id = (i + 1) as u32;
            cams.extend(id.to_le_bytes());
            cams.extend(PINHOLE.to_le_bytes());
            cams.extend((c.width as u64).to_le_bytes());
            cams.extend((c.height as u64).to_le_bytes());
            [c.fx, c.fy, c.cx, c.cy].iter().for_each(|v| cams.extend(v.to_le_bytes()));
            let (q, t) = Self::qvec_tvec(c);
            imgs.extend(id.to_le_bytes());
            q.iter().chain(&t).for_each(|v| imgs.extend(v.to_le_bytes()));
            imgs.extend(id.to_le_bytes()); // camera id
            ensure!(!self.image_names[i].contains('\0'), "image name `{}` holds a NUL byte", self.image_names[i]);
            imgs.extend(self.image_names[i].as_bytes());
            imgs.push(0);
            imgs.extend(count(per_image[i].len()));
            for &(j, t) in &per_image[i] {
                self.points[j].track[t].1.iter().for_each(|v| imgs.extend(v.to_le_bytes()));
                imgs.extend((j as u64 + 1).to_le_bytes());
            }
        }
        for (j, p) in self.points.iter().enumerate() {
            pts.extend((j as u64 + 1).to_le_bytes());
            p.xyz.iter().for_each(|v| pts.extend(v.to_le_bytes()));
            pts.extend(p.rgb);
            pts.extend(0f64.to_le_bytes()); // reprojection error: the exports' observations are the point's projections
            pts.extend((p.track.len() as u64).to_le_bytes());
            for (&(image, _), &s) in p.track.iter().zip(&slot[j]) {
                pts.extend((image as u32 + 1).to_le_bytes());
                pts.extend((s as u32).to_le_bytes());
            }
        }
        Ok([("cameras.bin", cams), ("images.bin", imgs), ("points3D.bin", pts)])
    }
}

/// COLMAP text model in `dir` (one PINHOLE camera per frame; image names `name(camera)`; no points).
pub fn write_colmap_text(dir: &Path, cameras: &[CameraRecord], name: impl Fn(&CameraRecord) -> String) -> Result<()> {
    let model = SparseModel { cameras, image_names: cameras.iter().map(name).collect(), points: Vec::new() };
    let files = model.text()?;
    std::fs::create_dir_all(dir)?;
    for (file, bytes) in files {
        write_atomically(&dir.join(file), |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
    }
    Ok(())
}
