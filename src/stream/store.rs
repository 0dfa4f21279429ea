//! The work folder of a streamed run (`OUT/stream/`): the manifest that pins what the run is, and one file per
//! finished chunk with its network outputs, so a rerun of the same command resumes from the finished chunks.
//!
//! Every file is written whole or not at all (a temporary name, then a rename): a run killed at any moment loses
//! at most the chunk in flight.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Matrix3x4};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::atomic_file::write_atomically;
use crate::prediction::{Gaussians, Prediction};

/// What a streamed run is: a rerun resumes only when all of it is the same.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub version: u32,
    /// the frames' names, in order
    pub frames: Vec<String>,
    /// what the frames were read from (the inputs with their sizes and modification times, the video sampling):
    /// frame files themselves may be temporary (decoded video)
    pub inputs: Value,
    /// the model (or replay) and its options
    pub source: String,
    /// chunk size, overlap and every option that changes a chunk's prediction
    pub options: Value,
    pub chunks: Vec<Range<usize>>,
}

const MANIFEST_VERSION: u32 = 1;

impl Manifest {
    pub fn new(frames: Vec<String>, inputs: Value, source: String, options: Value, chunks: Vec<Range<usize>>) -> Self {
        Self { version: MANIFEST_VERSION, frames, inputs, source, options, chunks }
    }

    /// The first difference from `other`, in words.
    fn difference(&self, other: &Manifest) -> Option<String> {
        if self.version != other.version {
            return Some(format!("it has version {}, this build writes {}", other.version, self.version));
        }
        if self.frames.len() != other.frames.len() {
            return Some(format!("it has {} frames, this run {}", other.frames.len(), self.frames.len()));
        }
        if let Some(i) = (0..self.frames.len()).find(|&i| self.frames[i] != other.frames[i]) {
            return Some(format!("its frame {i} is `{}`, this run's `{}`", other.frames[i], self.frames[i]));
        }
        if self.inputs != other.inputs {
            return Some(format!("it was read from {}, this run from {}", other.inputs, self.inputs));
        }
        if self.source != other.source {
            return Some(format!("it was made by {}, this run uses {}", other.source, self.source));
        }
        if self.options != other.options {
            return Some(format!("its options are {}, this run's {}", other.options, self.options));
        }
        (self.chunks != other.chunks).then(|| "its chunks differ".to_string())
    }
}

/// The work folder.
pub struct ChunkStore {
    pub dir: PathBuf,
}

impl ChunkStore {
    /// Opens `dir` for the run `manifest`: writes the manifest into a new folder, or checks that the one there is
    /// the same run (refused with the difference and what to do otherwise).
    pub fn open(dir: &Path, manifest: &Manifest) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create the work folder {}", dir.display()))?;
        let path = dir.join("manifest.json");
        let resuming = path.exists();
        if path.exists() {
            let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
            let old: Manifest = serde_json::from_slice(&bytes)
                .with_context(|| format!("{} is not a streamed run's manifest; remove {} to start afresh", path.display(), dir.display()))?;
            if let Some(why) = manifest.difference(&old) {
                bail!(
                    "{} belongs to another run: {why}. Rerun with that run's inputs and options to resume it, or remove {} to start afresh",
                    path.display(),
                    dir.display()
                );
            }
        } else {
            let bytes = serde_json::to_vec_pretty(manifest)?;
            write_atomically(&path, |tmp| Ok(std::fs::write(tmp, &bytes)?))?;
        }
        // what a killed run was writing when it died: temporary names, never read
        for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?.flatten() {
            if entry.file_name().to_string_lossy().starts_with('.') && entry.file_name().to_string_lossy().contains(".tmp-") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        let store = Self { dir: dir.to_path_buf() };
        if resuming {
            let done = std::fs::read_dir(dir)?.flatten().filter(|e| e.file_name().to_string_lossy().ends_with(".safetensors")).count();
            eprintln!("resuming the streamed run in {}: {done} chunk file(s) done", dir.display());
        }
        Ok(store)
    }

