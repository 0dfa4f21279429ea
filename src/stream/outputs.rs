//! What a streamed run writes for the whole sequence: `cameras.json` (every frame, in the world frame of the first
//! chunk, loop-closed when loops were accepted), `points.ply` (voxel-downsampled, at most `max_points`),
//! `gaussians.ply` for models with Gaussians (each frame's from the chunk that owns it), `transforms/` (nerfstudio),
//! `colmap/` (images + `sparse/0` with multi-view tracks, [`super::colmap`]), `scene.glb` (the merged cloud and
//! every frame's frustum), and `stream.json` (chunks,
//! links with their residuals, loops found and accepted). The points and Gaussians come from a second pass over the
//! chunk files, one chunk in memory at a time.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::json;

use super::align::Sim3;
use super::colmap::StreamedSparseModel;
use super::merge::{GaussianPlyWriter, Splat, SplatTransform, VoxelCloud};
use super::stitch::StreamResult;
use super::stitch::chunk_name;
use super::store::ChunkStore;
use crate::atomic_file::write_atomically;
use crate::export::cameras::{CameraFile, CameraRecord};
use crate::export::gaussians::selected_indices;
use crate::export::glb;
use crate::export::points::{conf_threshold, points_ply_bytes, ColoredPoints, PointsOptions};
use crate::export::posed_scene::image_name;
use crate::export::scene_files::transforms_json;
use crate::prediction::Prediction;

/// Which sequence-wide files to write.
#[derive(Clone, Debug)]
pub struct StreamOutputs {
    pub cameras: bool,
    pub points: bool,
    pub gaussians: bool,
    /// `gaussians.spz` / `gaussians.splat`, compressed from the merged Gaussians once all are written (these two
    /// formats are column-ordered, so they hold every Gaussian in memory at the end)
    pub spz: bool,
    pub splat: bool,
    /// `depth/<frame>.npy`: each frame's depth from its owner chunk, times that chunk's scale (world units)
    pub depth: bool,
    /// `transforms/`: every frame's processed image, nerfstudio `transforms.json` and the merged cloud as
    /// `sparse_pc.ply`
    pub transforms: bool,
    /// `colmap/`: every frame's processed image and `sparse/0` (binary, plus text with `export.colmap_text`)
    pub colmap: bool,
    /// `scene.glb`: the merged cloud and every frame's camera frustum
    pub glb: bool,
    pub max_points: usize,
    pub export: crate::export::ExportOptions,
}

/// The cameras of every frame in the final world frame.
pub fn camera_file(result: &StreamResult, names: &[String]) -> CameraFile {
    let (w, h) = result.image_size;
    let w2c = result.world_w2c(result.transforms());
    CameraFile {
        cameras: names
            .iter()
            .zip(&w2c)
            .zip(&result.local_cameras)
            .map(|((name, e), (_, k))| CameraRecord {
                name: name.clone(),
                width: w,
                height: h,
                fx: k[(0, 0)],
                fy: k[(1, 1)],
                cx: k[(0, 2)],
                cy: k[(1, 2)],
                w2c: std::array::from_fn(|r| std::array::from_fn(|c| e[(r, c)])),
            })
            .collect(),
    }
}

/// The owned frames of chunk `c` (positions in the chunk).
fn owned(result: &StreamResult, c: usize) -> Vec<usize> {
    let r = &result.chunks[c];
    r.clone().filter(|&f| result.owners[f] == c).map(|f| f - r.start).collect()
}

/// `dir/images/<frame>.png` for chunk `pred`'s owned `frames` (`cameras`: the chunk's frames' records).
fn write_images(dir: &Path, pred: &Prediction, frames: &[usize], cameras: &[CameraRecord]) -> Result<()> {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).with_context(|| format!("cannot create {}", images.display()))?;
    for &j in frames {
        let path = images.join(image_name(&cameras[j]));
        write_atomically(&path, |tmp| Ok(pred.images[j].save_with_format(tmp, image::ImageFormat::Png)?))?;
    }
    Ok(())
}

