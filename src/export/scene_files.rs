//! Posed-scene layouts other tools read: nerfstudio `transforms.json` (c2w in OpenGL axes, per-frame intrinsics) and
//! COLMAP text (`cameras.txt` PINHOLE, `images.txt` qw qx qy qz tx ty tz of w2c, an empty `points3D.txt`).
//! Cameras come in as this project's records (OpenCV axes, w2c).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;
use nalgebra::{Matrix3, Matrix4};
use serde_json::json;

use super::cameras::CameraRecord;
use super::write_atomically;
use crate::geometry::{affine_inverse, mat_to_quat};

fn w2c_of(c: &CameraRecord) -> Matrix4<f64> {
    Matrix4::from_fn(|r, k| c.w2c[r][k])
}

/// `transforms.json` for frames stored at `file_path(camera)` (relative to the json). `scale` multiplies the
/// declared image size and intrinsics (DL3DV declares full resolution while its `images_4/` frames are 4× smaller).
pub fn write_transforms(path: &Path, cameras: &[CameraRecord], file_path: impl Fn(&CameraRecord) -> String, scale: f64) -> Result<()> {
    let gl_from_cv = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
    let frames: Vec<_> = cameras
        .iter()
        .map(|c| {
            let c2w = affine_inverse(&w2c_of(c)) * gl_from_cv;
            let rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|k| c2w[(r, k)]).collect()).collect();
            json!({
                "file_path": file_path(c),
                "transform_matrix": rows,
                "fl_x": c.fx * scale, "fl_y": c.fy * scale, "cx": c.cx * scale, "cy": c.cy * scale,
                "w": (c.width as f64 * scale).round() as usize, "h": (c.height as f64 * scale).round() as usize,
            })
        })
        .collect();
    let doc = json!({ "camera_model": "PINHOLE", "frames": frames });
    write_atomically(path, |tmp| Ok(std::fs::write(tmp, serde_json::to_string_pretty(&doc)?)?))
}

/// COLMAP text model in `dir` (one PINHOLE camera per frame; image names `name(camera)`).
pub fn write_colmap_text(dir: &Path, cameras: &[CameraRecord], name: impl Fn(&CameraRecord) -> String) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut cams = String::from("# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, fx, fy, cx, cy\n");
    let mut imgs = String::from("# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME, then a line of POINTS2D\n");
    for (i, c) in cameras.iter().enumerate() {
        let id = i + 1;
        writeln!(cams, "{id} PINHOLE {} {} {:.17} {:.17} {:.17} {:.17}", c.width, c.height, c.fx, c.fy, c.cx, c.cy)?;
        let m = w2c_of(c);
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let q = mat_to_quat(&r); // x y z w
        writeln!(imgs, "{id} {:.17} {:.17} {:.17} {:.17} {:.17} {:.17} {:.17} {id} {}\n", q[3], q[0], q[1], q[2], m[(0, 3)], m[(1, 3)], m[(2, 3)], name(c))?;
    }
    write_atomically(&dir.join("cameras.txt"), |tmp| Ok(std::fs::write(tmp, &cams)?))?;
    write_atomically(&dir.join("images.txt"), |tmp| Ok(std::fs::write(tmp, &imgs)?))?;
    write_atomically(&dir.join("points3D.txt"), |tmp| Ok(std::fs::write(tmp, "# 3D point list (empty)\n")?))
}
