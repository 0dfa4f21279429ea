//! Collecting the input views from the command line: image files, directories of images (sorted by file name),
//! video files (sampled frames, see `video`) and posed scenes (COLMAP, nerfstudio: see `scene`).

use anyhow::{bail, ensure, Context, Result};
use std::path::{Path, PathBuf};

use crate::export::cameras::CameraFile;
use crate::progress::Stage;

pub mod scene;
pub mod video;

/// Kept at its old path; the list lives with the image loader (`data::formats` searches for the same files).
pub use crate::preprocess::IMAGE_EXTENSIONS;

fn has_image_extension(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .map(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        .unwrap_or(false)
}

/// Expands INPUT... into image paths. A directory contributes its image files (by extension, sorted by
/// name); a file is taken as given (and fails later, with its name, if it is not an image).
pub fn collect_images(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    if inputs.is_empty() {
        bail!("no input given: pass image files or a directory of images");
    }
    let mut out = Vec::new();
    for input in inputs {
        let meta = std::fs::metadata(input).with_context(|| format!("cannot read input {}", input.display()))?;
        if meta.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .with_context(|| format!("cannot list directory {}", input.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && has_image_extension(p))
                .collect();
            if found.is_empty() {
                bail!(
                    "directory {} contains no images (looked for {})",
                    input.display(),
                    IMAGE_EXTENSIONS.join(", ")
                );
            }
            found.sort();
            out.extend(found);
        } else {
            out.push(input.clone());
        }
    }
    Ok(out)
}

fn stem(p: &Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "view".into())
}

/// Unique view names from file stems (`a.png`, `a.jpg` -> `a`, `a_1`), used for output file names.
pub fn view_names(paths: &[PathBuf]) -> Vec<String> {
    unique_names(paths.iter().map(|p| stem(p)).collect())
}

/// `a`, `a` -> `a`, `a_1`.
fn unique_names(wanted: Vec<String>) -> Vec<String> {
    let mut names: Vec<String> = Vec::with_capacity(wanted.len());
    for stem in wanted {
        let mut name = stem.clone();
        let mut k = 1;
        while names.contains(&name) {
            name = format!("{stem}_{k}");
            k += 1;
        }
        names.push(name);
    }
    names
}

#[derive(Debug, Clone, Default)]
pub struct InputOptions {
    /// which frames of a video are taken
    pub sampling: video::Sampling,
    /// condition the model on the cameras of the (one) scene input
    pub use_known_cameras: bool,
}

/// The views of a run: image files in order, their unique names, and with `use_known_cameras` the scene's
/// cameras under those names.
pub struct Views {
    pub paths: Vec<PathBuf>,
    pub names: Vec<String>,
    pub cameras: Option<CameraFile>,
    /// decoded video frames, removed when the views are dropped
    _frames: Vec<video::FrameDir>,
}

/// Expands INPUT...: an image file, a directory of images, a video, a COLMAP folder or a transforms.json.
pub fn collect(inputs: &[PathBuf], opts: &InputOptions) -> Result<Views> {
    ensure!(!inputs.is_empty(), "no input given: pass images, a directory of images, videos or a posed scene");
    if opts.use_known_cameras {
        // one scene: cameras of different scenes live in different world frames
        ensure!(
            inputs.len() == 1 && scene::format(&inputs[0]).is_some(),
            "--use-known-cameras takes one input, a COLMAP folder or a nerfstudio transforms.json (got {})",
            inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    let (mut paths, mut names, mut dirs, mut posed) = (Vec::new(), Vec::new(), Vec::new(), None);
    for input in inputs {
        ensure!(input.exists(), "cannot read input {}: no such file or directory", input.display());
        if let Some(format) = scene::format(input) {
            let s = scene::read(input, format)?;
            // COLMAP names may hold sub-folders; a view name is a file name
            names.extend(s.frames.iter().map(|f| f.name.replace(['/', '\\'], "_")));
            paths.extend(s.frames.iter().map(|f| f.image.clone()));
            posed = opts.use_known_cameras.then_some(s.frames);
        } else if input.is_file() && video::is_video(input) {
            let stage = Stage::start(format!("decoding {}", input.display()));
            let frames = video::extract(input, opts.sampling)?;
            stage.finish();
            eprintln!("{}", describe(input, &frames));
            names.extend(frames.paths.iter().map(|p| stem(p)));
            paths.extend(frames.paths);
            dirs.push(frames.dir);
        } else {
            let images = collect_images(std::slice::from_ref(input))?;
            names.extend(images.iter().map(|p| stem(p)));
            paths.extend(images);
        }
    }
    let names = unique_names(names);
    let cameras = posed.map(|frames| CameraFile {
        cameras: frames.iter().zip(&names).map(|(f, n)| scene::camera_record(n, f)).collect(),
    });
    Ok(Views { paths, names, cameras, _frames: dirs })
}

/// `a.mp4: 1920x1080, 29.97 fps, 900 frames; took 32 at 0.00-29.99 s`
fn describe(input: &Path, f: &video::Frames) -> String {
    let (w, h) = f.info.display_size();
    let t = f.timestamps();
    format!(
        "{}: {w}x{h}, {:.3} fps, {} frames; took {} at {:.2}-{:.2} s",
        input.display(),
        f.info.fps,
        f.info.frames,
        t.len(),
        t[0],
        t[t.len() - 1]
    )
}
