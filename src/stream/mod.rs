//! Long sequences: `reconstruct` in overlapping chunks, aligned, loop-closed, with memory bounded by the chunk.
//!
//! - [`plan`]: which frames each chunk holds and which chunk owns each frame
//! - [`source`]: a chunk's prediction — the network, or a replay of the ground truth with controlled faults
//! - [`store`]: the work folder (manifest + one file per finished chunk), so a rerun resumes
//! - [`align`]: the robust similarity between two chunks' points of their shared frames
//! - [`retrieval`], [`descriptors`]: loop candidates from DINOv2 descriptors
//! - [`pose_graph`]: the Sim(3) pose graph over chunks that loop links close
//! - [`stitch`]: the run itself; [`merge`], [`outputs`], [`colmap`]: the sequence-wide files
//! - [`bench`]: `bench --stream`, stitching measured against exact truth
//! - [`predictor`]: a streamed reconstruction behind `eval`'s prediction interface (`eval --chunk`)

pub mod align;
pub mod bench;
pub mod colmap;
pub mod descriptors;
pub mod merge;
pub mod outputs;
pub mod plan;
pub mod pose_graph;
pub mod predictor;
pub mod retrieval;
pub mod source;
pub mod stitch;
pub mod store;

/// Seeded normal and uniform numbers for the stream modules' tests.
#[cfg(test)]
pub(crate) mod test_rng {
    use nalgebra::Vector3;
    use rand::{rngs::StdRng, Rng, SeedableRng};
    use rand_distr::StandardNormal;

    pub struct TestRng(StdRng);

    impl TestRng {
        pub fn new(seed: u64) -> Self {
            Self(StdRng::seed_from_u64(seed))
        }
        pub fn uniform(&mut self) -> f64 {
            self.0.random::<f64>()
        }
        pub fn normal(&mut self) -> f64 {
            self.0.sample(StandardNormal)
        }
        pub fn vec3(&mut self, sigma: f64) -> Vector3<f64> {
            Vector3::new(self.normal(), self.normal(), self.normal()) * sigma
        }
        pub fn box3(&mut self, half: f64) -> Vector3<f64> {
            Vector3::new(self.uniform(), self.uniform(), self.uniform()).map(|u| (2.0 * u - 1.0) * half)
        }
        pub fn vec7(&mut self, sigma: f64) -> super::align::Vector7 {
            super::align::Vector7::from_fn(|_, _| self.normal() * sigma)
        }
    }
}

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Result};

use self::align::AlignMode;
use self::descriptors::{Dinov2Descriptors, FrameDescriptors};
use self::outputs::{write_outputs, StreamOutputs};
use self::plan::ChunkShape;
use self::retrieval::Descriptor;
use self::source::{ChunkSource, NetworkChunks};
use self::stitch::{stream, LoopOptions, StreamOptions, StreamResult};
use self::store::ChunkStore;
use crate::export::{ExportFormat, ExportOptions};
use crate::model::dinov2::{resolve_dinov2, Dinov2};
use crate::pipeline::{Engine, ReconstructOptions};

/// What a streamed `reconstruct` was asked for.
#[derive(Clone, Debug)]
pub struct StreamRequest {
    pub shape: ChunkShape,
    pub loop_closure: bool,
    pub descriptor: Descriptor,
    pub max_points: usize,
    /// the COLMAP export's seed and text switch
    pub export: ExportOptions,
}

/// The exports a streamed run writes; the others are refused with the list.
pub fn stream_outputs(formats: &[ExportFormat], max_points: usize, export: ExportOptions) -> Result<StreamOutputs> {
    let unsupported: Vec<&str> = formats
        .iter()
        .filter(|f| !matches!(f, ExportFormat::Cameras | ExportFormat::Points | ExportFormat::Gaussians | ExportFormat::Spz | ExportFormat::Splat | ExportFormat::Depth | ExportFormat::Transforms | ExportFormat::Colmap | ExportFormat::Glb))
        .map(|f| f.name())
        .collect();
    if !unsupported.is_empty() {
        bail!(
            "a streamed run writes cameras, points, gs_ply, spz, splat, glb, depth, colmap and transforms for the whole sequence; drop {} \
             from --export (npz holds every view's arrays in one file; `depth`, `points` and `cameras` hold them per frame)",
            unsupported.join(", ")
        );
    }
    Ok(StreamOutputs {
        cameras: formats.contains(&ExportFormat::Cameras),
        points: formats.contains(&ExportFormat::Points),
        gaussians: formats.contains(&ExportFormat::Gaussians),
        spz: formats.contains(&ExportFormat::Spz),
        splat: formats.contains(&ExportFormat::Splat),
        depth: formats.contains(&ExportFormat::Depth),
        transforms: formats.contains(&ExportFormat::Transforms),
        colmap: formats.contains(&ExportFormat::Colmap),
        glb: formats.contains(&ExportFormat::Glb),
        max_points,
        export,
    })
}

