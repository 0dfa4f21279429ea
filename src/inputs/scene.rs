//! A posed scene as input: a COLMAP folder (scene or model folder) or a nerfstudio `transforms.json` (or its
//! folder), read by the dataset readers in `data::formats`. Its images are the views, in the reader's order
//! (natural file-name order); its cameras can condition the model (`--use-known-cameras`). They are handed to
//! the pipeline as a cameras file, so they take exactly the `--cameras` path (image size checked, intrinsics
//! rescaled to the processed size).

use anyhow::Result;
use std::path::Path;

use crate::data::dataset::{detect, read_scene, validate, Format};
use crate::data::{Frame, Scene};
use crate::export::cameras::CameraRecord;

/// The reader for `path` when it is a COLMAP or nerfstudio scene. A folder with only a `cameras.json` stays a
/// folder of images (the files `reconstruct` writes are not inputs).
pub fn format(path: &Path) -> Option<Format> {
    detect(path).filter(|f| matches!(f, Format::Colmap | Format::Nerfstudio))
}

/// Reads the scene and checks it like training data: valid cameras, every image present, readable and of its
/// camera's size (the errors name the image file).
pub fn read(path: &Path, format: Format) -> Result<Scene> {
    let scene = read_scene(path, format)?;
    validate(std::slice::from_ref(&scene), 1)?;
    Ok(scene)
}

/// The frame's camera as a cameras-file record named `name`.
pub fn camera_record(name: &str, f: &Frame) -> CameraRecord {
    CameraRecord {
        name: name.to_string(),
        width: f.width,
        height: f.height,
        fx: f.k[(0, 0)],
        fy: f.k[(1, 1)],
        cx: f.k[(0, 2)],
        cy: f.k[(1, 2)],
        w2c: std::array::from_fn(|r| std::array::from_fn(|c| f.w2c[(r, c)])),
    }
}
