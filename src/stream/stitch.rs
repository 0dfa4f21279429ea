//! A long sequence reconstructed chunk by chunk (DA3-Streaming's recipe, from VGGT-Long):
//!
//! 1. **Chunks** ([`super::plan`]): each one forward pass of the source, written to the work folder as it
//!    finishes ([`super::store`]); a rerun resumes from the finished ones.
//! 2. **Alignment**: each chunk onto the one before by a similarity (SE(3) for metric models) fitted to the points
//!    of the frames they share, pixel by pixel, over the pixels confident in both ([`super::align`]). Chained from
//!    the first chunk, these place every chunk in one world frame.
//! 3. **Loop closure**: frames that look alike far apart in time ([`super::retrieval`] on DINOv2 descriptors) get a
//!    loop chunk of their own (±10 frames around both ends); aligned onto the two chunks that own the ends, it links
//!    them. A Sim(3) pose graph over the chunks ([`super::pose_graph`]) then spreads the loops' corrections.
//! 4. **Outputs**: every frame's camera from the chunk that owns it, and the merged points and Gaussians
//!    ([`super::merge`]), built in a second pass over the chunk files so that memory stays bounded by the chunk.

use std::ops::Range;
use std::path::Path;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};
use serde::Serialize;

use super::align::{confident_pairs, robust_align, AlignMode, IrlsOptions, Sim3};
use super::descriptors::FrameDescriptors;
use super::plan::{chunk_ranges, owners, shared, ChunkShape};
use super::pose_graph::{optimise, Edge, LmOptions, RobustKernel};
use super::retrieval::{centre_descriptors, find_loops, loop_chunk_frames, loop_window, LoopSearch};
use super::source::ChunkSource;
use super::store::{ChunkStore, Manifest};
use crate::geometry::extrinsics::depth_to_world_points;
use crate::geometry::rotation::{affine_inverse, to_homogeneous};
use crate::prediction::Prediction;

/// How a streamed run stitches its chunks.
#[derive(Clone, Debug)]
pub struct StreamOptions {
    pub shape: ChunkShape,
    pub mode: AlignMode,
    /// a pixel counts when its confidence in both chunks is above this × the lower of their median confidences
    pub conf_factor: f64,
    pub irls: IrlsOptions,
    /// at most this many pixel pairs per alignment (evenly strided): the fit's cost stays bounded
    pub max_pairs: usize,
    /// an alignment on fewer confident pixel pairs falls back to the shared frames' cameras
    pub min_pairs: usize,
    /// `None`: no loop closure
    pub loops: Option<LoopOptions>,
    /// the Cauchy scale of the loop edges in the pose graph (a loop whose residual ends beyond about 3x this is
    /// dropped as a false match)
    pub loop_kernel: f64,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            shape: ChunkShape::default(),
            mode: AlignMode::Sim3,
            conf_factor: 0.1,
            irls: IrlsOptions::default(),
            max_pairs: 200_000,
            min_pairs: 100,
            loops: Some(LoopOptions::default()),
            loop_kernel: 0.1,
        }
    }
}

#[derive(Clone, Debug)]
pub struct LoopOptions {
    pub search: LoopSearch,
    /// frames on either side of each loop end in its loop chunk
    pub half_window: usize,
}

impl Default for LoopOptions {
    fn default() -> Self {
        Self { search: LoopSearch::default(), half_window: 10 }
    }
}

/// How one chunk was placed onto another.
#[derive(Clone, Debug, Serialize)]
pub struct LinkReport {
    /// (earlier, later) chunk, or (chunk owning a loop end, loop chunk)
    pub chunks: (usize, usize),
    pub frames: Range<usize>,
    /// "points" (the robust fit on the shared frames' points) or the fallback that was taken and why
    pub method: String,
    pub pairs: usize,
    pub rms_residual: f64,
    pub median_residual: f64,
    pub scale: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct LoopReport {
    pub frames: (usize, usize),
    pub similarity: f32,
    pub chunks: (usize, usize),
    /// why it was not used, when it was not
    pub rejected: Option<String>,
}

/// What a streamed run produced: the chunks, their links and loops, and every frame's camera.
#[derive(Clone, Debug)]
pub struct StreamResult {
    pub chunks: Vec<Range<usize>>,
    pub owners: Vec<usize>,
    pub links: Vec<LinkReport>,
    pub loops: Vec<LoopReport>,
    /// chunk frame -> world, chained from the neighbour alignments
    pub chained: Vec<Sim3>,
    /// after the pose graph (when loop closure ran and accepted a loop)
    pub closed: Option<Vec<Sim3>>,
    /// per frame, in the owning chunk's frame: w2c and pixel intrinsics, and the owner's image size
    pub local_cameras: Vec<(Matrix3x4<f64>, Matrix3<f64>)>,
    pub image_size: (usize, usize),
    pub seconds: f64,
}

impl StreamResult {
    /// The chunk transforms of the final solution (loop-closed when available).
    pub fn transforms(&self) -> &[Sim3] {
        self.closed.as_deref().unwrap_or(&self.chained)
    }

