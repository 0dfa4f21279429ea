//! nodrift3r: pose-free feed-forward 3D reconstruction (Depth Anything 3 on candle).
//!
//! Module map (mirrors the paper's boxes):
//! - `config`     — model presets and config.json parsing
//! - `weights`    — strict safetensors loading (local folder or hf-hub)
//! - `preprocess` — image loading and the reference's resize/crop/normalise pipeline
//! - `model`      — backbone (DINOv2 + cross-view attention), heads, camera enc/dec, Gaussian adapter
//! - `geometry`   — poses, quaternions, the ray->pose solver, depth->points
//! - `export`     — npz / cameras.json / ply writers
//! - `prediction_source` — where a prediction comes from: the network or a replay of the ground truth
//! - `stream`     — long sequences in overlapping chunks: alignment, loop closure, merged outputs
//! - `view`       — the local web viewer (`nodrift3r view`)
//! - `hugepages`  — the binary's allocator (large blocks on transparent huge pages)
pub mod atomic_file;
pub mod cli;
pub mod device;
pub mod model;
pub mod config;
pub mod weights;
pub mod geometry;
pub mod preprocess;
pub mod export;
pub mod inputs;
pub mod prediction;
pub mod prediction_source;
pub mod progress;
pub mod bench;
pub mod hugepages;
pub mod pipeline;
pub mod render;
pub mod lpips;
pub mod train;
pub mod data;
pub mod eval;
pub mod view;
pub mod stream;
pub mod readers;
