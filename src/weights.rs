//! Weight loading: where the files come from (a local folder or an HF repo through hf-hub) and a strict
//! safetensors backend for `candle_nn::VarBuilder`.
//!
//! Strict means: every tensor the network asks for must exist with exactly the requested shape, and every
//! tensor in the file must be consumed by the network. The only mapping is the release's one shared
//! LayerNorm (DA3_SPEC g): `output_conv2_aux.{1,2,3}.2.*` are read from `output_conv2_aux.0.2.*`.

use anyhow::{bail, Context, Result};
use candle_core::safetensors::BufferedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::config::{self, ModelConfig};

pub const DEFAULT_MODEL: &str = "depth-anything/DA3-LARGE-1.1";

/// The files of one model.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    pub config: PathBuf,
    pub weights: PathBuf,
    /// what the user named (folder or repo id), for messages
    pub origin: String,
}

fn is_truthy(var: &str) -> bool {
    std::env::var(var).map(|v| matches!(v.to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on")).unwrap_or(false)
}

/// Resolves `--model`: an existing folder, or an HF repo id (`owner/name`) looked up in the hf-hub cache
/// (`HF_HOME`) and downloaded unless `HF_HUB_OFFLINE` is set.
pub fn resolve_model(spec: &str) -> Result<ModelFiles> {
    let path = Path::new(spec);
    if path.exists() {
        if !path.is_dir() {
            bail!("model path {} is not a folder (expected a folder with config.json and model.safetensors)", path.display());
        }
        let files = ModelFiles {
            config: path.join("config.json"),
            weights: path.join("model.safetensors"),
            origin: spec.to_string(),
        };
        for f in [&files.config, &files.weights] {
            if !f.is_file() {
                bail!("model folder {} has no {}", path.display(), f.file_name().unwrap().to_string_lossy());
            }
        }
        return Ok(files);
    }
    let looks_like_repo = spec.split('/').count() == 2 && !spec.starts_with('.') && !spec.contains('\\');
    if !looks_like_repo {
        bail!("model `{spec}` is neither an existing folder nor an HF repo id like `{DEFAULT_MODEL}`");
    }
    fetch_from_hub(spec)
}

fn fetch_from_hub(repo_id: &str) -> Result<ModelFiles> {
    let hint = format!(
        "download config.json and model.safetensors of `{repo_id}` on a machine with access, copy them into a folder \
         and pass `--model /path/to/that/folder`"
    );
    let cache = hf_hub::Cache::from_env();
    let cached = cache.model(repo_id.to_string());
    if let (Some(config), Some(weights)) = (cached.get("config.json"), cached.get("model.safetensors")) {
        return Ok(ModelFiles { config, weights, origin: repo_id.to_string() });
    }
    if is_truthy("HF_HUB_OFFLINE") {
        bail!("`{repo_id}` is not in the hf-hub cache {} and HF_HUB_OFFLINE is set; {hint}", cache.path().display());
    }
    let api = hf_hub::api::sync::ApiBuilder::from_cache(cache)
        .with_retries(0)
        .with_progress(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .build()
        .context("cannot set up the hf-hub client")?;
    let repo = api.model(repo_id.to_string());
    let get = |name: &str| {
        repo.get(name).with_context(|| format!("cannot fetch {name} of `{repo_id}` from the Hub; {hint}"))
    };
    let config = get("config.json")?;
    let weights = get("model.safetensors")?;
    Ok(ModelFiles { config, weights, origin: repo_id.to_string() })
}

impl ModelFiles {
    /// Parses config.json; a repo id that names an official preset falls back to that preset when the
    /// config carries no architecture.
    pub fn model_config(&self) -> Result<ModelConfig> {
        let parsed = ModelConfig::from_file(&self.config);
        match (&parsed, config::preset_for_repo(&self.origin)) {
            (Err(_), Some(p)) if !Path::new(&self.origin).exists() => config::preset(p),
            _ => parsed,
        }
    }
}

/// The shared-LayerNorm alias of the release: which stored key serves a requested one.
pub fn stored_name(name: &str) -> std::borrow::Cow<'_, str> {
    for level in ["1", "2", "3"] {
        let needle = format!("output_conv2_aux.{level}.2.");
        if let Some(pos) = name.find(&needle) {
            let mut s = name.to_string();
            s.replace_range(pos..pos + needle.len(), "output_conv2_aux.0.2.");
            return s.into();
        }
    }
    name.into()
}

/// A safetensors file read tensor by tensor with positioned reads, never mapped. Each tensor is read straight into
/// the buffer it is built from, so building a model holds one copy of its weights: candle's CPU storage owns its
/// buffer and cannot alias a map, and a mapped file's pages, once read, stay resident beside the copies (a 5.4 GB
/// DA3-GIANT peaked at twice its size that way; dropping each tensor's pages after its copy, with madvise, kept one
/// copy but made the load 3-7x slower here).
struct FileTensors {
    file: std::sync::Mutex<std::fs::File>,
    data_start: u64,
    tensors: BTreeMap<String, safetensors::tensor::TensorInfo>,
}

impl FileTensors {
    fn open(path: &Path) -> Result<Self> {
        use std::io::Read;
        let mut file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
        let len = file.metadata().with_context(|| format!("cannot read {}", path.display()))?.len();
        let mut n = [0u8; 8];
        file.read_exact(&mut n).with_context(|| format!("{} is too short for a safetensors header", path.display()))?;
        let n = u64::from_le_bytes(n);
        anyhow::ensure!(n <= 100 << 20 && 8 + n <= len, "{}: the safetensors header length {n} does not fit the file ({len} bytes)", path.display());
        let mut header = vec![0u8; n as usize];
        file.read_exact(&mut header).with_context(|| format!("cannot read the header of {}", path.display()))?;
        let meta: safetensors::tensor::Metadata =
            serde_json::from_slice(&header).with_context(|| format!("{}: the safetensors header is not valid", path.display()))?;
        let data_len = len - 8 - n;
        let tensors: BTreeMap<String, safetensors::tensor::TensorInfo> = meta.tensors().into_iter().map(|(k, v)| (k, v.clone())).collect();
        for (name, info) in &tensors {
            let (start, end) = info.data_offsets;
            let bytes = info.shape.iter().try_fold(info.dtype.bitsize(), |b, &d| b.checked_mul(d)).map(|bits| bits / 8);
            anyhow::ensure!(
                start <= end && end as u64 <= data_len && Some(end - start) == bytes,
                "{}: tensor `{name}` ({:?} {:?}) claims bytes {start}..{end} of {data_len}: the file is truncated or damaged",
                path.display(),
                info.dtype,
                info.shape
            );
        }
        Ok(Self { file: std::sync::Mutex::new(file), data_start: 8 + n, tensors })
    }

    fn load(&self, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
        use candle_core::safetensors::Load;
        use std::io::{Read, Seek, SeekFrom};
        let info = self.tensors.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no tensor `{name}`")))?;
        let (start, end) = info.data_offsets;
        let read = |buf: &mut [u8]| -> std::io::Result<()> {
            let mut file = self.file.lock().unwrap();
            file.seek(SeekFrom::Start(self.data_start + start as u64))?;
            file.read_exact(buf)
        };
        if cfg!(target_endian = "little") && info.dtype == safetensors::Dtype::F32 && dev.is_cpu() {
            // straight into the tensor's own buffer: no staging copy
            let mut values = vec![0f32; (end - start) / 4];
            // SAFETY: any bytes are a valid f32; the byte view covers exactly the vector's initialised elements
            read(unsafe { std::slice::from_raw_parts_mut(values.as_mut_ptr() as *mut u8, end - start) })?;
            return Tensor::from_vec(values, info.shape.clone(), dev);
        }
        let mut bytes = vec![0u8; end - start];
        read(&mut bytes)?;
        safetensors::tensor::TensorView::new(info.dtype, info.shape.clone(), &bytes).map_err(candle_core::Error::wrap)?.load(dev)
    }
}

/// Where a strict backend's tensors live: a file on disk or bytes in memory.
enum Storage {
    File(FileTensors),
    Buffer(BufferedSafetensors),
}

impl Storage {
    fn shape(&self, name: &str) -> Option<Vec<usize>> {
        match self {
            Self::File(f) => f.tensors.get(name).map(|t| t.shape.clone()),
            Self::Buffer(st) => st.get(name).ok().map(|v| v.shape().to_vec()),
        }
    }
    fn load(&self, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
        match self {
            Self::File(f) => f.load(name, dev),
            Self::Buffer(st) => st.load(name, dev),
        }
    }
    fn inventory(&self) -> BTreeMap<String, Vec<usize>> {
        match self {
            Self::File(f) => f.tensors.iter().map(|(n, t)| (n.clone(), t.shape.clone())).collect(),
            Self::Buffer(st) => st.tensors().into_iter().map(|(n, v)| (n, v.shape().to_vec())).collect(),
        }
    }
}

/// Strict safetensors backend that records what the network consumed.
pub struct StrictSafetensors {
    file: PathBuf,
    st: Storage,
    used: Arc<Mutex<BTreeSet<String>>>,
}

impl StrictSafetensors {
    pub fn open(file: &Path) -> Result<Self> {
        let st = FileTensors::open(file).with_context(|| format!("{} is not a readable safetensors file", file.display()))?;
        Ok(Self { file: file.to_path_buf(), st: Storage::File(st), used: Default::default() })
    }

    /// [`StrictSafetensors::open`] on a file's bytes; `name` labels errors.
    pub fn from_bytes(bytes: Vec<u8>, name: &str) -> Result<Self> {
        let st = BufferedSafetensors::new(bytes).with_context(|| format!("{name} is not a readable safetensors file"))?;
        Ok(Self { file: PathBuf::from(name), st: Storage::Buffer(st), used: Default::default() })
    }

    /// Names and shapes of every tensor in the file.
    pub fn inventory(&self) -> BTreeMap<String, Vec<usize>> {
        self.st.inventory()
    }

    pub fn used_handle(&self) -> Arc<Mutex<BTreeSet<String>>> {
        self.used.clone()
    }
}

impl SimpleBackend for StrictSafetensors {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let stored = stored_name(name);
        let shape = self.st.shape(&stored).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "{}: missing tensor `{stored}` (expected shape {:?})",
                self.file.display(),
                s.dims()
            ))
        })?;
        if shape != s.dims() {
            return Err(candle_core::Error::Msg(format!(
                "{}: tensor `{stored}` has shape {shape:?}, the model expects {:?}",
                self.file.display(),
                s.dims()
            )));
        }
        self.used.lock().unwrap().insert(stored.to_string());
        self.st.load(&stored, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let stored = stored_name(name);
        self.used.lock().unwrap().insert(stored.to_string());
        self.st.load(&stored, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.st.shape(&stored_name(name)).is_some()
    }
}

