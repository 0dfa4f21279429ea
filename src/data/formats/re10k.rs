//! RealEstate10K camera files (the layout pixelSplat reads): the first line is the video URL, then one line
//! per frame `timestamp fx fy cx cy 0 0 w2c[3x4 row-major]` (19 numbers), the intrinsics normalised by the
//! image width (fx, cx) and height (fy, cy), the pose world-to-camera in OpenCV axes. The frames are
//! `SCENE/<timestamp>.<image extension>` next to `SCENE.txt`; the intrinsics are scaled to each image's actual
//! size, read from its header.

use anyhow::{Context, Result};
use nalgebra::Matrix4;
use std::path::{Path, PathBuf};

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
    let mut frames = Vec::new();
    for rec in parse(text, &path.display().to_string())? {
        let stamp = &rec.stamp;
        let image = index.find(stamp)?.with_context(|| {
            format!(
                "{}:{}: no image for timestamp {stamp} in {} (looked for {stamp}.png, .jpg, ...)",
                path.display(),
                rec.line,
                dir.display()
            )
        })?;
        let size = image_size(&image)?;
        frames.push(rec.frame(image, size));
    }
    let name = dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Scene { name, source: path.to_path_buf(), frames })
}

/// One frame line of a camera file.
pub struct Record {
    /// the timestamp as written (it names the image)
    pub stamp: String,
    /// 1-based line number, for messages
    pub line: usize,
    values: [f64; FIELDS],
}

impl Record {
    /// The frame for its image of `(width, height)` pixels (the normalised intrinsics scaled to that size).
    pub fn frame(&self, image: PathBuf, (w, h): (usize, usize)) -> Frame {
        let (v, w_f, h_f) = (&self.values, w as f64, h as f64);
        let mut w2c = Matrix4::identity();
        for r in 0..3 {
            for c in 0..4 {
                w2c[(r, c)] = v[7 + 4 * r + c];
            }
        }
        let k = pinhole(v[1] * w_f, v[2] * h_f, v[3] * w_f, v[4] * h_f);
        Frame { name: self.stamp.clone(), image, width: w, height: h, k, w2c }
    }
}

/// The frame lines of a camera file's text, sorted by timestamp (no file is touched); `name` labels errors.
pub fn parse(text: &str, name: &str) -> Result<Vec<Record>> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    lines.next().with_context(|| format!("{name}: empty camera file"))?; // the video URL
    let mut records = Vec::new();
    for (n, line) in lines {
        let values: [f64; FIELDS] = line
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<Result<Vec<_>, _>>()
            .ok()
            .filter(|v| v.iter().all(|x| x.is_finite()))
            .and_then(|v| v.try_into().ok())
            .with_context(|| format!("{name}:{n}: expected {FIELDS} finite numbers (timestamp fx fy cx cy 0 0 w2c[12])"))?;
        let stamp = line.split_whitespace().next().unwrap_or_default();
        let key: u64 =
            stamp.parse().ok().with_context(|| format!("{name}:{n}: timestamp `{stamp}` is not an integer"))?;
        records.push((key, Record { stamp: stamp.to_string(), line: n, values }));
    }
    records.sort_by_key(|r| r.0);
    Ok(records.into_iter().map(|(_, r)| r).collect())
}
