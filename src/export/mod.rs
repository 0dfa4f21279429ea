//! Writers for the reconstruction outputs. Every file is written to a temporary name beside its
//! destination and renamed into place, so a failure never leaves a half-written output.

pub mod cameras;
pub mod gaussians;
pub mod glb;
pub mod npz;
pub mod points;
pub mod posed_scene;
pub mod scene_files;
pub mod splat;
pub mod spz;
pub mod tracks;

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// The temporary-name-then-rename writer every export goes through (it lives below `export`, in [`crate::atomic_file`],
/// because the model and training checkpoints use it too).
pub use crate::atomic_file::{temp_path, write_atomically};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    Npz,
    Cameras,
    Points,
    Gaussians,
    /// binary glTF of the points and camera frusta
    Glb,
    /// Niantic's compressed Gaussians
    Spz,
    /// antimatter15's 32-byte Gaussians
    Splat,
    /// `colmap/`: images + `sparse/0` for COLMAP-reading trainers
    Colmap,
    /// `transforms/`: images + nerfstudio `transforms.json` + init point cloud
    Transforms,
    /// `depth/<view>.npy`: each view's depth map, float32 [H, W], in the world frame's units
    Depth,
}

/// What `--export` takes (its help and its error message).
pub const FORMAT_NAMES: &str = "npz | cameras | points | gs_ply | glb | spz | splat | colmap | transforms | depth";

/// Options of the exports beyond the format list.
#[derive(Debug, Clone, Copy, Default)]
pub struct ExportOptions {
    /// seeds the point subsampling
    pub seed: u64,
    /// also write the COLMAP model as text (`cameras.txt`, ...) beside the binary files
    pub colmap_text: bool,
}

impl ExportFormat {
    /// Formats made from the Gaussian head's output (the network must be asked for it).
    pub fn needs_gaussians(self) -> bool {
        matches!(self, Self::Gaussians | Self::Spz | Self::Splat)
    }

    /// The name `--export` takes.
    pub fn name(self) -> &'static str {
        match self {
            Self::Npz => "npz",
            Self::Cameras => "cameras",
            Self::Points => "points",
            Self::Gaussians => "gs_ply",
            Self::Glb => "glb",
            Self::Spz => "spz",
            Self::Splat => "splat",
            Self::Colmap => "colmap",
            Self::Transforms => "transforms",
            Self::Depth => "depth",
        }
    }
}

impl std::str::FromStr for ExportFormat {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.trim() {
            "npz" => Self::Npz,
            "cameras" => Self::Cameras,
            "points" => Self::Points,
            "gs_ply" | "gaussians" => Self::Gaussians,
            "glb" => Self::Glb,
            "spz" => Self::Spz,
            "splat" => Self::Splat,
            "colmap" => Self::Colmap,
            "transforms" => Self::Transforms,
            "depth" => Self::Depth,
            other => anyhow::bail!("unknown export format `{other}` ({FORMAT_NAMES})"),
        })
    }
}

/// Parses a comma list such as `npz,cameras`.
pub fn parse_formats(list: &str) -> Result<Vec<ExportFormat>> {
    let mut out = Vec::new();
    for item in list.split(',').filter(|s| !s.trim().is_empty()) {
        let f: ExportFormat = item.parse()?;
        if !out.contains(&f) {
            out.push(f);
        }
    }
    anyhow::ensure!(!out.is_empty(), "--export needs at least one format");
    Ok(out)
}

/// `depth/<name>.npy` for a view's depth map `depth` ([H, W] values, row-major), written atomically; `scale`
/// multiplies it (a streamed chunk's similarity scale).
pub fn depth_npy(dir: &Path, name: &str, depth: &[f32], height: usize, width: usize, scale: f64) -> Result<PathBuf> {
    let values: Vec<f32> = depth.iter().map(|d| (*d as f64 * scale) as f32).collect();
    let t = candle_core::Tensor::from_vec(values, (height, width), &candle_core::Device::Cpu)?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join(format!("{name}.npy"));
    write_atomically(&path, |tmp| Ok(t.write_npy(tmp)?))?;
    Ok(path)
}
