//! RealEstate10K camera files (the layout pixelSplat reads): the first line is the video URL, then one line
//! per frame `timestamp fx fy cx cy 0 0 w2c[3x4 row-major]` (19 numbers), the intrinsics normalised by the
//! image width (fx, cx) and height (fy, cy), the pose world-to-camera in OpenCV axes. The frames are
//! `SCENE/<timestamp>.<image extension>` next to `SCENE.txt`; the intrinsics are scaled to each image's actual
//! size, read from its header.

use anyhow::{Context, Result};
use nalgebra::Matrix4;
use std::path::Path;

use super::{image_size, pinhole, ImageIndex};
use crate::data::{Frame, Scene};

const FIELDS: usize = 19;

fn is_frame_line(line: &str) -> bool {
    let t: Vec<&str> = line.split_whitespace().collect();
    t.len() == FIELDS && t.iter().all(|v| v.parse::<f64>().is_ok())
}

/// Whether `text` is a RE10K camera file rather than a list of paths: its first line is a URL, or its second
/// line is a frame line of 19 numbers.
pub fn is_re10k(text: &str) -> bool {
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
    let first = lines.next().unwrap_or("");
    first.starts_with("http://") || first.starts_with("https://") || lines.next().is_some_and(is_frame_line)
}

/// Reads the camera file `path` (`SCENE.txt`); frames sorted by timestamp.
pub fn read(path: &Path) -> Result<Scene> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    from_text(path, &text)
}

/// [`read`] with the file's text already in hand (`dataset` reads it once to tell camera files from lists).
pub fn from_text(path: &Path, text: &str) -> Result<Scene> {
    let dir = path.with_extension("");
    let index = ImageIndex::of(&dir)?;
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    lines.next().with_context(|| format!("{}: empty camera file", path.display()))?; // the video URL
    let mut frames = Vec::new();
    for (n, line) in lines {
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<Result<_, _>>()
            .ok()
            .filter(|v: &Vec<f64>| v.len() == FIELDS && v.iter().all(|x| x.is_finite()))
            .with_context(|| {
                format!("{}:{n}: expected {FIELDS} finite numbers (timestamp fx fy cx cy 0 0 w2c[12])", path.display())
            })?;
        let stamp = line.split_whitespace().next().unwrap_or_default();
        let key: u64 = stamp
            .parse()
            .ok()
            .with_context(|| format!("{}:{n}: timestamp `{stamp}` is not an integer", path.display()))?;
        let image = index.find(stamp)?.with_context(|| {
            format!(
                "{}:{n}: no image for timestamp {stamp} in {} (looked for {stamp}.png, .jpg, ...)",
                path.display(),
                dir.display()
            )
        })?;
        let (w, h) = image_size(&image)?;
        let (w_f, h_f) = (w as f64, h as f64);
        let mut w2c = Matrix4::identity();
        for r in 0..3 {
            for c in 0..4 {
                w2c[(r, c)] = v[7 + 4 * r + c];
            }
        }
        let k = pinhole(v[1] * w_f, v[2] * h_f, v[3] * w_f, v[4] * h_f);
        frames.push((key, Frame { name: stamp.to_string(), image, width: w, height: h, k, w2c }));
    }
    frames.sort_by_key(|f| f.0);
    let name = dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Scene { name, source: path.to_path_buf(), frames: frames.into_iter().map(|(_, f)| f).collect() })
}
