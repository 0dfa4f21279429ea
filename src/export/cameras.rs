//! `cameras.json`: `{"cameras": [{"name", "width", "height", "fx", "fy", "cx", "cy", "w2c": 4x4 row-major}]}`,
//! OpenCV axes (x right, y down, z forward). `reconstruct --export cameras` writes it, `render --cameras`
//! reads it.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::prediction::Prediction;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// world-to-camera, row-major
    pub w2c: [[f64; 4]; 4],
}

impl CameraRecord {
    /// The camera as the geometry code takes it: w2c `[R | t]` and the pixel intrinsics.
    pub fn geometry(&self) -> (nalgebra::Matrix3x4<f64>, nalgebra::Matrix3<f64>) {
        let w2c = nalgebra::Matrix3x4::from_fn(|r, c| self.w2c[r][c]);
        (w2c, nalgebra::Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraFile {
    pub cameras: Vec<CameraRecord>,
}

pub fn cameras_of(pred: &Prediction) -> Result<CameraFile> {
    let (Some(ext), Some(k)) = (&pred.extrinsics, &pred.intrinsics) else {
        bail!(
            "this model predicts no cameras (metric/mono models have no camera head); drop `cameras`, `colmap` and \
             `transforms` from --export"
        );
    };
    let cameras = pred
        .names
        .iter()
        .zip(ext.iter().zip(k))
        .map(|(name, (e, k))| {
            let mut w2c = [[0.0; 4]; 4];
            for r in 0..3 {
                for c in 0..4 {
                    w2c[r][c] = e[(r, c)];
                }
            }
            w2c[3][3] = 1.0;
            CameraRecord {
                name: name.clone(),
                width: pred.width,
                height: pred.height,
                fx: k[(0, 0)],
                fy: k[(1, 1)],
                cx: k[(0, 2)],
                cy: k[(1, 2)],
                w2c,
            }
        })
        .collect();
    Ok(CameraFile { cameras })
}

/// Reads and validates a cameras file; errors name the file and the offending camera.
pub fn read_cameras(path: &Path) -> Result<CameraFile> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_cameras(&bytes, &path.display().to_string())
}

/// [`read_cameras`] on the file's bytes; `name` labels errors.
pub fn parse_cameras(bytes: &[u8], name: &str) -> Result<CameraFile> {
    let file: CameraFile = serde_json::from_slice(bytes).with_context(|| format!("{name} is not a valid cameras file"))?;
    if file.cameras.is_empty() {
        bail!("{name}: `cameras` is empty");
    }
    for (i, c) in file.cameras.iter().enumerate() {
        let finite = [c.fx, c.fy, c.cx, c.cy].iter().chain(c.w2c.iter().flatten()).all(|v| v.is_finite());
        if c.width == 0 || c.height == 0 || c.fx <= 0.0 || c.fy <= 0.0 || !finite {
            bail!("{name}: camera {i} (`{}`) needs positive width/height/fx/fy and finite values", c.name);
        }
        if c.w2c[3] != [0.0, 0.0, 0.0, 1.0] {
            bail!("{name}: camera {i} (`{}`): the last w2c row must be [0, 0, 0, 1]", c.name);
        }
        if c.name.is_empty() || c.name.contains(['/', '\\']) {
            bail!("{name}: camera {i} needs a plain file name as `name`, got `{}`", c.name);
        }
    }
    Ok(file)
}
