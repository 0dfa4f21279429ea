//! Training checkpoints under `OUT/checkpoints/step-NNNNNNN/`: the trainable weights, the optimizer moments and a
//! `state.json` (step, seed, the run's settings). A checkpoint is written into a hidden temporary folder and renamed
//! into place when complete, so a process killed mid-write leaves the previous checkpoint as the newest complete
//! one; temporary folders are swept on the next start.
//!
//! The random state needs no serialising: every step draws from its own generator seeded by `(seed, step)`
//! ([`step_rng`]), so a resumed run draws exactly what an uninterrupted one would.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use rand::{rngs::StdRng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::optimizer::AdamW;
use crate::weights::TrainableVars;

const WEIGHTS: &str = "weights.safetensors";
const OPTIMIZER: &str = "optimizer.safetensors";
const STATE: &str = "state.json";

/// The generator of step `step` (and of the `sub`-th draw group in it: accumulation micro-steps, ranks).
pub fn step_rng(seed: u64, step: usize, sub: u64) -> StdRng {
    // splitmix-style mixing so neighbouring steps get unrelated streams
    let mut z = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ sub.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    StdRng::seed_from_u64(z ^ (z >> 31))
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// steps completed
    pub step: usize,
    pub seed: u64,
    /// the settings that must agree for a resume to continue the same run (see `finetune`)
    pub run: serde_json::Value,
}

fn step_dir(root: &Path, step: usize) -> PathBuf {
    root.join(format!("step-{step:07}"))
}

/// Writes checkpoint `state.step` and keeps the newest `keep` complete ones.
pub fn save(root: &Path, vars: &TrainableVars, opt: &AdamW, state: &CheckpointState, keep: usize) -> Result<PathBuf> {
    std::fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
    let dest = step_dir(root, state.step);
    let tmp = root.join(format!(".step-{:07}.tmp", state.step));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let write = || -> Result<()> {
        let weights: HashMap<String, Tensor> = vars.named().into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
        candle_core::safetensors::save(&weights, tmp.join(WEIGHTS))?;
        let moments: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        candle_core::safetensors::save(&moments, tmp.join(OPTIMIZER))?;
        std::fs::write(tmp.join(STATE), serde_json::to_string_pretty(state)?)?;
        for f in [WEIGHTS, OPTIMIZER, STATE] {
            std::fs::File::open(tmp.join(f))?.sync_all()?;
        }
        if dest.exists() {
            std::fs::remove_dir_all(&dest)?;
        }
        std::fs::rename(&tmp, &dest)?;
        Ok(())
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e.context(format!("cannot write checkpoint {}", dest.display())));
    }
    let mut all = list(root)?;
    while all.len() > keep.max(1) {
        let (_, old) = all.remove(0);
        let _ = std::fs::remove_dir_all(old);
    }
    Ok(dest)
}

/// Complete checkpoints, oldest first; removes the leftovers of interrupted writes.
pub fn list(root: &Path) -> Result<Vec<(usize, PathBuf)>> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(root) else { return Ok(out) };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(".step-") && name.ends_with(".tmp") {
            let _ = std::fs::remove_dir_all(e.path());
        } else if let Some(n) = name.strip_prefix("step-").and_then(|n| n.parse::<usize>().ok()) {
            if e.path().join(STATE).is_file() {
                out.push((n, e.path()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Loads the newest complete checkpoint into `vars` and `opt`; `None` when there is none.
pub fn restore_latest(root: &Path, vars: &TrainableVars, opt: &mut AdamW) -> Result<Option<CheckpointState>> {
    let Some((_, dir)) = list(root)?.pop() else { return Ok(None) };
    let state_file = dir.join(STATE);
    let state: CheckpointState = serde_json::from_str(&std::fs::read_to_string(&state_file).with_context(|| format!("cannot read {}", state_file.display()))?)
        .with_context(|| format!("{} is not a checkpoint state", state_file.display()))?;
    let weights = load_map(&dir.join(WEIGHTS))?;
    for (name, var) in vars.named() {
        let t = weights.get(&name).with_context(|| format!("{}: no tensor `{name}`", dir.join(WEIGHTS).display()))?;
        if t.dims() != var.dims() {
            bail!("{}: `{name}` is {:?}, the model's {:?}", dir.join(WEIGHTS).display(), t.dims(), var.dims());
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    opt.load_state(&load_map(&dir.join(OPTIMIZER))?, state.step).with_context(|| format!("restoring {}", dir.join(OPTIMIZER).display()))?;
    Ok(Some(state))
}

fn load_map(file: &Path) -> Result<BTreeMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(file, &Device::Cpu).with_context(|| format!("cannot read {}", file.display()))?.into_iter().collect())
}