    /// Every frame's w2c in the world frame of `transforms` (one per chunk).
    pub fn world_w2c(&self, transforms: &[Sim3]) -> Vec<Matrix4<f64>> {
        self.local_cameras
            .iter()
            .zip(&self.owners)
            .map(|((w2c, _), &c)| {
                let c2w = affine_inverse(&to_homogeneous(w2c));
                affine_inverse(&transforms[c].apply_to_c2w(&c2w))
            })
            .collect()
    }
}

/// The work-folder name of chunk `c`.
pub fn chunk_name(c: usize) -> String {
    format!("chunk_{c:04}")
}

fn loop_name(a: usize, b: usize) -> String {
    format!("loop_{a:06}_{b:06}")
}

/// The points of frame `j` of a prediction in its world frame, with their confidences (NaN where the depth is
/// not a positive finite number).
fn frame_points(pred: &Prediction, j: usize) -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
    let (h, w) = (pred.height, pred.width);
    let depth = pred.depth.get(j)?.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
    let conf = pred.conf.get(j)?.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
    let ext = &pred.extrinsics.as_ref().context("a chunk without cameras")?[j];
    let k = &pred.intrinsics.as_ref().context("a chunk without intrinsics")?[j];
    let points = depth_to_world_points(&depth, ext, k, h, w)?;
    let conf = conf.iter().zip(&depth).map(|(&c, &d)| if d.is_finite() && d > 0.0 { c } else { f32::NAN }).collect();
    Ok((points, conf))
}

