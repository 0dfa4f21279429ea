//! One reader per on-disk scene format, each returning a [`Scene`](crate::data::Scene) (frames in temporal
//! order, pixel intrinsics at the stored image size, world-to-camera in OpenCV axes), plus the small helpers
//! they share. `data::dataset` decides which reader a path gets.

use anyhow::{bail, Context, Result};
use nalgebra::Matrix3;
use std::cmp::Ordering;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::preprocess::IMAGE_EXTENSIONS;

pub mod cameras_json;
pub mod colmap;
pub mod nerfstudio;
pub mod re10k;

pub(crate) fn pinhole(fx: f64, fy: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
}

/// (width, height) from the image header only (no decode).
pub(crate) fn image_size(path: &Path) -> Result<(usize, usize)> {
    let (w, h) =
        image::image_dimensions(path).with_context(|| format!("{}: cannot read the image header", path.display()))?;
    Ok((w as usize, h as usize))
}

/// The last path component as text, for scene names.
pub(crate) fn file_name(path: &Path) -> String {
    path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| path.display().to_string())
}

/// "Natural" order: digit runs compare by value, so `frame_2` < `frame_10` when a dataset does not zero-pad
/// (temporal order matters to the viewpoint scheduler); for zero-padded names it is plain string order.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut a, mut b) = (a, b);
    loop {
        let (Some(ca), Some(cb)) = (a.chars().next(), b.chars().next()) else {
            return a.len().cmp(&b.len());
        };
        if ca.is_ascii_digit() && cb.is_ascii_digit() {
            let da = a.len() - a.trim_start_matches(|c: char| c.is_ascii_digit()).len();
            let db = b.len() - b.trim_start_matches(|c: char| c.is_ascii_digit()).len();
            let (na, nb) = (a[..da].trim_start_matches('0'), b[..db].trim_start_matches('0'));
            // longer (leading zeros dropped) = larger; equal values fall back to the text, so `01` != `1`
            let ord = na.len().cmp(&nb.len()).then_with(|| na.cmp(nb)).then_with(|| a[..da].cmp(&b[..db]));
            if ord != Ordering::Equal {
                return ord;
            }
            (a, b) = (&a[da..], &b[db..]);
        } else {
            if ca != cb {
                return ca.cmp(&cb);
            }
            (a, b) = (&a[ca.len_utf8()..], &b[cb.len_utf8()..]);
        }
    }
}

/// Whether the file name ends in one of [`IMAGE_EXTENSIONS`] (any case).
pub(crate) fn has_image_extension(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    ext.is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.as_str()))
}

/// The image files of one folder by file stem (extension matched case-insensitively against
/// [`IMAGE_EXTENSIONS`]), for formats that name frames without an extension. A missing folder is empty.
pub(crate) struct ImageIndex {
    dir: PathBuf,
    by_stem: HashMap<String, Vec<PathBuf>>,
}

impl ImageIndex {
    pub fn of(dir: &Path) -> Result<Self> {
        let mut by_stem: HashMap<String, Vec<PathBuf>> = HashMap::new();
        if dir.is_dir() {
            for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
                let path = entry.with_context(|| format!("cannot list {}", dir.display()))?.path();
                if has_image_extension(&path) && path.is_file() {
                    if let Some(stem) = path.file_stem().and_then(|s| s.to_str()) {
                        by_stem.entry(stem.to_string()).or_default().push(path.clone());
                    }
                }
            }
        }
        Ok(Self { dir: dir.to_path_buf(), by_stem })
    }

    /// The image named `stem`; an error when two files share the stem (`a.png` and `a.jpg`: which one?).
    pub fn find(&self, stem: &str) -> Result<Option<PathBuf>> {
        match self.by_stem.get(stem).map(Vec::as_slice) {
            None => Ok(None),
            Some([one]) => Ok(Some(one.clone())),
            Some(many) => {
                let names: Vec<String> = many.iter().map(|p| file_name(p)).collect();
                bail!("{}: several images for frame `{stem}` ({}); keep one", self.dir.display(), names.join(", "))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::natural_cmp;
    use std::cmp::Ordering::*;

    #[test]
    fn natural_order() {
        assert_eq!(natural_cmp("frame_2", "frame_10"), Less);
        assert_eq!(natural_cmp("frame_002", "frame_010"), Less);
        assert_eq!(natural_cmp("a10b", "a10c"), Less);
        assert_eq!(natural_cmp("a", "a1"), Less);
        assert_eq!(natural_cmp("01", "1"), Less);
        assert_eq!(natural_cmp("x", "x"), Equal);
    }
}
