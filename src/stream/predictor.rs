//! A streamed reconstruction behind the prediction interface `eval` takes ([`ViewPredictor`]): the context views
//! go through the network in chunks, are stitched (and loop-closed when descriptors are given), and come back as one
//! prediction in the first chunk's world frame — so drift can be measured on streamed reconstructions
//! (`eval --chunk N --overlap M`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use nalgebra::Matrix3x4;

use super::descriptors::FrameDescriptors;
use super::merge::SplatTransform;
use super::plan::ChunkShape;
use super::source::{ChunkSource, NetworkChunks, ReplayChunks, ReplayFaults};
use super::stitch::{stream, StreamOptions};
use super::stitch::chunk_name;
use super::store::ChunkStore;
use crate::pipeline::Engine;
use crate::prediction::{Gaussians, Prediction};
use crate::prediction_source::{ViewPredictor, ViewRequest};

/// What predicts each chunk: the network, or (for checks with known answers) the replayed ground truth.
pub enum ChunkModel<'a> {
    Network(&'a Engine),
    Replay { faults: ReplayFaults, seed: u64 },
}

/// The chunks of `shape` predicted by `model`, the chunk files under `work` (one folder per set of views).
pub struct StreamedEngine<'a> {
    pub model: ChunkModel<'a>,
    pub shape: ChunkShape,
    pub work: PathBuf,
    pub descriptors: Option<&'a dyn FrameDescriptors>,
}

impl ViewPredictor for StreamedEngine<'_> {
    fn predict(&self, request: &ViewRequest<'_>) -> Result<Prediction> {
        let paths: Vec<PathBuf> = request.frames.iter().map(|f| f.image.clone()).collect();
        let names: Vec<String> = request.frames.iter().map(|f| f.name.clone()).collect();
        let (source, is_metric): (Box<dyn ChunkSource + '_>, bool) = match &self.model {
            ChunkModel::Network(engine) => {
                let options = request.reconstruct_options(engine);
                (Box::new(NetworkChunks { engine, paths: paths.clone(), names: names.clone(), options }), engine.model.is_metric())
            }
            ChunkModel::Replay { faults, seed } => (Box::new(ReplayChunks { frames: request.frames.to_vec(), faults: *faults, seed: *seed }), false),
        };
        let opts = StreamOptions { shape: self.shape, loops: self.descriptors.map(|_| Default::default()), ..Default::default() };
        // one work folder per set of views (a scene at one view count)
        let key = {
            use std::hash::{Hash, Hasher};
            let mut h = std::hash::DefaultHasher::new();
            names.hash(&mut h);
            h.finish()
        };
        let work = self.work.join(format!("views{}-{key:016x}", names.len()));
        let inputs = serde_json::json!(paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>());
        let id = serde_json::json!({"chunk": self.shape.chunk, "overlap": self.shape.overlap});
        let result = stream(source.as_ref(), &names, &work, inputs, id, &opts, self.descriptors, &mut |_: &str, _: usize, _: usize| {})?;
        let store = ChunkStore { dir: work };
        let transforms = result.transforms();
        let w2c = result.world_w2c(transforms);
        let (w, h) = result.image_size;
        let (mut depth, mut conf, mut images) = (Vec::new(), Vec::new(), vec![None; names.len()]);
        depth.resize(names.len() * h * w, 0f32);
        conf.resize(names.len() * h * w, 0f32);
        let mut splats: Vec<Vec<f32>> = vec![Vec::new(); 5];
        let mut sh_k = 0;
        for (c, r) in result.chunks.iter().enumerate() {
            let pred = store.load(&chunk_name(c), r.clone().map(|f| names[f].clone()).collect())?;
            let t = &transforms[c];
            let (d, cf) = (pred.depth.flatten_all()?.to_vec1::<f32>()?, pred.conf.flatten_all()?.to_vec1::<f32>()?);
            let g = pred.gaussians.as_ref().map(|g| -> Result<_> {
                let host = |x: &Tensor| -> Result<Vec<f32>> { Ok(x.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?) };
                Ok((host(&g.means)?, host(&g.scales)?, host(&g.rotations)?, host(&g.harmonics)?, host(&g.opacities)?, g.harmonics.dim(3)?))
            });
            let g = g.transpose()?;
            for f in r.clone().filter(|&f| result.owners[f] == c) {
                let j = f - r.start;
                let (src, dst) = (j * h * w..(j + 1) * h * w, f * h * w..(f + 1) * h * w);
                depth[dst.clone()].iter_mut().zip(&d[src.clone()]).for_each(|(o, v)| *o = (*v as f64 * t.scale) as f32);
                conf[dst].copy_from_slice(&cf[src.clone()]);
                images[f] = Some(pred.images[j].clone());
                if let Some((means, scales, rots, sh, opac, k)) = &g {
                    sh_k = *k;
                    let tr = SplatTransform::new(t, ((*k as f64).sqrt() as u32).saturating_sub(1))?;
                    let mut coeffs = vec![[0f32; 3]; *k];
                    for i in src {
                        splats[0].extend(tr.mean([means[3 * i], means[3 * i + 1], means[3 * i + 2]]));
                        splats[1].extend(tr.scales([scales[3 * i], scales[3 * i + 1], scales[3 * i + 2]]));
                        splats[2].extend(tr.quat([rots[4 * i], rots[4 * i + 1], rots[4 * i + 2], rots[4 * i + 3]]));
                        for (kk, co) in coeffs.iter_mut().enumerate() {
                            *co = [0, 1, 2].map(|ch| sh[(i * 3 + ch) * k + kk]);
                        }
                        tr.sh(&mut coeffs);
                        // colour-major [3, K] per Gaussian, as the prediction holds them
                        splats[3].extend((0..3).flat_map(|ch| coeffs.iter().map(move |co| co[ch])));
                        splats[4].push(opac[i]);
                    }
                }
            }
        }
        let n = names.len();
        let gaussians = if splats[4].is_empty() {
            None
        } else {
            let g = splats[4].len();
            let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &Device::Cpu);
            let [means, scales, rots, sh, opac]: [Vec<f32>; 5] = splats.try_into().expect("five arrays");
            Some(Gaussians {
                means: t(means, &[1, g, 3])?,
                scales: t(scales, &[1, g, 3])?,
                rotations: t(rots, &[1, g, 4])?,
                harmonics: t(sh, &[1, g, 3, sh_k])?,
                opacities: t(opac, &[1, g])?,
            })
        };
        Ok(Prediction {
            names,
            height: h,
            width: w,
            images: images.into_iter().map(|i| i.context("a frame without its owner chunk's image")).collect::<Result<_>>()?,
            depth: Tensor::from_vec(depth, (n, h, w), &Device::Cpu)?,
            conf: Tensor::from_vec(conf, (n, h, w), &Device::Cpu)?,
            ray: None,
            ray_conf: None,
            sky: None,
            extrinsics: Some(w2c.iter().map(|m| m.fixed_view::<3, 4>(0, 0).into_owned()).collect::<Vec<Matrix3x4<f64>>>()),
            intrinsics: Some(result.local_cameras.iter().map(|(_, k)| *k).collect()),
            gaussians,
            reference_view: 0,
            is_metric,
        })
    }
}