/// Progress over chunks on stderr: a bar with frames/s and ETA on a terminal, one line per chunk otherwise.
fn progress_reporter(frames_per_chunk: usize) -> impl FnMut(&str, usize, usize) {
    let start = Instant::now();
    let mut bar: Option<indicatif::ProgressBar> = None;
    move |what: &str, done: usize, total: usize| {
        if !std::io::stderr().is_terminal() {
            let elapsed = start.elapsed().as_secs_f64();
            let rate = (done * frames_per_chunk) as f64 / elapsed.max(1e-9);
            let eta = elapsed / done as f64 * (total - done) as f64;
            eprintln!("{what} {done}/{total}: {rate:.2} frames/s, ETA {eta:.0}s");
            return;
        }
        let b = bar.get_or_insert_with(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} [{per_sec}, ETA {eta}]")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            b
        });
        b.set_message(what.to_string());
        b.set_length(total as u64);
        b.set_position(done as u64);
        if done == total {
            b.finish_and_clear();
            bar = None;
        }
    }
}

/// The one-paragraph summary of a streamed run.
pub fn summary(result: &StreamResult) -> String {
    let fitted: Vec<f64> = result.links.iter().filter(|l| l.method == "points").map(|l| l.median_residual).collect();
    let fallbacks = result.links.len() - fitted.len();
    let worst = fitted.iter().cloned().fold(f64::NAN, f64::max);
    let mean = fitted.iter().sum::<f64>() / fitted.len().max(1) as f64;
    let accepted = result.loops.iter().filter(|l| l.rejected.is_none()).count();
    format!(
        "streamed {} frames in {} chunks in {:.1}s: {} links fitted on points (median residual mean {mean:.4}, worst {worst:.4}), \
         {fallbacks} by the fallback; loops found {}, accepted {accepted}{}",
        result.owners.len(),
        result.chunks.len(),
        result.seconds,
        result.links.len() - fallbacks,
        result.loops.len(),
        if result.closed.is_some() { " (pose graph solved)" } else { "" }
    )
}

/// DINOv2-S descriptors, or why loop closure is off.
pub fn loop_descriptors(kind: Descriptor, device: &candle_core::Device) -> Result<Dinov2Descriptors> {
    let files = resolve_dinov2(None)?;
    Ok(Dinov2Descriptors { model: Dinov2::from_hf(&files, device)?, kind })
}

/// `reconstruct` of a sequence longer than one chunk: streams `paths` through the network into `out` (work folder
/// `out/stream/`, resumed when it holds the same run; `inputs` says what the frames were read from) and writes the
/// sequence-wide files.
pub fn reconstruct_streamed(
    engine: &Engine,
    paths: &[PathBuf],
    names: &[String],
    options: &ReconstructOptions,
    request: &StreamRequest,
    formats: &[ExportFormat],
    inputs: serde_json::Value,
    out: &Path,
) -> Result<(StreamResult, Vec<PathBuf>)> {
    let outputs = stream_outputs(formats, request.max_points, request.export)?;
    let source = NetworkChunks { engine, paths: paths.to_vec(), names: names.to_vec(), options: options.clone() };
    let mode = if engine.model.is_metric() { AlignMode::Se3 } else { AlignMode::Sim3 };
    let descriptors = match request.loop_closure {
        false => None,
        true => match loop_descriptors(request.descriptor, &engine.device) {
            Ok(d) => Some(d),
            Err(e) => {
                eprintln!("warning: loop closure is off: {e:#}");
                None
            }
        },
    };
    let opts = StreamOptions {
        shape: request.shape,
        mode,
        loops: request.loop_closure.then(LoopOptions::default),
        ..Default::default()
    };
    let id = serde_json::json!({"chunk": request.shape.chunk, "overlap": request.shape.overlap});
    let work = out.join("stream");
    eprintln!(
        "streaming {} frames in chunks of {} (overlap {}), {} alignment; chunk outputs in {}",
        source.frames(),
        request.shape.chunk,
        request.shape.overlap,
        if mode == AlignMode::Se3 { "SE(3)" } else { "Sim(3)" },
        work.display()
    );
    let mut progress = progress_reporter(request.shape.chunk - request.shape.overlap);
    let result = stream(&source, names, &work, inputs, id, &opts, descriptors.as_ref().map(|d| d as &dyn FrameDescriptors), &mut progress)?;
    let store = ChunkStore { dir: work };
    let written = write_outputs(&result, names, &store, out, &outputs)?;
    Ok((result, written))
}

/// What the frames of a run were read from, for its manifest: each input's absolute path, size and modification
/// time, and how a video was sampled (a rerun on a changed file or another sampling is another run).
pub fn describe_inputs(inputs: &[PathBuf], sampling: &str) -> serde_json::Value {
    let files: Vec<serde_json::Value> = inputs
        .iter()
        .map(|p| {
            let meta = std::fs::metadata(p).ok();
            let modified = meta.as_ref().and_then(|m| m.modified().ok()).and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map(|d| d.as_secs());
            serde_json::json!({
                "path": std::fs::canonicalize(p).unwrap_or_else(|_| p.clone()).display().to_string(),
                "bytes": meta.as_ref().filter(|m| m.is_file()).map(|m| m.len()),
                "modified": modified,
            })
        })
        .collect();
    serde_json::json!({"files": files, "video_sampling": sampling})
}