/// Adds chunk `pred`'s owned frames' confident points, moved by `t`, to the cloud.
fn add_points(cloud: &mut Option<VoxelCloud>, pred: &Prediction, frames: &[usize], t: &Sim3, max_points: usize) -> Result<()> {
    let (h, w) = (pred.height, pred.width);
    let depth = pred.depth.flatten_all()?.to_vec1::<f32>()?;
    let conf = pred.conf.flatten_all()?.to_vec1::<f32>()?;
    let owned_conf: Vec<f32> = frames.iter().flat_map(|&j| conf[j * h * w..(j + 1) * h * w].iter().copied()).collect();
    let thr = conf_threshold(&owned_conf, &PointsOptions::default());
    let (ext, ks) = (pred.extrinsics.as_ref().unwrap(), pred.intrinsics.as_ref().unwrap());
    for &j in frames {
        let d = &depth[j * h * w..(j + 1) * h * w];
        if cloud.is_none() {
            // the first voxel edge: a thousandth of the first frame's median depth (it doubles as the cloud fills)
            let mut valid: Vec<f32> = d.iter().copied().filter(|v| v.is_finite() && *v > 0.0).collect();
            valid.sort_by(f32::total_cmp);
            let median = valid.get(valid.len() / 2).copied().unwrap_or(1.0) as f64 * t.scale;
            *cloud = Some(VoxelCloud::new((median * 1e-3).max(1e-9), max_points)?);
        }
        let cloud = cloud.as_mut().unwrap();
        let world = crate::geometry::extrinsics::depth_to_world_points(d, &ext[j], &ks[j], h, w)?;
        let rgb = pred.images[j].as_raw();
        for (p, xyz) in world.iter().enumerate() {
            if d[p].is_finite() && d[p] > 0.0 && conf[j * h * w + p] as f64 >= thr {
                let q = t.apply(&nalgebra::Vector3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64));
                cloud.add([q.x, q.y, q.z], [rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]]);
            }
        }
    }
    Ok(())
}

/// Appends chunk `pred`'s owned frames' Gaussians (selected as the single-pass `gs_ply` export selects them), moved
/// by `t`.
fn add_gaussians(writer: &mut GaussianPlyWriter, pred: &Prediction, frames: &[usize], t: &Sim3) -> Result<()> {
    let g = pred.gaussians.as_ref().context("this chunk has no Gaussians")?;
    let host = |x: &candle_core::Tensor| -> Result<Vec<f32>> { Ok(x.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?) };
    let (means, scales, rots, opac, sh) = (host(&g.means)?, host(&g.scales)?, host(&g.rotations)?, host(&g.opacities)?, host(&g.harmonics)?);
    let k = g.harmonics.dim(candle_core::D::Minus1)?;
    let degree = ((k as f64).sqrt() as u32).saturating_sub(1);
    let transform = SplatTransform::new(t, degree)?;
    let (h, w) = (pred.height, pred.width);
    let depth = pred.depth.flatten_all()?.to_vec1::<f32>()?;
    let mut coeffs = vec![[0f32; 3]; k];
    for &j in frames {
        let one = &depth[j * h * w..(j + 1) * h * w];
        for i in selected_indices(one, 1, h, w, 0.9).into_iter().map(|p| j * h * w + p) {
            for (kk, c) in coeffs.iter_mut().enumerate() {
                *c = [0, 1, 2].map(|ch| sh[(i * 3 + ch) * k + kk]);
            }
            transform.sh(&mut coeffs);
            writer.push(&Splat {
                mean: transform.mean([means[3 * i], means[3 * i + 1], means[3 * i + 2]]),
                scales: transform.scales([scales[3 * i], scales[3 * i + 1], scales[3 * i + 2]]),
                quat_wxyz: transform.quat([rots[4 * i], rots[4 * i + 1], rots[4 * i + 2], rots[4 * i + 3]]),
                opacity: opac[i],
                sh: &coeffs,
            })?;
        }
    }
    Ok(())
}

