//! `--export colmap` for a streamed run: one PINHOLE camera and image per frame (the final, loop-closed cameras of
//! `cameras.json`), and a sparse cloud with multi-view tracks, gathered chunk by chunk so that only one chunk's
//! depth is in memory at a time.
//!
//! Per chunk, the points come from the frames it owns (as the merged cloud's do, so overlaps are not doubled): the
//! confident pixels (the single-pass export's threshold, over the chunk's confidences), lifted with the frame's final
//! camera and the chunk's depth times its similarity scale, subsampled to the chunk's share of
//! [`INIT_MAX_POINTS`] (its owned frames over all frames, seeded by the run's seed and the chunk). Their tracks are
//! checked against every frame of the same chunk — owned or shared with a neighbour — with that chunk's own depth of
//! the frame ([`multiview_tracks`], [`TRACK_REL_TOL`], bilinear), so a point gains the observations of the frames
//! around it. Views further away (a place revisited after a loop) are not searched: their depth lives in another
//! chunk's file. As in the single-pass export, points that no second view confirms are left out
//! ([`MIN_TRACK_LENGTH`]), and every observation is the point's projection into the written camera.
//!
//! Memory: the kept points and their tracks, bounded by [`INIT_MAX_POINTS`] whatever the sequence length.

use std::ops::Range;

use anyhow::Result;
use nalgebra::{Matrix3, Matrix3x4};

use crate::export::cameras::CameraRecord;
use crate::export::points::{conf_threshold, subsample, PointsOptions};
use crate::export::posed_scene::{image_name, INIT_MAX_POINTS, MIN_TRACK_LENGTH};
use crate::export::scene_files::{FileBytes, SparseModel, SparsePoint};
use crate::export::tracks::{multiview_tracks, ViewGeometry, TRACK_REL_TOL};
use crate::geometry::extrinsics::depth_to_world_points;
use crate::prediction::Prediction;

/// The sparse model of a streamed run, filled one chunk at a time.
pub struct StreamedSparseModel {
    seed: u64,
    frames: usize,
    points: Vec<SparsePoint>,
}

impl StreamedSparseModel {
    /// An empty model for a sequence of `frames` frames.
    pub fn new(frames: usize, seed: u64) -> Self {
        Self { seed, frames, points: Vec::new() }
    }

    /// Adds chunk `index`'s points: `pred` holds the chunk's frames `range` (sequence indices), `owned` the positions
    /// in the chunk of the frames it owns, `cameras` every frame's final camera, `scale` the chunk's similarity scale.
    pub fn add_chunk(&mut self, index: usize, pred: &Prediction, range: Range<usize>, owned: &[usize], cameras: &[CameraRecord], scale: f64) -> Result<()> {
        let (h, w) = (pred.height, pred.width);
        let n = h * w;
        let conf = pred.conf.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
        let options = PointsOptions { seed: self.seed, max_points: INIT_MAX_POINTS, ..Default::default() };
        let thr = conf_threshold(&conf, &options);
        // the chunk's depth in world units, NaN where the confidence fails the threshold (never confirms)
        let depth: Vec<f32> = pred
            .depth
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?
            .iter()
            .zip(&conf)
            .map(|(&d, &c)| if c as f64 >= thr && d.is_finite() && d > 0.0 { (d as f64 * scale) as f32 } else { f32::NAN })
            .collect();
        let geometry: Vec<(Matrix3x4<f64>, Matrix3<f64>)> = range.clone().map(|f| cameras[f].geometry()).collect();
        let views: Vec<ViewGeometry> = geometry
            .iter()
            .zip(depth.chunks_exact(n))
            .map(|(&(w2c, k), d)| ViewGeometry { w2c, k, width: w, height: h, depth: d })
            .collect();
        let (mut xyz, mut rgb, mut origin) = (Vec::new(), Vec::new(), Vec::new());
        for &j in owned {
            let d = &depth[j * n..(j + 1) * n];
            let (w2c, k) = &geometry[j];
            let world = depth_to_world_points(d, w2c, k, h, w)?;
            let image = pred.images[j].as_raw();
            for (p, point) in world.into_iter().enumerate() {
                if d[p].is_finite() && point.iter().all(|v| v.is_finite()) {
                    xyz.push(point);
                    rgb.push([image[3 * p], image[3 * p + 1], image[3 * p + 2]]);
                    origin.push((j, p));
                }
            }
        }
        let budget = (INIT_MAX_POINTS * owned.len()).div_ceil(self.frames.max(1));
        if let Some(keep) = subsample(xyz.len(), budget, self.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)) {
            xyz = keep.iter().map(|&i| xyz[i]).collect();
            rgb = keep.iter().map(|&i| rgb[i]).collect();
            origin = keep.iter().map(|&i| origin[i]).collect();
        }
        let tracks = multiview_tracks(&xyz, &origin, &views, TRACK_REL_TOL)?;
        let min_track = MIN_TRACK_LENGTH.min(self.frames);
        for ((p, c), track) in xyz.into_iter().zip(rgb).zip(tracks) {
            if track.len() >= min_track {
                let track = track.into_iter().map(|(v, px)| (range.start + v, px)).collect();
                self.points.push(SparsePoint { xyz: p.map(f64::from), rgb: c, track });
            }
        }
        Ok(())
    }

    /// `sparse/0`'s files (binary, plus text when `text`) over every frame's camera.
    pub fn files(self, cameras: &[CameraRecord], text: bool) -> Result<Vec<FileBytes>> {
        anyhow::ensure!(cameras.len() == self.frames, "{} cameras for a model of {} frames", cameras.len(), self.frames);
        SparseModel { cameras, image_names: cameras.iter().map(image_name).collect(), points: self.points }.files(text)
    }
}
