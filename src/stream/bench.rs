//! `nodrift3r bench --stream SCENE`: stitching measured against exact truth. The scene's ground truth is replayed
//! behind the network's interface ([`ReplayChunks`]: every chunk in a random similarity frame of its own, with
//! camera noise and an optional slow drift inside each chunk), streamed without and with loop closure, and, for
//! reference, as a single pass (one request over the whole sequence, so the drift grows along all of it). Each
//! trajectory is compared with the truth: ATE after a Sim(3) alignment (in the truth's units), RPE between
//! consecutive frames, and the all-pairs pose AUC@30.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use nalgebra::{Matrix4, Vector3};
use plotters::prelude::*;
use serde_json::{json, Value};

use super::descriptors::FrameDescriptors;
use super::plan::ChunkShape;
use super::source::{ChunkSource, ReplayChunks, ReplayFaults};
use super::stitch::{stream, StreamOptions, StreamResult};
use crate::geometry::rotation::{affine_inverse, to_homogeneous};
use crate::atomic_file::write_atomically;
use crate::eval::pose_metrics::{all_pairs_auc, ate, camera_centre};
use crate::geometry::umeyama::umeyama_alignment;

/// One trajectory's errors against the truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrajectoryErrors {
    /// RMSE of the camera centres after the Sim(3) alignment, truth units
    pub ate: f64,
    /// mean rotation error of consecutive relative poses, degrees
    pub rpe_rot_deg: f64,
    /// mean translation error of consecutive relative poses (prediction scaled by the alignment), truth units
    pub rpe_trans: f64,
    pub auc30: f64,
}

/// Errors of the w2c trajectory `pred` against `truth`.
pub fn trajectory_errors(pred: &[Matrix4<f64>], truth: &[Matrix4<f64>]) -> Result<TrajectoryErrors> {
    ensure!(pred.len() == truth.len() && pred.len() >= 3, "trajectories of {} and {} frames (need at least 3)", pred.len(), truth.len());
    let a = ate(pred, truth)?;
    let (pc, tc): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = pred.iter().zip(truth).map(|(p, t)| (camera_centre(p), camera_centre(t))).unzip();
    let sim = umeyama_alignment(&pc, &tc)?;
    let (mut rot, mut trans) = (0.0, 0.0);
    for i in 1..pred.len() {
        // relative motion i-1 -> i in the camera frame of i-1: w2c_i · c2w_{i-1}
        let rel = |m: &[Matrix4<f64>]| m[i] * affine_inverse(&m[i - 1]);
        let (rp, rt) = (rel(pred), rel(truth));
        let dr = rp.fixed_view::<3, 3>(0, 0) * rt.fixed_view::<3, 3>(0, 0).transpose();
        rot += (((dr.trace() - 1.0) / 2.0).clamp(-1.0, 1.0)).acos().to_degrees();
        trans += (rp.fixed_view::<3, 1>(0, 3) * sim.scale - rt.fixed_view::<3, 1>(0, 3)).norm();
    }
    let n = (pred.len() - 1) as f64;
    Ok(TrajectoryErrors { ate: a.rmse, rpe_rot_deg: rot / n, rpe_trans: trans / n, auc30: all_pairs_auc(pred, truth, &[30])?[0] })
}

/// What `bench --stream` runs.
pub struct StreamBenchOptions {
    pub faults: ReplayFaults,
    pub shape: ChunkShape,
    pub seed: u64,
    /// the single pass is replayed only up to this many frames
    pub single_pass_max: usize,
    pub loop_closure: bool,
    pub plot: PathBuf,
}

/// The benchmark's figures.
pub struct StreamBench {
    pub frames: usize,
    pub chunks: usize,
    pub loops_found: usize,
    pub loops_accepted: usize,
    /// the loop-closed run's loops
    pub loops: Vec<super::stitch::LoopReport>,
    pub chunked: TrajectoryErrors,
    pub loop_closed: Option<TrajectoryErrors>,
    pub single_pass: Option<TrajectoryErrors>,
}

fn errors_json(e: &Option<TrajectoryErrors>, f: fn(&TrajectoryErrors) -> f64) -> Value {
    e.as_ref().map(f).filter(|v| v.is_finite()).map(Value::from).unwrap_or(Value::Null)
}

impl StreamBench {
    /// `{"frames", "chunks", "loops_accepted", "ate": {"chunked", "loop_closed", "single_pass"}, "rpe": {...},
    /// "auc@30": {...}}`, null where a mode was not run.
    pub fn to_json(&self) -> Value {
        let modes = |f: fn(&TrajectoryErrors) -> f64| {
            json!({
                "chunked": errors_json(&Some(self.chunked), f),
                "loop_closed": errors_json(&self.loop_closed, f),
                "single_pass": errors_json(&self.single_pass, f),
            })
        };
        json!({
            "frames": self.frames,
            "chunks": self.chunks,
            "loops_found": self.loops_found,
            "loops_accepted": self.loops_accepted,
            "ate": modes(|e| e.ate),
            "rpe": {"rotation_deg": modes(|e| e.rpe_rot_deg), "translation": modes(|e| e.rpe_trans)},
            "auc@30": modes(|e| e.auc30),
        })
    }