/// Writes the sequence-wide outputs into `out`; returns the written paths.
pub fn write_outputs(result: &StreamResult, names: &[String], store: &ChunkStore, out: &Path, what: &StreamOutputs) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut written = Vec::new();
    let camera_records = camera_file(result, names);
    if what.cameras {
        let bytes = serde_json::to_vec_pretty(&camera_records)?;
        let p = out.join("cameras.json");
        write_atomically(&p, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
        written.push(p);
    }
    let (transforms_dir, colmap_dir) = (out.join("transforms"), out.join("colmap"));
    let cameras = camera_records.cameras;
    if what.points || what.gaussians || what.spz || what.splat || what.depth || what.transforms || what.colmap || what.glb {
        let transforms = result.transforms();
        let mut cloud = None;
        let mut sparse = what.colmap.then(|| StreamedSparseModel::new(names.len(), what.export.seed));
        let mut writer = if what.gaussians || what.spz || what.splat { Some(GaussianPlyWriter::create(&out.join("gaussians.ply"))?) } else { None };
        for (c, r) in result.chunks.iter().enumerate() {
            let pred = store.load(&chunk_name(c), r.clone().map(|f| names[f].clone()).collect())?;
            let frames = owned(result, c);
            for (on, dir) in [(what.transforms, &transforms_dir), (what.colmap, &colmap_dir)] {
                if on {
                    write_images(dir, &pred, &frames, &cameras[r.start..r.end])?;
                }
            }
            if let Some(model) = sparse.as_mut() {
                model.add_chunk(c, &pred, r.clone(), &frames, &cameras, transforms[c].scale)?;
            }
            if what.depth {
                let (h, w) = (pred.height, pred.width);
                let depth = pred.depth.flatten_all()?.to_vec1::<f32>()?;
                for &j in &frames {
                    let d = &depth[j * h * w..(j + 1) * h * w];
                    written.push(crate::export::depth_npy(&out.join("depth"), &names[r.start + j], d, h, w, transforms[c].scale)?);
                }
            }
            if what.points || what.transforms || what.glb {
                add_points(&mut cloud, &pred, &frames, &transforms[c], what.max_points)?;
            }
            if let Some(w) = writer.as_mut() {
                add_gaussians(w, &pred, &frames, &transforms[c]).with_context(|| format!("chunk {c}: `gs_ply` needs a model with Gaussians"))?;
            }
        }
        if let Some(cloud) = cloud {
            let (xyz, rgb) = cloud.points();
            let merged = ColoredPoints { xyz, rgb, pixel: Vec::new() };
            let bytes = points_ply_bytes(&merged);
            for (on, p) in [(what.points, out.join("points.ply")), (what.transforms, transforms_dir.join("sparse_pc.ply"))] {
                if on {
                    write_atomically(&p, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
                    written.push(p);
                }
            }
            if what.glb {
                let (w, h) = result.image_size;
                let geometry: Vec<_> = cameras.iter().map(|c| c.geometry()).collect();
                let glb = glb::to_glb_bytes(&glb::scene_of_cameras(&geometry, w, h, &merged)?)?;
                let p = out.join("scene.glb");
                write_atomically(&p, |tmp| Ok(std::fs::write(tmp, &glb)?))?;
                written.push(p);
            }
        }
        if what.transforms {
            const PLY: &str = "sparse_pc.ply";
            let json = transforms_json(&cameras, |c| format!("images/{}", image_name(c)), 1.0, Some(PLY))?;
            let p = transforms_dir.join("transforms.json");
            write_atomically(&p, |tmp| Ok(std::fs::write(tmp, &json)?))?;
            written.push(p);
        }
        if let Some(model) = sparse {
            let files = model.files(&cameras, what.export.colmap_text)?;
            let sparse_dir = colmap_dir.join("sparse").join("0");
            std::fs::create_dir_all(&sparse_dir).with_context(|| format!("cannot create {}", sparse_dir.display()))?;
            for (name, bytes) in files {
                let p = sparse_dir.join(name);
                write_atomically(&p, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
                written.push(p);
            }
        }
        if let Some(w) = writer {
            let ply = w.finish()?;
            if what.spz || what.splat {
                let g = splat_wgpu::ply::read_ply(&ply)?;
                for (on, name, bytes) in [
                    (what.spz, "gaussians.spz", what.spz.then(|| crate::export::spz::to_spz_bytes(&g)).transpose()?),
                    (what.splat, "gaussians.splat", what.splat.then(|| crate::export::splat::to_splat_bytes(&g)).transpose()?),
                ] {
                    if let (true, Some(bytes)) = (on, bytes) {
                        let p = out.join(name);
                        write_atomically(&p, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
                        written.push(p);
                    }
                }
            }
            if what.gaussians {
                written.push(ply);
            } else {
                // only the compressed formats were asked for
                std::fs::remove_file(&ply).with_context(|| format!("cannot remove {}", ply.display()))?;
            }
        }
    }
    let summary = summary_json(result);
    let p = out.join("stream.json");
    write_atomically(&p, |tmp| Ok(std::fs::write(tmp, serde_json::to_vec_pretty(&summary)?)?))?;
    written.push(p);
    Ok(written)
}

/// `stream.json`: the chunks, every link with its fit, the loops found, accepted or rejected with the reason.
pub fn summary_json(result: &StreamResult) -> serde_json::Value {
    json!({
        "frames": result.owners.len(),
        "chunks": result.chunks.iter().map(|r| [r.start, r.end]).collect::<Vec<_>>(),
        "links": result.links,
        "loops_found": result.loops.len(),
        "loops_accepted": result.loops.iter().filter(|l| l.rejected.is_none()).count(),
        "loops": result.loops,
        "loop_closed": result.closed.is_some(),
        "seconds": result.seconds,
    })
}
