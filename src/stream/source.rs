//! Where a chunk's prediction comes from, behind one interface ([`ChunkSource`]): the network on the chunk's
//! frames ([`NetworkChunks`]), or a replay of the ground truth ([`ReplayChunks`]) with the faults of a real
//! prediction made controllable: every chunk in a random similarity frame of its own, noise on every camera, and a
//! slow rotation drift inside each chunk. The stitching code cannot tell the two apart, so its accuracy can be
//! measured against exact truth.

use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Matrix3x4, Rotation3, Unit, Vector3};
use rand::{rngs::StdRng, Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use super::align::Sim3;
use crate::data::synthetic::exact_depth;
use crate::data::Frame;
use crate::eval::pose_metrics::camera_centre;
use crate::pipeline::{Engine, ReconstructOptions};
use crate::prediction::Prediction;

/// A source of per-chunk predictions. Each prediction is in a world frame of its own (the stitching aligns them);
/// it must carry cameras (w2c and pixel intrinsics), depth and confidence for every requested frame, in order.
pub trait ChunkSource {
    /// Identifies the source and everything that changes its output, for the run's manifest.
    fn id(&self) -> String;
    /// The prediction of `frames` (indices into the sequence, increasing).
    fn predict(&self, frames: &[usize]) -> Result<Prediction>;
    /// The sequence's length.
    fn frames(&self) -> usize;
    /// The image of each frame (for loop retrieval).
    fn image(&self, frame: usize) -> &std::path::Path;
}

/// The network, one forward pass per chunk.
pub struct NetworkChunks<'a> {
    pub engine: &'a Engine,
    pub paths: Vec<PathBuf>,
    pub names: Vec<String>,
    pub options: ReconstructOptions,
}

impl ChunkSource for NetworkChunks<'_> {
    fn id(&self) -> String {
        let o = &self.options;
        format!(
            "network {} at {} ({:?}, reference view {:?}, ray pose {}, gaussians {}, seed {})",
            self.engine.origin, o.process_res, o.method, o.strategy, o.use_ray_pose, o.infer_gs, o.seed
        )
    }

    fn predict(&self, frames: &[usize]) -> Result<Prediction> {
        let paths: Vec<PathBuf> = frames.iter().map(|&f| self.paths[f].clone()).collect();
        let names: Vec<String> = frames.iter().map(|&f| self.names[f].clone()).collect();
        let run = self.engine.reconstruct_views(&paths, &names, None, &self.options)?;
        ensure!(
            run.prediction.extrinsics.is_some() && run.prediction.intrinsics.is_some(),
            "the model {} predicts no cameras, so its chunks cannot be stitched: stream with an any-view model",
            self.engine.origin
        );
        Ok(run.prediction)
    }

    fn frames(&self) -> usize {
        self.paths.len()
    }

    fn image(&self, frame: usize) -> &std::path::Path {
        &self.paths[frame]
    }
}

/// The faults a [`ReplayChunks`] puts into the truth.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReplayFaults {
    /// standard deviation of a random rotation of every camera about its centre, in degrees
    pub noise_deg: f64,
    /// standard deviation of a random shift of every camera centre (per axis), in the truth's units
    pub noise_trans: f64,
    /// a rotation about the vertical through a chunk's first camera that grows by this many degrees per frame of
    /// the chunk (a prediction that bends along the chunk; stitching accumulates it into drift); a loop chunk's two
    /// runs of frames bend each from its own start
    pub drift_deg: f64,
}

/// The ground truth of a posed scene behind the network's interface. Depth is the scene's exact depth (the
/// synthetic room's closed form), confidence 1, the cameras the true ones with [`ReplayFaults`] applied, and each
/// prediction in its own random similarity frame (seeded by the request, so a rerun replays the same chunk).
pub struct ReplayChunks {
    pub frames: Vec<Frame>,
    pub faults: ReplayFaults,
    pub seed: u64,
}

impl ReplayChunks {
    /// The random similarity frame of the request starting at `first` with `len` frames.
    fn request_rng(&self, frames: &[usize]) -> StdRng {
        let (first, last) = (frames[0] as u64, *frames.last().unwrap() as u64);
        StdRng::seed_from_u64(self.seed ^ first.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (last << 32) ^ frames.len() as u64)
    }
}