    /// The printed table.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{} frames, {} chunks, loops found {} / accepted {}\n{:14} {:>10} {:>12} {:>12} {:>8}\n",
            self.frames, self.chunks, self.loops_found, self.loops_accepted, "mode", "ATE", "RPE (deg)", "RPE (trans)", "AUC@30"
        );
        for (name, e) in [("single pass", self.single_pass), ("chunked", Some(self.chunked)), ("loop-closed", self.loop_closed)] {
            match e {
                Some(e) => out += &format!("{name:14} {:>10.4} {:>12.4} {:>12.4} {:>8.4}\n", e.ate, e.rpe_rot_deg, e.rpe_trans, e.auc30),
                None => out += &format!("{name:14} {:>10} {:>12} {:>12} {:>8}\n", "-", "-", "-", "-"),
            }
        }
        out
    }
}

/// Runs the benchmark on the replayed `frames` (a posed scene), stitching in `work`.
pub fn bench_stream(replay: &ReplayChunks, work: &Path, opts: &StreamBenchOptions, descriptors: Option<&dyn FrameDescriptors>) -> Result<StreamBench> {
    let n = replay.frames();
    let names: Vec<String> = replay.frames.iter().map(|f| f.name.clone()).collect();
    let truth: Vec<Matrix4<f64>> = replay.frames.iter().map(|f| f.w2c).collect();
    let base = StreamOptions { shape: opts.shape, loops: None, ..Default::default() };
    let id = json!({"chunk": opts.shape.chunk, "overlap": opts.shape.overlap});
    let mut quiet = |_: &str, _: usize, _: usize| {};
    let inputs = json!(replay.frames.iter().map(|f| f.image.display().to_string()).collect::<Vec<_>>());
    let chunked = stream(replay, &names, work, inputs.clone(), id.clone(), &base, None, &mut quiet)?;
    let closed = if opts.loop_closure {
        let with_loops = StreamOptions { loops: Some(Default::default()), ..base.clone() };
        let d = descriptors.context("loop closure needs the DINOv2 descriptors")?;
        Some(stream(replay, &names, work, inputs, id, &with_loops, Some(d), &mut quiet)?)
    } else {
        None
    };
    let single = if n <= opts.single_pass_max {
        let p = replay.predict(&(0..n).collect::<Vec<_>>())?;
        Some(p.extrinsics.unwrap().iter().map(to_homogeneous).collect::<Vec<_>>())
    } else {
        None
    };
    let chunked_w2c = chunked.world_w2c(&chunked.chained);
    let closed_w2c = closed.as_ref().filter(|r| r.closed.is_some()).map(|r| r.world_w2c(r.transforms()));
    plot_trajectories(&truth, &chunked_w2c, closed_w2c.as_deref(), &opts.plot)?;
    let loops = closed.as_ref().map(|r: &StreamResult| &r.loops);
    Ok(StreamBench {
        frames: n,
        chunks: chunked.chunks.len(),
        loops_found: loops.map(|l| l.len()).unwrap_or(0),
        loops_accepted: loops.map(|l| l.iter().filter(|l| l.rejected.is_none()).count()).unwrap_or(0),
        loops: loops.cloned().unwrap_or_default(),
        chunked: trajectory_errors(&chunked_w2c, &truth)?,
        loop_closed: match &closed {
            Some(r) => Some(trajectory_errors(&closed_w2c.clone().unwrap_or_else(|| r.world_w2c(&r.chained)), &truth)?),
            None => None,
        },
        single_pass: single.map(|s| trajectory_errors(&s, &truth)).transpose()?,
    })
}

/// The top-down view (x, z) of the camera centres: truth, chunked and loop-closed, each Sim(3)-aligned to the truth.
pub fn plot_trajectories(truth: &[Matrix4<f64>], chunked: &[Matrix4<f64>], closed: Option<&[Matrix4<f64>]>, path: &Path) -> Result<()> {
    crate::train::report::register_fonts();
    let centres = |m: &[Matrix4<f64>]| m.iter().map(camera_centre).collect::<Vec<_>>();
    let gt = centres(truth);
    let aligned = |m: &[Matrix4<f64>]| -> Result<Vec<Vector3<f64>>> {
        let c = centres(m);
        let s = umeyama_alignment(&c, &gt)?;
        Ok(c.iter().map(|p| s.rotation * p * s.scale + s.translation).collect())
    };
    let mut series = vec![("truth", gt.clone(), RGBColor(0, 0, 0)), ("chunked", aligned(chunked)?, RGBColor(214, 39, 40))];
    if let Some(c) = closed {
        series.push(("loop-closed", aligned(c)?, RGBColor(31, 119, 180)));
    }
    let all: Vec<&Vector3<f64>> = series.iter().flat_map(|s| s.1.iter()).collect();
    let (x0, x1) = (all.iter().map(|p| p.x).fold(f64::INFINITY, f64::min), all.iter().map(|p| p.x).fold(f64::NEG_INFINITY, f64::max));
    let (z0, z1) = (all.iter().map(|p| p.z).fold(f64::INFINITY, f64::min), all.iter().map(|p| p.z).fold(f64::NEG_INFINITY, f64::max));
    let pad = 0.05 * (x1 - x0).max(z1 - z0).max(1e-6);
    let (w, h) = (800u32, 800u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("camera centres, top-down (x, z)", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(x0 - pad..x1 + pad, z0 - pad..z1 + pad)?;
        chart.configure_mesh().x_desc("x").y_desc("z").draw()?;
        for (label, pts, colour) in series {
            chart
                .draw_series(LineSeries::new(pts.iter().map(|p| (p.x, p.z)), colour.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2)));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
        root.present()?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    write_atomically(path, |tmp| Ok(img.save_with_format(tmp, image::ImageFormat::Png)?))
}
