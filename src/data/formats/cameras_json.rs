//! This project's `cameras.json` (see `export::cameras`; validated by its `read_cameras`). Each camera's image
//! is `name` itself or `name` + an image extension, next to the json or in its `images/` subfolder. Frames keep
//! the file's order (the writer already lists them in file-name order, and a hand-written file's order is
//! taken as meant).

use anyhow::{Context, Result};
use nalgebra::Matrix4;
use std::path::{Path, PathBuf};

use super::{file_name, has_image_extension, pinhole, ImageIndex};
use crate::data::{Frame, Scene};
use crate::export::cameras::read_cameras;

/// Reads `path` (a cameras file, or the folder holding `cameras.json`).
pub fn read(path: &Path) -> Result<Scene> {
    let file = if path.is_dir() { path.join("cameras.json") } else { path.to_path_buf() };
    let dir = file.parent().unwrap_or(Path::new(".")).to_path_buf();
    let cameras = read_cameras(&file)?.cameras;
    let (here, sub) = (ImageIndex::of(&dir)?, ImageIndex::of(&dir.join("images"))?);
    let find = |name: &str| -> Result<Option<PathBuf>> {
        let exact =
            [dir.join(name), dir.join("images").join(name)].into_iter().find(|p| has_image_extension(p) && p.is_file());
        Ok(match exact {
            Some(p) => Some(p),
            None => here.find(name)?.or(sub.find(name)?),
        })
    };
    let frames = cameras
        .into_iter()
        .map(|c| {
            let image = find(&c.name)?.with_context(|| {
                format!(
                    "{}: no image for camera `{}` in {} or its images/ folder",
                    file.display(),
                    c.name,
                    dir.display()
                )
            })?;
            let w2c = Matrix4::from_fn(|r, col| c.w2c[r][col]);
            let k = pinhole(c.fx, c.fy, c.cx, c.cy);
            Ok(Frame { name: c.name, image, width: c.width, height: c.height, k, w2c })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Scene { name: file_name(&dir), source: dir, frames })
}