/// A VarBuilder over a strict file, plus the check to run once the network is built.
pub struct StrictLoader {
    pub vb: VarBuilder<'static>,
    file: PathBuf,
    inventory: BTreeMap<String, Vec<usize>>,
    used: Arc<Mutex<BTreeSet<String>>>,
}

impl StrictLoader {
    pub fn new(file: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let backend = StrictSafetensors::open(file)?;
        let inventory = backend.inventory();
        let used = backend.used_handle();
        let vb = VarBuilder::from_backend(Box::new(backend), dtype, device.clone());
        Ok(Self { vb, file: file.to_path_buf(), inventory, used })
    }

    /// A strict loader that reads the file through `wrap` (a backend that renames or assembles keys, e.g. HF
    /// Dinov2's layout seen as the backbone's): `finish` still checks that every stored tensor was consumed.
    pub(crate) fn wrapped<B: SimpleBackend + 'static>(
        file: &Path,
        dtype: DType,
        device: &Device,
        wrap: impl FnOnce(StrictSafetensors) -> B,
    ) -> Result<Self> {
        let backend = StrictSafetensors::open(file)?;
        let inventory = backend.inventory();
        let used = backend.used_handle();
        let vb = VarBuilder::from_backend(Box::new(wrap(backend)), dtype, device.clone());
        Ok(Self { vb, file: file.to_path_buf(), inventory, used })
    }

    /// Errors when the file holds tensors the network never asked for.
    pub fn finish(self) -> Result<()> {
        let used = self.used.lock().unwrap();
        let unexpected: Vec<_> = self.inventory.keys().filter(|k| !used.contains(*k)).cloned().collect();
        if !unexpected.is_empty() {
            let shown: Vec<_> = unexpected.iter().take(8).map(|k| format!("{k} {:?}", self.inventory[k])).collect();
            bail!(
                "{}: {} unexpected tensor(s) that this model architecture does not have: {}{}",
                self.file.display(),
                unexpected.len(),
                shown.join(", "),
                if unexpected.len() > 8 { ", ..." } else { "" }
            );
        }
        Ok(())
    }
}

