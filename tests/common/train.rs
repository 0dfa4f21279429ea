//! Shared setup of the fine-tuning tests: temporary folders, a small synthetic walk and the small run's settings.

use std::path::{Path, PathBuf};

use candle_core::Device;
use nodrift3r::data::synthetic::{generate, CameraPath, SyntheticSpec};
use nodrift3r::train::finetune::{FinetuneConfig, Freeze, RendererChoice, ViewCount};
use nodrift3r::train::losses::LossWeights;
use nodrift3r::lpips::Net;
use nodrift3r::train::viewpoints::ViewpointSchedule;

use super::fixture_dir;

/// A fresh temporary folder `nodrift3r-<prefix>-<name>-<pid>`.
pub fn temp(prefix: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nodrift3r-{prefix}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 56x42 room scene (`dir/scene`) of `frames` frames along `path`.
pub fn synthetic_scene(dir: &Path, frames: usize, path: CameraPath, seed: u64) -> PathBuf {
    let spec = SyntheticSpec {
        frames,
        width: 56,
        height: 42,
        path,
        fov_deg: 70.0,
        texture: fixture_dir("examples/view_0.jpg"),
        resolution: 60,
        seed,
    };
    let out = dir.join("scene");
    generate(&spec, &out).unwrap();
    out
}

/// The forward walk most fine-tuning tests use.
pub fn walk(dir: &Path, frames: usize) -> PathBuf {
    synthetic_scene(dir, frames, CameraPath::Forward, 3)
}

/// A small run: the tiny any-view fixture (made an RGC model under OUT/init), 2 context views and a target, no
/// LPIPS (its VGG dominates a tiny model's step), the CPU rasterizer, no curriculum, g_max 3.
pub fn small_config(out: &Path, data: &Path, steps: usize) -> FinetuneConfig {
    FinetuneConfig {
        model: fixture_dir("da3/swiglu").to_str().unwrap().to_string(),
        data: vec![data.to_path_buf()],
        out: out.to_path_buf(),
        steps,
        views: ViewCount { min: 2, max: 2 },
        targets: 1,
        res: 56,
        resize: "upper_bound_resize".parse().unwrap(),
        lr: 2e-3,
        backbone_lr_scale: 0.5,
        weight_decay: 0.0,
        warmup: 2,
        final_lr_factor: 0.1,
        clip_grad: Some(1.0),
        accumulate: 1,
        freeze: Freeze::None,
        weights: LossWeights { lpips: 0.0, ..Default::default() },
        lpips_net: Net::Vgg,
        schedule: ViewpointSchedule { curriculum: false, g_max: 3, ..Default::default() },
        overlap_model: None,
        save_every: 1000,
        keep_checkpoints: 2,
        val_every: 0,
        renderer: RendererChoice::Cpu,
        render_adapter: None,
        sh_degree: 0,
        seed: 5,
        resume: false,
        device: Device::Cpu,
    }
}
