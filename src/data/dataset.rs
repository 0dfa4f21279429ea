//! Finding scenes on disk and checking them before training.
//!
//! An input is a scene, a folder of scenes (one level), or a list file:
//! - a folder with `sparse/` (or a COLMAP model folder, or `sparse/` itself) -> COLMAP; else with
//!   `transforms.json` -> nerfstudio; else with `cameras.json` -> this project's cameras file (first match wins:
//!   COLMAP is the source the other two are usually derived from);
//! - a `transforms.json` file -> nerfstudio, any other `.json` file -> a cameras file;
//! - a `.txt` file that is a RealEstate10K camera file (see `re10k::is_re10k`) -> RE10K;
//! - any other `.txt` or a `.list` file -> a list: one input per line, relative to the list's folder, blank lines
//!   and `#` lines skipped (lists may include lists, but not themselves);
//! - any other folder -> a folder of scenes: its scene folders and RE10K files in name order (other entries, such
//!   as the RE10K image folders, are skipped; finding none is an error).

use anyhow::{bail, ensure, Context, Result};
use rayon::prelude::*;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use super::formats::{cameras_json, colmap, natural_cmp, nerfstudio, re10k};
use super::{Frame, Scene};

/// The readers, as detected from a path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Colmap,
    Nerfstudio,
    CamerasJson,
    Re10k,
}

/// The format of the scene folder or file `path`, `None` when it is not one (RE10K needs the file's content:
/// see [`re10k::is_re10k`]).
pub fn detect(path: &Path) -> Option<Format> {
    if path.is_dir() {
        if colmap::find_model(path).is_some() {
            Some(Format::Colmap)
        } else if path.join("transforms.json").is_file() {
            Some(Format::Nerfstudio)
        } else if path.join("cameras.json").is_file() {
            Some(Format::CamerasJson)
        } else {
            None
        }
    } else if path.file_name().is_some_and(|n| n == "transforms.json") {
        Some(Format::Nerfstudio)
    } else if path.extension().is_some_and(|e| e == "json") {
        Some(Format::CamerasJson)
    } else {
        None
    }
}

/// Reads one scene with the given reader.
pub fn read_scene(path: &Path, format: Format) -> Result<Scene> {
    match format {
        Format::Colmap => colmap::read(path),
        Format::Nerfstudio => nerfstudio::read(path),
        Format::CamerasJson => cameras_json::read(path),
        Format::Re10k => re10k::read(path),
    }
}

/// Every scene of `inputs`, in input order (see the module doc for what an input may be).
pub fn load_dataset(inputs: &[PathBuf]) -> Result<Vec<Scene>> {
    ensure!(!inputs.is_empty(), "no dataset given: pass scene folders, folders of scenes or list files");
    let mut scenes = Vec::new();
    for input in inputs {
        load_input(input, &mut Vec::new(), &mut scenes)?;
    }
    Ok(scenes)
}

/// `lists`: the list files being read (the include chain), to refuse cycles.
fn load_input(path: &Path, lists: &mut Vec<PathBuf>, out: &mut Vec<Scene>) -> Result<()> {
    ensure!(path.exists(), "{}: no such file or folder", path.display());
    if let Some(format) = detect(path) {
        out.push(read_scene(path, format)?);
    } else if path.is_dir() {
        load_folder(path, out)?;
    } else if let Some(ext @ ("txt" | "list")) = path.extension().and_then(|e| e.to_str()) {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        if ext == "txt" && re10k::is_re10k(&text) {
            out.push(re10k::from_text(path, &text)?);
        } else {
            load_list(path, &text, lists, out)?;
        }
    } else {
        bail!(
            "{}: not a scene (a folder with sparse/, transforms.json or cameras.json), a RE10K .txt or a list file",
            path.display()
        );
    }
    Ok(())
}

fn load_folder(dir: &Path, out: &mut Vec<Scene>) -> Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()
        .with_context(|| format!("cannot list {}", dir.display()))?;
    entries.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
    let before = out.len();
    for entry in entries {
        if let Some(format) = detect(&entry).filter(|_| entry.is_dir()) {
            out.push(read_scene(&entry, format)?);
        } else if entry.is_file() && entry.extension().is_some_and(|e| e == "txt") {
            let text = std::fs::read_to_string(&entry).with_context(|| format!("cannot read {}", entry.display()))?;
            if re10k::is_re10k(&text) {
                out.push(re10k::from_text(&entry, &text)?);
            }
        }
    }
    ensure!(
        out.len() > before,
        "{}: no scenes here: not a scene folder (sparse/, transforms.json, cameras.json) and no scene folders or \
         RE10K camera files inside",
        dir.display()
    );
    Ok(())
}

