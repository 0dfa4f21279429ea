//! Overlap scores of a scene's frames for the Dual-Frequency Viewpoint Scheduling (paper §3.3):
//! `o(i, j) = cos(DINOv2(I_i), DINOv2(I_j))`, and from them `g_curr(τ)`, the largest view interval whose overlap
//! exceeds the curriculum's threshold τ.
//!
//! [`overlap_scores`] computes a scene's features once (in batches), builds the symmetric [`OverlapMatrix`] and
//! caches it in a folder: the file is named after the scene plus a hash of what the scores depend on (the feature
//! model's id and every frame's image path, size and modification time), written atomically, and checked when read
//! (a corrupt or mismatched file is recomputed with a warning).
//!
//! The feature model is a [`FeatureModel`]; [`load_overlap_model`] gives the DINOv2 one: the `--overlap-model`
//! checkpoint, else the default folder ([`crate::model::dinov2::default_weights_dir`], filled by
//! `scripts/fetch_dinov2_weights.sh`), else `facebook/dinov2-small` through hf-hub, and when none of those is
//! available, the DINOv2 blocks of the DA3 model being trained (its backbone run one view at a time up to the
//! first cross-view block, CLS token through its final norm), with a warning.

use anyhow::{bail, ensure, Context, Result};
use candle_core::Device;
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::data::Scene;
use crate::model::dinov2::{resolve_dinov2, Dinov2, Dinov2Source, PREPROCESSING_ID};
use crate::weights::resolve_model;

/// Version of the cache format and of the scores' definition; part of every cache key.
pub const CACHE_VERSION: &str = "nodrift3r-overlap-v1";
/// Frames per feature batch.
pub const FEATURE_BATCH: usize = 16;

/// Something that turns images into global feature vectors.
pub trait FeatureModel {
    /// Identifies the model, its weights and its preprocessing: cached scores are reused only under the same id.
    fn id(&self) -> &str;
    /// One feature vector per image file, in order, all of one length.
    fn features(&self, images: &[&Path]) -> Result<Vec<Vec<f32>>>;
}

/// DINOv2 global features (final-layernorm CLS token of the HF-preprocessed 224x224 image).
pub struct Dinov2Features {
    model: Dinov2,
    id: String,
}

impl Dinov2Features {
    pub fn new(model: Dinov2) -> Result<Self> {
        let id = match model.source() {
            Dinov2Source::Hf(f) => format!(
                "dinov2-hf:{PREPROCESSING_ID}:config {:016x}:weights {}",
                fnv1a(FNV_OFFSET, &std::fs::read(&f.config).with_context(|| format!("cannot read {}", f.config.display()))?),
                file_signature(&f.weights)?
            ),
            Dinov2Source::Da3 { files, blocks } => format!(
                "dinov2-da3-{blocks}-blocks:{PREPROCESSING_ID}:config {:016x}:weights {}",
                fnv1a(FNV_OFFSET, &std::fs::read(&files.config).with_context(|| format!("cannot read {}", files.config.display()))?),
                file_signature(&files.weights)?
            ),
            Dinov2Source::Custom => bail!("a DINOv2 built from a custom VarBuilder has no file to identify it by"),
        };
        Ok(Self { model, id })
    }

    pub fn model(&self) -> &Dinov2 {
        &self.model
    }
}

impl FeatureModel for Dinov2Features {
    fn id(&self) -> &str {
        &self.id
    }
    fn features(&self, images: &[&Path]) -> Result<Vec<Vec<f32>>> {
        self.model.features_of_files(images)
    }
}

/// The overlap-score model: DINOv2 from `overlap_model` (a folder or an HF repo id) when given (an error if it cannot
/// be loaded), else the default checkpoint ([`resolve_dinov2`]). When no default is available and `da3_model` (the
/// `--model` of the run) is given, the DINOv2 part of that DA3 checkpoint is used instead, with a warning
/// ([`Dinov2::from_da3`]); without it, the error names `scripts/fetch_dinov2_weights.sh` and `--overlap-model`.
pub fn load_overlap_model(overlap_model: Option<&str>, da3_model: Option<&str>, device: &Device) -> Result<Dinov2Features> {
    match resolve_dinov2(overlap_model) {
        Ok(files) => Dinov2Features::new(Dinov2::from_hf(&files, device)?),
        Err(e) => match (overlap_model, da3_model) {
            (None, Some(da3)) => {
                eprintln!(
                    "warning: {e:#}\nwarning: computing the overlap scores with the within-view DINOv2 blocks of {da3} instead \
                     (scores differ from DINOv2's; cached separately)"
                );
                let files = resolve_model(da3).with_context(|| format!("the DA3 model {da3} as the overlap-score fallback"))?;
                Dinov2Features::new(Dinov2::from_da3(&files, device)?)
            }
            _ => Err(e),
        },
    }
}

/// Pairwise overlap scores of a scene's frames: n x n, symmetric, 1 on the diagonal.
#[derive(Clone, Debug, PartialEq)]
pub struct OverlapMatrix {
    n: usize,
    values: Vec<f32>,
}