/// The similarity taking `b`'s frame onto `a`'s, fitted on the frames `frames` (global indices) that both hold;
/// `a_start`, `b_start` are the global indices of each prediction's first frame... given as index maps.
fn align_on_frames(
    a: &Prediction,
    a_index: &dyn Fn(usize) -> usize,
    b: &Prediction,
    b_index: &dyn Fn(usize) -> usize,
    frames: &[usize],
    opts: &StreamOptions,
) -> Result<(Sim3, LinkReport)> {
    ensure!(!frames.is_empty(), "the two chunks share no frame");
    let (mut src, mut dst, mut conf_a, mut conf_b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &f in frames {
        let (pa, ca) = frame_points(a, a_index(f))?;
        let (pb, cb) = frame_points(b, b_index(f))?;
        ensure!(pa.len() == pb.len(), "frame {f} has {} pixels in one chunk and {} in the other", pa.len(), pb.len());
        dst.extend(pa);
        src.extend(pb);
        conf_a.extend(ca);
        conf_b.extend(cb);
    }
    let (mut pixels, mut weights) = confident_pairs(&conf_a, &conf_b, opts.conf_factor)?;
    if pixels.len() > opts.max_pairs {
        let stride = pixels.len().div_ceil(opts.max_pairs);
        pixels = pixels.into_iter().step_by(stride).collect();
        weights = weights.into_iter().step_by(stride).collect();
    }
    let v = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let fit = if pixels.len() >= opts.min_pairs {
        let s: Vec<Vector3<f64>> = pixels.iter().map(|&i| v(&src[i])).collect();
        let d: Vec<Vector3<f64>> = pixels.iter().map(|&i| v(&dst[i])).collect();
        robust_align(&s, &d, &weights, opts.mode, &opts.irls).map_err(|e| format!("the point fit failed ({e:#})"))
    } else {
        Err(format!("only {} confident overlap pixels (needs {})", pixels.len(), opts.min_pairs))
    };
    let frames_range = frames[0]..frames[frames.len() - 1] + 1;
    match fit {
        Ok(al) => Ok((
            al.transform.clone(),
            LinkReport {
                chunks: (0, 0),
                frames: frames_range,
                method: "points".into(),
                pairs: al.points,
                rms_residual: al.rms_residual,
                median_residual: al.median_residual,
                scale: al.transform.scale,
            },
        )),
        Err(why) => {
            // the shared frames' cameras: the first one's pose fixes rotation and position, the depth medians the scale
            let f = frames[0];
            let ca = affine_inverse(&to_homogeneous(&a.extrinsics.as_ref().unwrap()[a_index(f)]));
            let cb = affine_inverse(&to_homogeneous(&b.extrinsics.as_ref().unwrap()[b_index(f)]));
            let median = |p: &Prediction, j: usize| -> Result<f64> {
                let mut d: Vec<f32> = p.depth.get(j)?.flatten_all()?.to_vec1::<f32>()?.into_iter().filter(|x| x.is_finite() && *x > 0.0).collect();
                ensure!(!d.is_empty(), "frame {f} has no valid depth");
                d.sort_by(f32::total_cmp);
                Ok(d[d.len() / 2] as f64)
            };
            let scale = match opts.mode {
                AlignMode::Se3 => 1.0,
                AlignMode::Sim3 => median(a, a_index(f))? / median(b, b_index(f))?,
            };
            let ra = ca.fixed_view::<3, 3>(0, 0).into_owned();
            let rb = cb.fixed_view::<3, 3>(0, 0).into_owned();
            let rotation = ra * rb.transpose();
            let translation = ca.fixed_view::<3, 1>(0, 3) - rotation * cb.fixed_view::<3, 1>(0, 3) * scale;
            let sim = Sim3 { rotation, translation, scale };
            Ok((
                sim,
                LinkReport {
                    chunks: (0, 0),
                    frames: frames_range,
                    method: format!("camera of frame {f} (fallback: {why})"),
                    pairs: pixels.len(),
                    rms_residual: f64::NAN,
                    median_residual: f64::NAN,
                    scale,
                },
            ))
        }
    }
}

/// Runs the stream: chunks (resumed from the work folder `work` when it holds the same run: the same frame names,
/// `inputs` (what the frames were read from), source and `options_id`), neighbour alignments, loop closure when
/// `descriptors` is given and `opts.loops` is on. `progress` gets (stage, done, in all) after each chunk.
pub fn stream(
    source: &dyn ChunkSource,
    names: &[String],
    work: &Path,
    inputs: serde_json::Value,
    options_id: serde_json::Value,
    opts: &StreamOptions,
    descriptors: Option<&dyn FrameDescriptors>,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<StreamResult> {
    let t0 = Instant::now();
    let n = source.frames();
    ensure!(names.len() == n, "{} names for {n} frames", names.len());
    let ranges = chunk_ranges(n, opts.shape)?;
    let owner = owners(n, &ranges);
    let manifest = Manifest::new(names.to_vec(), inputs, source.id(), options_id, ranges.clone());
    let store = ChunkStore::open(work, &manifest)?;
    let chunk_names = |r: &Range<usize>| r.clone().map(|f| names[f].clone()).collect::<Vec<_>>();

    let mut local_cameras: Vec<Option<(Matrix3x4<f64>, Matrix3<f64>)>> = vec![None; n];
    let mut links = Vec::new();
    let mut chained = vec![Sim3::identity()];
    let mut previous: Option<Prediction> = None;
    let mut image_size = (0, 0);
    for (c, r) in ranges.iter().enumerate() {
        let name = chunk_name(c);
        let pred = if store.has(&name) {
            store.load(&name, chunk_names(r))?
        } else {
            let p = source.predict(&r.clone().collect::<Vec<_>>()).with_context(|| format!("chunk {c} (frames {}..{})", r.start, r.end))?;
            ensure!(p.names.len() == r.len(), "chunk {c}: the source returned {} frames for {}", p.names.len(), r.len());
            store.save(&name, &p)?;
            p
        };
        image_size = (pred.width, pred.height);
        let (ext, ks) = (pred.extrinsics.as_ref().context("a chunk without cameras")?, pred.intrinsics.as_ref().context("a chunk without intrinsics")?);
        for f in r.clone().filter(|&f| owner[f] == c) {
            local_cameras[f] = Some((ext[f - r.start], ks[f - r.start]));
        }
        if let Some(prev) = &previous {
            let pr = &ranges[c - 1];
            let both: Vec<usize> = shared(pr, r).collect();
            let (sim, mut report) = align_on_frames(prev, &|f| f - pr.start, &pred, &|f| f - r.start, &both, opts)
                .with_context(|| format!("aligning chunk {c} onto chunk {}", c - 1))?;
            report.chunks = (c - 1, c);
            if report.method != "points" {
                eprintln!("warning: chunk {c} onto chunk {}: aligned by the {}", c - 1, report.method);
            }
            chained.push(chained[c - 1].compose(&sim));
            links.push(report);
        }
        previous = Some(pred);
        progress("chunks", c + 1, ranges.len());
    }
    drop(previous);
    let local_cameras: Vec<_> = local_cameras.into_iter().map(|c| c.expect("every frame has an owner")).collect();

    let (loops, closed) = match (&opts.loops, descriptors) {
        (Some(lo), Some(model)) if ranges.len() >= 3 => {
            let (loops, closed) = close_loops(source, names, &store, &ranges, &owner, &chained, lo, opts, model, progress)?;
            (loops, closed)
        }
        _ => (Vec::new(), None),
    };
    Ok(StreamResult { chunks: ranges, owners: owner, links, loops, chained, closed, local_cameras, image_size, seconds: t0.elapsed().as_secs_f64() })
}

/// Retrieval, loop chunks and the pose graph; `None` for the closed solution when no loop was accepted.
#[allow(clippy::too_many_arguments)]
fn close_loops(
    source: &dyn ChunkSource,
    names: &[String],
    store: &ChunkStore,
    ranges: &[Range<usize>],
    owner: &[usize],
    chained: &[Sim3],
    lo: &LoopOptions,
    opts: &StreamOptions,
    model: &dyn FrameDescriptors,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<(Vec<LoopReport>, Option<Vec<Sim3>>)> {
    let n = names.len();
    let images: Vec<&Path> = (0..n).map(|f| source.image(f)).collect();
    let mut descriptors = model.describe(&images).context("describing the frames for loop retrieval")?;
    // DINOv2 descriptors of one place share a large common part (cosines of 0.97 across a whole room): centred on
    // the sequence's mean, they compare what is distinctive about each view (measured in the README)
    centre_descriptors(&mut descriptors)?;
    // frames less than a chunk apart share a chunk or lie in neighbouring ones, already linked: a loop must span more
    let search = LoopSearch { min_gap: lo.search.min_gap.max(opts.shape.chunk), ..lo.search.clone() };
    let candidates = find_loops(&descriptors, &search)?;
    // the sequential links as pose-graph edges: Z = T_i⁻¹ ∘ T_j (chunk j's frame onto chunk i's)
    let mut edges: Vec<Edge> = (1..ranges.len()).map(|c| Edge::sequential(c - 1, c, chained[c - 1].inverse().compose(&chained[c]))).collect();
    // which loop report each loop edge came from
    let mut edge_loop: Vec<usize> = Vec::new();
    let mut reports = Vec::new();
    for (k, cand) in candidates.iter().enumerate() {
        let (ca, cb) = (owner[cand.a], owner[cand.b]);
        let mut report = LoopReport { frames: (cand.a, cand.b), similarity: cand.similarity, chunks: (ca, cb), rejected: None };
        if cb <= ca + 1 {
            report.rejected = Some("both ends lie in neighbouring chunks, already linked".into());
            reports.push(report);
            continue;
        }
        let frames = loop_chunk_frames(cand.a, cand.b, n, lo.half_window)?;
        let name = loop_name(cand.a, cand.b);
        let loop_pred = if store.has(&name) {
            store.load(&name, frames.iter().map(|&f| names[f].clone()).collect())?
        } else {
            let p = source.predict(&frames).with_context(|| format!("the loop chunk of frames {} and {}", cand.a, cand.b))?;
            store.save(&name, &p)?;
            p
        };
        let position = |f: usize| frames.iter().position(|&g| g == f).expect("a loop-chunk frame");
        // each end's window onto the chunk that owns that end (the frames of the window that chunk holds)
        let mut placed = Vec::new();
        for (end, c) in [(cand.a, ca), (cand.b, cb)] {
            let r = &ranges[c];
            let window: Vec<usize> = loop_window(end, 0..n, lo.half_window)?.filter(|f| r.contains(f)).collect();
            let chunk = store.load(&chunk_name(c), r.clone().map(|f| names[f].clone()).collect())?;
            placed.push(align_on_frames(&chunk, &|f| f - r.start, &loop_pred, &position, &window, opts)?);
        }
        let ((to_a, rep_a), (to_b, rep_b)) = (&placed[0], &placed[1]);
        if rep_a.method != "points" || rep_b.method != "points" {
            report.rejected = Some(format!("the loop chunk could not be fitted on its ends' points ({}; {})", rep_a.method, rep_b.method));
        } else {
            // loop chunk L: a-coords = to_a(L), b-coords = to_b(L), so b onto a is to_a ∘ to_b⁻¹
            edge_loop.push(reports.len());
            edges.push(Edge::loop_closure(ca, cb, to_a.compose(&to_b.inverse())));
        }
        reports.push(report);
        progress("loops", k + 1, candidates.len());
    }
    if reports.iter().all(|r| r.rejected.is_some()) {
        return Ok((reports, None));
    }
    let lm = LmOptions { kernel: RobustKernel::Cauchy { c: opts.loop_kernel }, ..Default::default() };
    let solved = optimise(chained, &edges, &lm).context("solving the loop-closure pose graph")?;
    let sequential = ranges.len() - 1;
    for &e in &solved.rejected {
        let r = &mut reports[edge_loop[e - sequential]];
        r.rejected = Some(format!("rejected by the pose graph: its residual {:.3} disagrees with the other links", solved.edge_residuals[e]));
    }
    if reports.iter().all(|r| r.rejected.is_some()) {
        return Ok((reports, None));
    }
    Ok((reports, Some(solved.nodes)))
}