    /// The file of chunk `name` (`chunk_0003`, `loop_0012_0480`).
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.safetensors"))
    }

    pub fn has(&self, name: &str) -> bool {
        self.path(name).is_file()
    }

    /// Writes a chunk's prediction (atomically).
    pub fn save(&self, name: &str, pred: &Prediction) -> Result<()> {
        let mut t: HashMap<String, Tensor> = HashMap::new();
        let cpu = |x: &Tensor| x.to_device(&Device::Cpu);
        t.insert("depth".into(), cpu(&pred.depth)?.to_dtype(DType::F32)?);
        t.insert("conf".into(), cpu(&pred.conf)?.to_dtype(DType::F32)?);
        let ext = pred.extrinsics.as_ref().context("a chunk needs cameras")?;
        let ks = pred.intrinsics.as_ref().context("a chunk needs intrinsics")?;
        let n = ext.len();
        t.insert("w2c".into(), Tensor::from_vec(ext.iter().flat_map(|e| e.transpose().iter().copied().collect::<Vec<_>>()).collect::<Vec<f64>>(), (n, 3, 4), &Device::Cpu)?);
        t.insert("k".into(), Tensor::from_vec(ks.iter().flat_map(|k| k.transpose().iter().copied().collect::<Vec<_>>()).collect::<Vec<f64>>(), (n, 3, 3), &Device::Cpu)?);
        let (h, w) = (pred.height, pred.width);
        let pixels: Vec<u8> = pred.images.iter().flat_map(|im| im.as_raw().iter().copied()).collect();
        t.insert("images".into(), Tensor::from_vec(pixels, (n, h, w, 3), &Device::Cpu)?);
        if let Some(g) = &pred.gaussians {
            for (key, x) in [("means", &g.means), ("scales", &g.scales), ("rotations", &g.rotations), ("harmonics", &g.harmonics), ("opacities", &g.opacities)] {
                t.insert(format!("gaussians_{key}"), cpu(x)?.to_dtype(DType::F32)?);
            }
        }
        let path = self.path(name);
        write_atomically(&path, |tmp| Ok(candle_core::safetensors::save(&t, tmp)?))
    }

    /// Reads a chunk back as a prediction of `names` (its frames' names, in order).
    pub fn load(&self, name: &str, names: Vec<String>) -> Result<Prediction> {
        let path = self.path(name);
        let mut t = candle_core::safetensors::load(&path, &Device::Cpu).with_context(|| format!("cannot read the chunk file {}", path.display()))?;
        let mut take = |key: &str| t.remove(key).with_context(|| format!("{} has no `{key}`: remove it to recompute that chunk", path.display()));
        let (depth, conf, w2c, k, images) = (take("depth")?, take("conf")?, take("w2c")?, take("k")?, take("images")?);
        let (n, h, w, _) = images.dims4()?;
        if n != names.len() || depth.dims() != [n, h, w] {
            bail!("{} holds {n} frames of {w}x{h}, its manifest says {}: remove it to recompute that chunk", path.display(), names.len());
        }
        let w2c = w2c.flatten_all()?.to_vec1::<f64>()?;
        let k = k.flatten_all()?.to_vec1::<f64>()?;
        let pixels = images.flatten_all()?.to_vec1::<u8>()?;
        let gaussians = match take("gaussians_means") {
            Ok(means) => Some(Gaussians {
                means,
                scales: take("gaussians_scales")?,
                rotations: take("gaussians_rotations")?,
                harmonics: take("gaussians_harmonics")?,
                opacities: take("gaussians_opacities")?,
            }),
            Err(_) => None,
        };
        Ok(Prediction {
            names,
            height: h,
            width: w,
            images: pixels.chunks_exact(h * w * 3).map(|p| image::RgbImage::from_raw(w as u32, h as u32, p.to_vec()).expect("sized")).collect(),
            depth,
            conf,
            ray: None,
            ray_conf: None,
            sky: None,
            extrinsics: Some(w2c.chunks_exact(12).map(Matrix3x4::from_row_slice).collect()),
            intrinsics: Some(k.chunks_exact(9).map(Matrix3::from_row_slice).collect()),
            gaussians,
            reference_view: 0,
            is_metric: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(source: &str) -> Manifest {
        Manifest::new(vec!["a".into(), "b".into()], serde_json::json!(["a.png", "b.png"]), source.into(), serde_json::json!({"chunk": 2}), vec![0..2])
    }

    #[test]
    fn a_chunk_round_trips_and_another_runs_manifest_is_refused() {
        let dir = std::env::temp_dir().join(format!("nodrift3r-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = ChunkStore::open(&dir, &manifest("model x")).unwrap();
        let (n, h, w) = (2, 3, 4);
        let e = Matrix3x4::from_fn(|r, c| (r * 4 + c) as f64 + 0.5);
        let k = Matrix3::new(10.0, 0.0, 2.0, 0.0, 11.0, 1.5, 0.0, 0.0, 1.0);
        let pred = Prediction {
            names: vec!["a".into(), "b".into()],
            height: h,
            width: w,
            images: (0..n).map(|i| image::RgbImage::from_fn(w as u32, h as u32, |x, y| image::Rgb([i as u8, x as u8, y as u8]))).collect(),
            depth: Tensor::arange(0f32, (n * h * w) as f32, &Device::Cpu).unwrap().reshape((n, h, w)).unwrap(),
            conf: Tensor::ones((n, h, w), DType::F32, &Device::Cpu).unwrap(),
            ray: None,
            ray_conf: None,
            sky: None,
            extrinsics: Some(vec![e, e * 2.0]),
            intrinsics: Some(vec![k, k]),
            gaussians: None,
            reference_view: 0,
            is_metric: false,
        };
        store.save("chunk_0000", &pred).unwrap();
        assert!(store.has("chunk_0000") && !store.has("chunk_0001"));
        let back = store.load("chunk_0000", pred.names.clone()).unwrap();
        assert_eq!(back.extrinsics, pred.extrinsics);
        assert_eq!(back.intrinsics, pred.intrinsics);
        assert_eq!(back.images, pred.images);
        assert_eq!(back.depth.to_vec3::<f32>().unwrap(), pred.depth.to_vec3::<f32>().unwrap());
        // no temporary file is left beside it
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 2);

        ChunkStore::open(&dir, &manifest("model x")).unwrap();
        let err = ChunkStore::open(&dir, &manifest("model y")).err().unwrap().to_string();
        assert!(err.contains("belongs to another run") && err.contains("made by model x, this run uses model y"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