/// Backend that hands out zero-cost broadcast zeros and records every requested (name, shape):
/// how the engine states which keys a preset needs without allocating its weights.
#[derive(Default, Clone)]
pub struct KeyRecorder {
    pub keys: Arc<Mutex<BTreeMap<String, Vec<usize>>>>,
}

impl SimpleBackend for KeyRecorder {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.keys.lock().unwrap().insert(stored_name(name).into_owned(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::Msg(format!("KeyRecorder: `{name}` requested without a shape")))
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

impl KeyRecorder {
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, Device::Cpu)
    }
    pub fn recorded(&self) -> BTreeMap<String, Vec<usize>> {
        self.keys.lock().unwrap().clone()
    }
}

/// Backend that draws every tensor from N(0, std²) with a fixed seed: real-sized networks with random
/// weights for benchmarks and memory checks (LayerNorm weights and LayerScale gammas stay near 1 so
/// activations keep a sane range).
pub struct RandomWeights {
    pub seed: u64,
    pub std: f64,
    counter: std::sync::atomic::AtomicU64,
}

impl RandomWeights {
    pub fn new(seed: u64, std: f64) -> Self {
        Self { seed, std, counter: Default::default() }
    }
    pub fn var_builder(self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self), DType::F32, device.clone())
    }
}