fn random_rotation(rng: &mut StdRng, sigma_deg: f64) -> Matrix3<f64> {
    if sigma_deg == 0.0 {
        return Matrix3::identity();
    }
    let v = Vector3::from_fn(|_, _| StandardNormal.sample(rng)) * sigma_deg.to_radians();
    *Rotation3::new(v).matrix()
}

fn w2c_of(c2w_rotation: &Matrix3<f64>, centre: &Vector3<f64>) -> Matrix3x4<f64> {
    let r = c2w_rotation.transpose();
    let mut out = Matrix3x4::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-r * centre));
    out
}

impl ChunkSource for ReplayChunks {
    fn id(&self) -> String {
        let f = &self.faults;
        format!("replay of the truth (noise {}° {}, drift {}°/frame, seed {})", f.noise_deg, f.noise_trans, f.drift_deg, self.seed)
    }

    fn predict(&self, frames: &[usize]) -> Result<Prediction> {
        ensure!(!frames.is_empty(), "no frames to predict");
        let mut rng = self.request_rng(frames);
        let frame = Sim3 {
            rotation: random_rotation(&mut rng, 60.0),
            translation: Vector3::from_fn(|_, _| rng.random_range(-3.0..3.0)),
            scale: rng.random_range(0.5..2.0),
        };
        let up = Unit::new_normalize(Vector3::new(0.0, 1.0, 0.0));
        let (w, h) = (self.frames[frames[0]].width, self.frames[frames[0]].height);
        let (mut depth, mut extrinsics, mut images) = (Vec::new(), Vec::new(), Vec::new());
        // the bend restarts at each contiguous run of frames (a loop chunk holds two), about that run's first camera
        let (mut run_start, mut first_centre) = (0, Vector3::zeros());
        for (j, &f) in frames.iter().enumerate() {
            let truth = &self.frames[f];
            if j == 0 || f != frames[j - 1] + 1 {
                run_start = j;
                first_centre = camera_centre(&truth.w2c);
            }
            let j = j - run_start;
            ensure!(truth.width == w && truth.height == h, "frame `{}` is {}x{}, the others {w}x{h}", truth.name, truth.width, truth.height);
            let w2c = truth.w2c.fixed_view::<3, 4>(0, 0).into_owned();
            let (mut rotation, mut centre) = (w2c.fixed_view::<3, 3>(0, 0).transpose(), camera_centre(&truth.w2c));
            // the chunk bends: a rotation about the vertical through its first camera, growing along the chunk
            let bend = *Rotation3::from_axis_angle(&up, (self.faults.drift_deg * j as f64).to_radians()).matrix();
            centre = first_centre + bend * (centre - first_centre);
            rotation = bend * rotation;
            rotation = random_rotation(&mut rng, self.faults.noise_deg) * rotation;
            centre += Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng)) * self.faults.noise_trans;
            // then the whole chunk in its own similarity frame: x -> s·R·x + t
            let (rotation, centre) = (frame.rotation * rotation, frame.apply(&centre));
            extrinsics.push(w2c_of(&rotation, &centre));
            let k = &truth.k;
            let d = exact_depth(&truth.w2c, k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)], w, h);
            depth.extend(d.iter().map(|v| (*v as f64 * frame.scale) as f32));
            images.push(image::open(&truth.image).with_context(|| format!("cannot read {}", truth.image.display()))?.to_rgb8());
        }
        let n = frames.len();
        Ok(Prediction {
            names: frames.iter().map(|&f| self.frames[f].name.clone()).collect(),
            height: h,
            width: w,
            images,
            depth: Tensor::from_vec(depth, (n, h, w), &Device::Cpu)?,
            conf: Tensor::ones((n, h, w), DType::F32, &Device::Cpu)?,
            ray: None,
            ray_conf: None,
            sky: None,
            extrinsics: Some(extrinsics),
            intrinsics: Some(frames.iter().map(|&f| self.frames[f].k).collect()),
            gaussians: None,
            reference_view: 0,
            is_metric: false,
        })
    }

    fn frames(&self) -> usize {
        self.frames.len()
    }

    fn image(&self, frame: usize) -> &std::path::Path {
        &self.frames[frame].image
    }
}
