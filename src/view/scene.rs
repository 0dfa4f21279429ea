//! What `view` serves from a reconstruction folder, found and checked before the server starts, so a bad folder
//! fails on the command line instead of in the browser.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

use crate::export::cameras::read_cameras;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneKind {
    /// `gaussians.ply` (INRIA 3DGS layout)
    Gaussians,
    /// `points.ply` (coloured points; drawn as small round splats)
    Points,
}

impl SceneKind {
    pub fn file_name(self) -> &'static str {
        match self {
            Self::Gaussians => "gaussians.ply",
            Self::Points => "points.ply",
        }
    }
    fn label(self) -> &'static str {
        match self {
            Self::Gaussians => "gaussians",
            Self::Points => "points",
        }
    }
}

#[derive(Debug, Clone)]
pub struct SceneFiles {
    pub dir: PathBuf,
    pub kind: SceneKind,
    /// Vertices in the scene file.
    pub count: usize,
    /// Whether OUT has a (valid) cameras.json.
    pub cameras: Option<usize>,
}

impl SceneFiles {
    /// Picks `gaussians.ply`, else `points.ply`, in `dir`, and validates it and `cameras.json` when present.
    pub fn discover(dir: &Path) -> Result<Self> {
        if !dir.exists() {
            bail!("{} does not exist (give the folder `reconstruct -o` wrote)", dir.display());
        }
        if !dir.is_dir() {
            bail!("{} is not a folder (give the folder `reconstruct -o` wrote, not a file in it)", dir.display());
        }
        let (kind, count) = if dir.join("gaussians.ply").is_file() {
            let p = dir.join("gaussians.ply");
            (SceneKind::Gaussians, splat_wgpu::ply::read_ply(&p)?.len())
        } else if dir.join("points.ply").is_file() {
            (SceneKind::Points, point_count(&dir.join("points.ply"))?)
        } else {
            bail!(
                "{} holds neither gaussians.ply nor points.ply (`reconstruct --export gs_ply` or `--export points` writes them)",
                dir.display()
            );
        };
        let cams = dir.join("cameras.json");
        let cameras = if cams.is_file() { Some(read_cameras(&cams)?.cameras.len()) } else { None };
        Ok(Self { dir: dir.to_path_buf(), kind, count, cameras })
    }

    /// The names under `/scene/` the server may read from OUT (an allow-list: nothing else is ever opened).
    pub fn served_names(&self) -> Vec<&'static str> {
        let mut names = vec![self.kind.file_name()];
        if self.cameras.is_some() {
            names.push("cameras.json");
        }
        names
    }

    /// `/scene.json`: tells the page which files to fetch.
    pub fn manifest(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": self.kind.label(),
            "scene": format!("scene/{}", self.kind.file_name()),
            "cameras": self.cameras.map(|_| "scene/cameras.json"),
            "count": self.count,
        })
    }
}

/// Vertex count of a coloured point cloud, from its header (the page reads the body); needs x, y, z.
fn point_count(path: &Path) -> Result<usize> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let end = bytes.windows(10).position(|w| w == b"end_header").with_context(|| format!("{}: not a PLY file", path.display()))?;
    let head = String::from_utf8_lossy(&bytes[..end]);
    if !head.starts_with("ply") {
        bail!("{}: does not start with `ply`", path.display());
    }
    let mut count = None;
    let mut in_vertex = false;
    let mut xyz = 0;
    for line in head.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["element", name, n] => {
                in_vertex = *name == "vertex";
                if in_vertex {
                    count = n.parse().ok();
                }
            }
            ["property", _, p] if in_vertex && ["x", "y", "z"].contains(p) => xyz += 1,
            _ => {}
        }
    }
    match count {
        Some(n) if xyz == 3 => Ok(n),
        _ => bail!("{}: needs a `vertex` element with x, y and z", path.display()),
    }
}