impl SimpleBackend for RandomWeights {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        use rand::{rngs::StdRng, Rng, SeedableRng};
        let k = self.counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut rng = StdRng::seed_from_u64(self.seed ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let n = s.elem_count();
        let unit_like = name.ends_with("gamma") || (s.rank() == 1 && name.contains("norm") && name.ends_with("weight"));
        let data: Vec<f32> = (0..n)
            .map(|_| {
                // Irwin-Hall approximation of a normal: cheap and good enough for timing runs.
                let z: f64 = (0..4).map(|_| rng.random::<f64>()).sum::<f64>() - 2.0;
                let v = z * self.std * 1.732;
                if unit_like { 1.0 + v as f32 } else { v as f32 }
            })
            .collect();
        Tensor::from_vec(data, s, dev)?.to_dtype(dtype)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::Msg(format!("RandomWeights: `{name}` requested without a shape")))
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The trainable parameters handed out by a [`Trainable`] backend, by stored name (one `Var` per key: the
/// release's shared LayerNorm, read under four names, is one parameter).
#[derive(Clone, Default)]
pub struct TrainableVars(Arc<Mutex<BTreeMap<String, candle_core::Var>>>);

impl TrainableVars {
    pub fn named(&self) -> Vec<(String, candle_core::Var)> {
        self.0.lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    }
    pub fn len(&self) -> usize {
        self.0.lock().unwrap().len()
    }
    pub fn vars(&self) -> Vec<candle_core::Var> {
        self.0.lock().unwrap().values().cloned().collect()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn get(&self, name: &str) -> Option<candle_core::Var> {
        self.0.lock().unwrap().get(name).cloned()
    }
    /// A VarBuilder over the same storage, detached: a network built from it records no graph and takes every fast
    /// path (the evaluation mode of a model being trained).
    pub fn detached_var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        let map = self.0.lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
        VarBuilder::from_backend(Box::new(Detached(map)), dtype, device.clone())
    }
}

/// Detached copies (sharing storage) of trainable tensors, looked up by stored name.
struct Detached(BTreeMap<String, Tensor>);

impl SimpleBackend for Detached {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.dims() != s.dims() {
            candle_core::bail!("`{name}` is {:?}, requested {:?}", t.dims(), s.dims());
        }
        Ok(t)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.0.get(stored_name(name).as_ref()).ok_or_else(|| candle_core::Error::Msg(format!("no trained tensor `{name}`")))?;
        t.to_dtype(dtype)?.to_device(dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_key(stored_name(name).as_ref())
    }
}

/// Wraps any weight backend so that every tensor it hands out is a trainable `Var` (the network built from it
/// tracks gradients), one per stored key.
pub struct Trainable<B> {
    inner: B,
    vars: TrainableVars,
}

impl<B: SimpleBackend + 'static> Trainable<B> {
    pub fn new(inner: B) -> (Self, TrainableVars) {
        let vars = TrainableVars::default();
        (Self { inner, vars: vars.clone() }, vars)
    }
    pub fn var_builder(self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self), dtype, device.clone())
    }
}