impl OverlapMatrix {
    /// Cosine similarities of feature vectors (computed in f64; exactly symmetric, diagonal exactly 1).
    pub fn from_features(features: &[Vec<f32>]) -> Result<Self> {
        let n = features.len();
        ensure!(n > 0, "no features");
        let dim = features[0].len();
        ensure!(dim > 0, "empty feature vectors");
        let mut norms = Vec::with_capacity(n);
        for (i, f) in features.iter().enumerate() {
            ensure!(f.len() == dim, "feature {i} has {} values, feature 0 has {dim}", f.len());
            ensure!(f.iter().all(|v| v.is_finite()), "feature {i} has a non-finite value");
            let norm = f.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
            ensure!(norm > 0.0, "feature {i} is all zeros (no direction to compare)");
            norms.push(norm);
        }
        let mut values = vec![0f32; n * n];
        for i in 0..n {
            values[i * n + i] = 1.0;
            for j in i + 1..n {
                let dot: f64 = features[i].iter().zip(&features[j]).map(|(&a, &b)| a as f64 * b as f64).sum();
                let c = (dot / (norms[i] * norms[j])).clamp(-1.0, 1.0) as f32;
                values[i * n + j] = c;
                values[j * n + i] = c;
            }
        }
        Ok(Self { n, values })
    }

    /// A matrix from row-major values; checked: finite, in [-1, 1], symmetric, 1 on the diagonal.
    pub fn from_values(n: usize, values: Vec<f32>) -> Result<Self> {
        ensure!(n > 0 && values.len() == n * n, "{} values for a {n} x {n} matrix", values.len());
        for i in 0..n {
            ensure!(values[i * n + i] == 1.0, "diagonal entry {i} is {}, not 1", values[i * n + i]);
            for j in 0..n {
                let v = values[i * n + j];
                ensure!(v.is_finite() && (-1.0..=1.0).contains(&v), "entry ({i}, {j}) = {v} is not a cosine");
                ensure!(v == values[j * n + i], "entries ({i}, {j}) and ({j}, {i}) differ");
            }
        }
        Ok(Self { n, values })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// o(i, j).
    pub fn get(&self, i: usize, j: usize) -> f32 {
        assert!(i < self.n && j < self.n, "({i}, {j}) outside a {} x {} overlap matrix", self.n, self.n);
        self.values[i * self.n + j]
    }

    /// Row-major n x n values.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// `s(g)`, the mean overlap of the frame pairs `g` apart, `mean over i in 0..n-g of o(i, i+g)`, for
    /// g = 0..n-1 (`s(0)` = 1).
    pub fn interval_profile(&self) -> Vec<f64> {
        (0..self.n)
            .map(|g| (0..self.n - g).map(|i| self.get(i, i + g) as f64).sum::<f64>() / (self.n - g) as f64)
            .collect()
    }

    /// `g_curr(τ)`: the largest interval g such that every interval up to it has a mean overlap above τ, i.e.
    /// scanning g = 1, 2, ..., n-1 and stopping before the first g with `s(g) <= τ` ([`Self::interval_profile`]).
    /// 0 when even adjacent frames are at or below τ (and for a single frame); n-1 when no interval falls to τ.
    /// Non-increasing in τ. (E-RayZer's curriculum does the same on sampled intervals, interpolating between them;
    /// with every pair's score at hand this uses all pairs of each interval.) Callers clamp to their own bounds,
    /// e.g. `g_overlap = min(max(g_curr, 1), g_max)`.
    pub fn g_curr(&self, tau: f64) -> usize {
        let profile = self.interval_profile();
        (1..self.n).take_while(|&g| profile[g] > tau).last().unwrap_or(0)
    }
}

/// The overlap scores of `scene`'s frames under `model`, from `cache_dir` when a valid cache file is there, else
/// computed (features once per frame, [`FEATURE_BATCH`] frames at a time) and cached. A cache file that cannot be
/// read or does not match is recomputed with a warning; a cache that cannot be written is a warning, not an error.
pub fn overlap_scores(scene: &Scene, model: &dyn FeatureModel, cache_dir: &Path) -> Result<OverlapMatrix> {
    let n = scene.frames.len();
    ensure!(n > 0, "scene `{}` has no frames", scene.name);
    let key = cache_key(scene, model)?;
    let path = cache_dir.join(cache_file_name(&scene.name, &key));
    if path.exists() {
        match read_cache(&path, &key, n) {
            Ok(m) => return Ok(m),
            Err(e) => eprintln!("warning: overlap cache {} is unusable ({e:#}); recomputing it", path.display()),
        }
    }
    let paths: Vec<&Path> = scene.frames.iter().map(|f| f.image.as_path()).collect();
    let mut features = Vec::with_capacity(n);
    for chunk in paths.chunks(FEATURE_BATCH) {
        let f = model.features(chunk).with_context(|| format!("features of scene `{}`", scene.name))?;
        ensure!(f.len() == chunk.len(), "the feature model gave {} vectors for {} images", f.len(), chunk.len());
        features.extend(f);
    }
    let m = OverlapMatrix::from_features(&features).with_context(|| format!("overlap scores of scene `{}`", scene.name))?;
    if let Err(e) = write_cache(&path, &key, scene, model, &m) {
        eprintln!("warning: cannot cache the overlap scores of scene `{}`: {e:#}", scene.name);
    }
    Ok(m)
}

/// What the cached scores of `scene` under `model` depend on, as text (its hash names the cache file; the file
/// stores it in full and is used only when it matches): the format version, the model id, and per frame the image
/// path (canonical when it resolves), size in bytes and modification time.
pub fn cache_key(scene: &Scene, model: &dyn FeatureModel) -> Result<String> {
    let mut key = format!("{CACHE_VERSION}\nmodel {}\nframes {}\n", model.id(), scene.frames.len());
    for f in &scene.frames {
        let meta = std::fs::metadata(&f.image)
            .with_context(|| format!("scene `{}`, frame `{}`: cannot read {}", scene.name, f.name, f.image.display()))?;
        let mtime = meta.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).unwrap_or_default();
        let path = std::fs::canonicalize(&f.image).unwrap_or_else(|_| f.image.clone());
        key.push_str(&format!("{}\t{}\t{}.{:09}\n", path.display(), meta.len(), mtime.as_secs(), mtime.subsec_nanos()));
    }
    Ok(key)
}

