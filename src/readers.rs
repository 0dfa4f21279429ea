//! Every reader of a file a user hands us, reachable from bytes by target name: the fuzz campaign (`fuzz/`,
//! `scripts/fuzz.sh`) runs each target on mutated files, and `tests/fuzz_regressions.rs` replays the seed
//! corpora and every file that once crashed a reader. A hostile file must give `Err`: never a panic, a hang,
//! or an allocation the file's own size does not justify.
//!
//! Readers that find images next to the file get a fixed 64x48 image here, so everything after the lookup
//! (intrinsics scaling, poses) is exercised too.

use anyhow::{bail, Result};
use candle_core::{DType, Device};
use candle_nn::var_builder::SimpleBackend;
use std::path::{Path, PathBuf};

use crate::config::ModelConfig;
use crate::data::formats::{colmap, nerfstudio, re10k};
use crate::export::cameras::parse_cameras;
use crate::weights::StrictSafetensors;

/// The target names (also the folder names of `fuzz/corpus/` and `fixtures/fuzz/`).
pub const TARGETS: &[&str] =
    &["ply", "cameras_json", "config_json", "safetensors", "colmap_txt", "colmap_bin", "transforms_json", "re10k", "probe"];

/// A COLMAP target's input holds `cameras` SEPARATOR `images` (without the separator: cameras only).
pub const COLMAP_SEPARATOR: &[u8] = b"\n%%images%%\n";

/// The image size the image-finding readers are handed.
const IMAGE_SIZE: (usize, usize) = (64, 48);

/// Runs target `target` on `data`.
pub fn read(target: &str, data: &[u8]) -> Result<()> {
    match target {
        "ply" => splat_wgpu::ply::parse_ply(data, "fuzz.ply").map(drop),
        "cameras_json" => parse_cameras(data, "cameras.json").map(drop),
        "config_json" => ModelConfig::from_bytes(data, "config.json").map(drop),
        "safetensors" => safetensors(data),
        "colmap_txt" => colmap_model(data, false),
        "colmap_bin" => colmap_model(data, true),
        "transforms_json" => {
            nerfstudio::parse(data, "transforms.json")?.frames(|p| Ok((PathBuf::from(p), IMAGE_SIZE))).map(drop)
        }
        "re10k" => {
            let text = std::str::from_utf8(data)?;
            re10k::is_re10k(text);
            re10k::parse(text, "scene.txt")?.iter().for_each(|r| drop(r.frame(PathBuf::from(&r.stamp), IMAGE_SIZE)));
            Ok(())
        }
        // ffprobe's JSON about a video, then the frame plans a reconstruction makes from it
        "probe" => {
            use crate::inputs::video::{parse_probe, Plan, Sampling};
            let info = parse_probe(std::str::from_utf8(data)?)?;
            for sampling in [Sampling::Fps(1.0), Sampling::MaxFrames(32), Sampling::MaxFrames(usize::MAX)] {
                if let Ok(plan) = Plan::new(&info, sampling) {
                    drop(plan.indices());
                }
            }
            Ok(())
        }
        other => bail!("unknown fuzz target `{other}` (one of {})", TARGETS.join(", ")),
    }
}

/// Opens the file as the strict loader does and loads every tensor as f32 (each through the strict
/// shape check), as a model load would.
fn safetensors(data: &[u8]) -> Result<()> {
    let st = StrictSafetensors::from_bytes(data.to_vec(), "model.safetensors")?;
    for (name, shape) in st.inventory() {
        st.get(shape.into(), &name, candle_nn::Init::Const(0.0), DType::F32, &Device::Cpu)?;
    }
    Ok(())
}

fn colmap_model(data: &[u8], binary: bool) -> Result<()> {
    let at = data.windows(COLMAP_SEPARATOR.len()).position(|w| w == COLMAP_SEPARATOR);
    let (cameras, images) = match at {
        Some(i) => (&data[..i], &data[i + COLMAP_SEPARATOR.len()..]),
        None => (data, &data[..0]),
    };
    colmap::parse_model(Path::new("sparse/0"), binary, cameras, images)?.frames(Path::new("scene")).map(drop)
}