impl<B: SimpleBackend> SimpleBackend for Trainable<B> {
    fn get(&self, s: Shape, name: &str, init: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let key = stored_name(name).into_owned();
        if let Some(v) = self.vars.0.lock().unwrap().get(&key) {
            if v.dims() != s.dims() {
                candle_core::bail!("`{key}` requested as {:?} and as {:?}", v.dims(), s.dims());
            }
            return Ok(v.as_tensor().clone());
        }
        let var = candle_core::Var::from_tensor(&self.inner.get(s, name, init, dtype, dev)?)?;
        self.vars.0.lock().unwrap().insert(key, var.clone());
        Ok(var.as_tensor().clone())
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.inner.get_unchecked(name, dtype, dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.contains_tensor(name)
    }
}

impl StrictLoader {
    /// A strict loader whose tensors are trainable `Var`s.
    pub fn trainable(file: &Path, dtype: DType, device: &Device) -> Result<(Self, TrainableVars)> {
        let backend = StrictSafetensors::open(file)?;
        let inventory = backend.inventory();
        let used = backend.used_handle();
        let (backend, vars) = Trainable::new(backend);
        let vb = backend.var_builder(dtype, device);
        Ok((Self { vb, file: file.to_path_buf(), inventory, used }, vars))
    }
}

#[cfg(test)]
mod trainable_tests {
    use super::*;

    #[test]
    fn one_var_per_stored_key_and_gradients_flow() {
        let (backend, vars) = Trainable::new(RandomWeights::new(1, 0.1));
        let vb = backend.var_builder(DType::F64, &Device::Cpu);
        let a = vb.get(4, "head.scratch.output_conv2_aux.0.2.weight").unwrap();
        let b = vb.get(4, "head.scratch.output_conv2_aux.3.2.weight").unwrap();
        assert_eq!(vars.len(), 1, "the aliased LayerNorm must be one parameter");
        assert_eq!(a.id(), b.id());
        assert!(vb.get(5, "head.scratch.output_conv2_aux.2.2.weight").is_err(), "shape conflicts are errors");
        let g = (a.sum_all().unwrap() + b.sum_all().unwrap()).unwrap().backward().unwrap();
        let var = vars.get("head.scratch.output_conv2_aux.0.2.weight").unwrap();
        assert_eq!(g.get(var.as_tensor()).unwrap().to_vec1::<f64>().unwrap(), vec![2.0; 4]);
    }
}

#[cfg(all(test, target_os = "linux"))]
mod file_tests {
    use super::*;