/// The cache file of `scene` under `model` in `cache_dir`.
pub fn cache_path(scene: &Scene, model: &dyn FeatureModel, cache_dir: &Path) -> Result<PathBuf> {
    Ok(cache_dir.join(cache_file_name(&scene.name, &cache_key(scene, model)?)))
}

/// `<scene name, file-name safe, at most 64 characters>-<16 hex digits of the key's hash>.overlap.safetensors`
fn cache_file_name(scene: &str, key: &str) -> String {
    let safe: String = scene
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') { c } else { '_' })
        .take(64)
        .collect();
    let safe = safe.trim_start_matches('.');
    format!("{}-{:016x}.overlap.safetensors", if safe.is_empty() { "scene" } else { safe }, fnv1a(FNV_OFFSET, key.as_bytes()))
}

fn read_cache(path: &Path, key: &str, n: usize) -> Result<OverlapMatrix> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).context("not a safetensors file")?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let stored = header.metadata().as_ref().and_then(|m| m.get("key")).context("no cache key in the metadata")?;
    ensure!(stored == key, "it was written for other frames or another feature model");
    let t = st.tensor("overlap").context("no `overlap` tensor")?;
    ensure!(t.dtype() == safetensors::Dtype::F32 && t.shape() == [n, n], "`overlap` is {:?} {:?}, expected F32 [{n}, {n}]", t.dtype(), t.shape());
    let values = t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    OverlapMatrix::from_values(n, values)
}

fn write_cache(path: &Path, key: &str, scene: &Scene, model: &dyn FeatureModel, m: &OverlapMatrix) -> Result<()> {
    let dir = path.parent().context("cache path has no folder")?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let data: Vec<u8> = m.values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![m.n, m.n], &data)?;
    let frames: Vec<&str> = scene.frames.iter().map(|f| f.name.as_str()).collect();
    let meta = HashMap::from([
        ("key".to_string(), key.to_string()),
        ("scene".to_string(), scene.name.clone()),
        ("model".to_string(), model.id().to_string()),
        ("frames".to_string(), serde_json::to_string(&frames)?),
    ]);
    let bytes = safetensors::serialize([("overlap", view)], Some(meta))?;
    crate::export::write_atomically(path, |tmp| std::fs::write(tmp, &bytes).with_context(|| format!("cannot write {}", tmp.display())))
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// 64-bit FNV-1a (stable across builds and platforms, unlike std's hasher).
fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// A cheap content signature of a weights file: its length and the hash of its first and last MiB (a
/// safetensors file starts with its header: every name, shape and offset).
fn file_signature(path: &Path) -> Result<String> {
    const SPAN: u64 = 1 << 20;
    let mut f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = f.metadata()?.len();
    let mut head = Vec::new();
    (&mut f).take(SPAN).read_to_end(&mut head)?;
    let mut h = fnv1a(FNV_OFFSET, &head);
    if len > SPAN {
        use std::io::{Seek, SeekFrom};
        f.seek(SeekFrom::Start(len.saturating_sub(SPAN).max(SPAN)))?;
        let mut tail = Vec::new();
        f.read_to_end(&mut tail)?;
        h = fnv1a(h, &tail);
    }
    Ok(format!("{len} bytes {h:016x}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_file_names_are_safe_and_keyed() {
        let a = cache_file_name("../evil/scene name", "k1");
        assert!(!a.contains('/') && !a.starts_with('.') && a.ends_with(".overlap.safetensors"), "{a}");
        assert_ne!(a, cache_file_name("../evil/scene name", "k2"));
        assert!(cache_file_name("", "k").starts_with("scene-"));
        // FNV-1a test vector
        assert_eq!(fnv1a(FNV_OFFSET, b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