fn load_list(list: &Path, text: &str, lists: &mut Vec<PathBuf>, out: &mut Vec<Scene>) -> Result<()> {
    let key = list.canonicalize().with_context(|| format!("cannot resolve {}", list.display()))?;
    ensure!(!lists.contains(&key), "{}: the list includes itself", list.display());
    lists.push(key);
    let base = list.parent().unwrap_or(Path::new("."));
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let path = base.join(line); // an absolute entry replaces the base
        load_input(&path, lists, out).with_context(|| format!("{}:{}: entry `{line}`", list.display(), i + 1))?;
    }
    lists.pop();
    Ok(())
}

/// Checks `scenes` before training; the error names the first problem and its file:
/// an empty dataset, a scene listed twice, fewer than `min_frames` frames, duplicate frame names, cameras that are
/// not finite / have non-positive focal lengths / are not rigid world-to-camera transforms, and images that are
/// missing, unreadable (header only: a full decode happens when training loads them) or of another size than
/// their camera.
pub fn validate(scenes: &[Scene], min_frames: usize) -> Result<()> {
    ensure!(!scenes.is_empty(), "the dataset has no scenes");
    let mut sources = HashSet::new();
    for s in scenes {
        let what = || format!("scene `{}` ({})", s.name, s.source.display());
        ensure!(sources.insert(&s.source), "{} is listed more than once", what());
        ensure!(
            s.frames.len() >= min_frames,
            "{} has {} frames; --views needs at least {min_frames} per scene (the most views a clip takes)",
            what(),
            s.frames.len()
        );
        let mut names = HashSet::new();
        for f in &s.frames {
            ensure!(names.insert(&f.name), "{}: two frames are named `{}`", what(), f.name);
            check_camera(f).with_context(|| format!("{}: frame `{}` ({})", what(), f.name, f.image.display()))?;
        }
    }
    // image headers last (I/O): in parallel, the frames of all scenes at once
    scenes.par_iter().flat_map(|s| s.frames.par_iter().map(move |f| (s, f))).try_for_each(|(s, f)| {
        let (w, h) = match image::image_dimensions(&f.image) {
            Ok(size) => size,
            Err(_) if !f.image.is_file() => {
                bail!("{}: missing image (frame `{}` of scene `{}`)", f.image.display(), f.name, s.name)
            }
            Err(e) => bail!("{}: unreadable image (frame `{}` of scene `{}`): {e}", f.image.display(), f.name, s.name),
        };
        ensure!(
            (w as usize, h as usize) == (f.width, f.height),
            "{}: the image is {w}x{h} but its camera (scene `{}`, {}) is for {}x{}",
            f.image.display(),
            s.name,
            s.source.display(),
            f.width,
            f.height
        );
        Ok(())
    })
}

fn check_camera(f: &Frame) -> Result<()> {
    ensure!(f.width > 0 && f.height > 0, "zero image size {}x{}", f.width, f.height);
    ensure!(f.k.iter().chain(f.w2c.iter()).all(|v| v.is_finite()), "the camera has non-finite values");
    let (fx, fy) = (f.k[(0, 0)], f.k[(1, 1)]);
    ensure!(fx > 0.0 && fy > 0.0, "focal lengths must be positive, got fx={fx} fy={fy}");
    ensure!(f.w2c.row(3).iter().eq([0.0, 0.0, 0.0, 1.0].iter()), "the last w2c row is not [0, 0, 0, 1]");
    // a rotation, not a scaled or mirrored one: the renderer and the pose losses assume rigid cameras
    let r = f.w2c.fixed_view::<3, 3>(0, 0);
    let err = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    ensure!(
        err < 1e-4 && r.determinant() > 0.0,
        "w2c is not a rigid transform (|RᵀR - I| = {err:.1e}, det R = {:.3})",
        r.determinant()
    );
    Ok(())
}