    /// Resident kilobytes of `file`'s maps in this process (`/proc/self/smaps`).
    fn resident_kib(file: &Path) -> usize {
        let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap();
        let name = file.canonicalize().unwrap().display().to_string();
        let mut inside = false;
        let mut kib = 0;
        for line in smaps.lines() {
            if line.contains('-') && line.split_whitespace().nth(1).is_some_and(|perms| perms.len() == 4) {
                inside = line.ends_with(&name);
            } else if inside && line.starts_with("Rss:") {
                kib += line.split_whitespace().nth(1).unwrap().parse::<usize>().unwrap();
            }
        }
        kib
    }

    /// Weights read from a file leave none of its pages resident in this process (no map holding a second copy of
    /// every weight while the model is built).
    #[test]
    fn loaded_tensors_leave_no_resident_file_pages() {
        let dir = std::env::temp_dir().join(format!("nodrift3r-weights-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("w.safetensors");
        let tensors: Vec<(String, Tensor)> =
            (0..4).map(|i| (format!("t{i}"), Tensor::full(i as f32, (256, 1024), &Device::Cpu).unwrap())).collect();
        candle_core::safetensors::save(&tensors.iter().cloned().collect(), &file).unwrap();
        let vb = VarBuilder::from_backend(Box::new(StrictSafetensors::open(&file).unwrap()), DType::F32, Device::Cpu);
        let mut loaded = Vec::new();
        for (name, t) in &tensors {
            let back = vb.get((256, 1024), name).unwrap();
            assert_eq!(back.to_vec2::<f32>().unwrap(), t.to_vec2::<f32>().unwrap(), "{name}");
            loaded.push(back);
        }
        // 4 MiB read through the map: what stays resident is at most the header's page and its neighbour
        let kib = resident_kib(&file);
        assert!(kib <= 8, "{kib} KiB of the 4 MiB file stay resident after loading");
        drop(vb);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Stored dtypes convert on load; a cut-off file is refused at open, naming the file.
    #[test]
    fn other_dtypes_load_and_a_truncated_file_is_refused() {
        let dir = std::env::temp_dir().join(format!("nodrift3r-weights-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("w.safetensors");
        let values: Vec<f32> = (0..64).map(|i| i as f32 * 0.25).collect();
        let t = Tensor::from_vec(values.clone(), (8, 8), &Device::Cpu).unwrap().to_dtype(DType::F16).unwrap();
        candle_core::safetensors::save(&[("w".to_string(), t)].into_iter().collect(), &file).unwrap();
        let vb = VarBuilder::from_backend(Box::new(StrictSafetensors::open(&file).unwrap()), DType::F32, Device::Cpu);
        assert_eq!(vb.get((8, 8), "w").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), values);
        let e = vb.get((4, 16), "w").unwrap_err().to_string();
        assert!(e.contains("has shape [8, 8]") && e.contains("w.safetensors"), "{e}");
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, &bytes[..bytes.len() - 10]).unwrap();
        let e = format!("{:#}", StrictSafetensors::open(&file).err().unwrap());
        assert!(e.contains("w.safetensors") && e.contains("truncated"), "{e}");
        std::fs::write(&file, &bytes[..6]).unwrap();
        assert!(format!("{:#}", StrictSafetensors::open(&file).err().unwrap()).contains("too short"));
        // a shape whose byte count overflows is a damaged file, not a panic
        let header = br#"{"w":{"dtype":"F32","shape":[4611686018427387904,8],"data_offsets":[0,4]}}"#;
        let mut damaged = (header.len() as u64).to_le_bytes().to_vec();
        damaged.extend_from_slice(header);
        damaged.extend_from_slice(&[0; 4]);
        std::fs::write(&file, &damaged).unwrap();
        let e = format!("{:#}", StrictSafetensors::open(&file).err().unwrap());
        assert!(e.contains("w.safetensors is not a readable safetensors file"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
