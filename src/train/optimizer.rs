//! AdamW with parameter groups, global-norm gradient clipping and a state that can be saved and restored.
//!
//! The update is candle-nn's `AdamW` step, operation for operation (decoupled weight decay `θ ← θ(1 − lr·λ)`, bias-
//! corrected moments, `ε` outside the square root; a test checks they give bit-identical parameters). It is
//! re-stated here because candle-nn keeps its moments private, and a resumable run must save them.

use std::collections::BTreeMap;

use anyhow::{ensure, Context, Result};
use candle_core::{backprop::GradStore, DType, Tensor, Var};

/// Gradients by parameter name: what accumulation adds up and a data-parallel world averages.
pub type Gradients = BTreeMap<String, Tensor>;

/// The named gradients of `params` in a backward's store (detached; parameters without one are absent).
pub fn named_gradients(store: &GradStore, params: &[(String, Var)]) -> Gradients {
    params.iter().filter_map(|(n, v)| store.get(v.as_tensor()).map(|g| (n.clone(), g.detach()))).collect()
}

/// Adds `more` into `acc` (gradient accumulation).
pub fn accumulate(acc: &mut Gradients, more: Gradients) -> Result<()> {
    for (name, g) in more {
        let sum = match acc.remove(&name) {
            Some(a) => (a + g)?,
            None => g,
        };
        acc.insert(name, sum);
    }
    Ok(())
}

/// One parameter with its moments.
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    group: usize,
    decay: bool,
}

/// Hyper-parameters of a group (the learning rate is set per step by the schedule, as a multiple of `lr`).
#[derive(Clone, Debug, PartialEq)]
pub struct Group {
    pub name: String,
    pub lr: f64,
    pub weight_decay: f64,
}

pub struct AdamW {
    slots: Vec<Slot>,
    groups: Vec<Group>,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    step: usize,
}

/// What one optimizer step saw.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStats {
    /// global L2 norm of the gradients before clipping
    pub grad_norm: f64,
    /// factor the gradients were multiplied by (1 when not clipped)
    pub clip_scale: f64,
}

impl AdamW {
    /// `params`: (name, var, group index). Weight decay applies to matrices and kernels (rank >= 2), not to
    /// biases, norms, tokens' scalars or layer scales: decaying those towards zero changes what the network computes
    /// rather than regularising it.
    pub fn new(params: Vec<(String, Var, usize)>, groups: Vec<Group>) -> Result<Self> {
        let mut slots = Vec::with_capacity(params.len());
        for (name, var, group) in params {
            ensure!(group < groups.len(), "parameter `{name}` in group {group} of {}", groups.len());
            let m = var.as_tensor().zeros_like()?;
            let v = var.as_tensor().zeros_like()?;
            let decay = var.rank() >= 2;
            slots.push(Slot { name, var, m, v, group, decay });
        }
        Ok(Self { slots, groups, beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0 })
    }

    pub fn steps_taken(&self) -> usize {
        self.step
    }

    pub fn groups(&self) -> &[Group] {
        &self.groups
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Names of the parameters that `grads` has no gradient for (a trainable path that stopped receiving one).
    pub fn missing_gradients(&self, grads: &Gradients) -> Vec<String> {
        self.slots.iter().filter(|s| !grads.contains_key(&s.name)).map(|s| s.name.clone()).collect()
    }

    /// (name, var) of every optimised parameter.
    pub fn params(&self) -> Vec<(String, Var)> {
        self.slots.iter().map(|s| (s.name.clone(), s.var.clone())).collect()
    }

    /// One update with each group's learning rate multiplied by `lr_factor`, after scaling every gradient by
    /// `grad_scale` (e.g. 1/accumulation steps) and clipping the global norm to `max_norm` (`None`: no clipping).
    pub fn step(&mut self, grads: &Gradients, lr_factor: f64, grad_scale: f64, max_norm: Option<f64>) -> Result<StepStats> {
        // one sum per tensor on its device, then one copy of all of them to the host (the step's one sync: the
        // norm decides the clipping), added in slot order as before
        let sums: Vec<Tensor> =
            self.slots.iter().filter_map(|s| grads.get(&s.name)).map(|g| g.to_dtype(DType::F64)?.sqr()?.sum_all()).collect::<candle_core::Result<_>>()?;
        let sq: f64 = if sums.is_empty() { 0.0 } else { Tensor::stack(&sums, 0)?.to_vec1::<f64>()?.iter().sum() };
        let grad_norm = sq.sqrt() * grad_scale;
        if !grad_norm.is_finite() {
            let bad: Vec<&str> = self
                .slots
                .iter()
                .filter(|s| grads.get(&s.name).is_some_and(|g| !g.to_dtype(DType::F64).and_then(|g| g.sum_all()).and_then(|v| v.to_scalar::<f64>()).is_ok_and(|v| v.is_finite())))
                .map(|s| s.name.as_str())
                .collect();
            anyhow::bail!("the gradient is not finite (norm {grad_norm}) in {} tensor(s): {}", bad.len(), bad.iter().take(6).cloned().collect::<Vec<_>>().join(", "));
        }
        let clip_scale = match max_norm {
            Some(c) if grad_norm > c => c / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let scale = grad_scale * clip_scale;
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let scale_m = 1.0 / (1.0 - b1.powi(self.step as i32));
        let scale_v = 1.0 / (1.0 - b2.powi(self.step as i32));
        for s in self.slots.iter_mut() {
            let Some(g) = grads.get(&s.name) else { continue };
            let g = if scale == 1.0 { g.clone() } else { (g * scale)? };
            let group = &self.groups[s.group];
            let lr = group.lr * lr_factor;
            let lambda = if s.decay { group.weight_decay } else { 0.0 };
            let m = ((&s.m * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&s.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let adjusted = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + self.eps)?)?;
            let theta = (s.var.as_tensor() * (1.0 - lr * lambda))?;
            s.var.set(&(theta - (adjusted * lr)?)?)?;
            s.m = m;
            s.v = v;
        }
        Ok(StepStats { grad_norm, clip_scale })
    }

    /// The moments by parameter name (`m.NAME`, `v.NAME`) for a checkpoint.
    pub fn state_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.clone());
            out.insert(format!("v.{}", s.name), s.v.clone());
        }
        out
    }

    /// Restores moments saved by [`state_tensors`](Self::state_tensors) and the step count.
    pub fn load_state(&mut self, tensors: &BTreeMap<String, Tensor>, step: usize) -> Result<()> {
        for s in self.slots.iter_mut() {
            for (prefix, slot) in [("m", &mut s.m), ("v", &mut s.v)] {
                let key = format!("{prefix}.{}", s.name);
                let t = tensors.get(&key).with_context(|| format!("the optimizer state has no `{key}`"))?;
                ensure!(t.dims() == slot.dims(), "optimizer state `{key}` is {:?}, the parameter {:?}", t.dims(), slot.dims());
                *slot = t.to_dtype(slot.dtype())?.to_device(slot.device())?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Linear warm-up from 0 to 1 over `warmup` steps, then a cosine from 1 to `final_factor`, as a factor of the
/// base learning rates. `step` counts from 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LrSchedule {
    pub warmup: usize,
    pub total: usize,
    pub final_factor: f64,
}

impl LrSchedule {
    pub fn factor(&self, step: usize) -> f64 {
        if step < self.warmup {
            return (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((step - self.warmup) as f64 / span).min(1.0);
        self.final_factor + (1.0 - self.final_factor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;

    fn loss(w: &Var, b: &Var) -> Tensor {
        let x = Tensor::new(&[[1.0f32, -2.0], [0.5, 3.0], [2.0, 1.0]], &Device::Cpu).unwrap();
        let y = x.matmul(&w.as_tensor().t().unwrap()).unwrap().broadcast_add(b.as_tensor()).unwrap();
        (y.sqr().unwrap().sum_all().unwrap() - y.sum_all().unwrap()).unwrap()
    }

    #[test]
    fn same_updates_as_candle_nn_adamw() {
        let init_w = Tensor::new(&[[0.3f32, -0.7], [1.1, 0.2]], &Device::Cpu).unwrap();
        let (w1, w2) = (Var::from_tensor(&init_w).unwrap(), Var::from_tensor(&init_w).unwrap());
        let zero_b = Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap();
        let (b1, b2) = (Var::from_tensor(&zero_b).unwrap(), Var::from_tensor(&zero_b).unwrap());
        let params = candle_nn::ParamsAdamW { lr: 0.01, weight_decay: 0.1, ..Default::default() };
        // candle-nn decays every tensor; ours decays matrices only, so compare on the matrix with the bias frozen.
        let mut reference = candle_nn::AdamW::new(vec![w1.clone()], params).unwrap();
        let group = Group { name: "all".into(), lr: 0.01, weight_decay: 0.1 };
        let mut ours = AdamW::new(vec![("w".into(), w2.clone(), 0)], vec![group]).unwrap();
        for _ in 0..5 {
            reference.backward_step(&loss(&w1, &b1)).unwrap();
            let named = named_gradients(&loss(&w2, &b2).backward().unwrap(), &[("w".into(), w2.clone())]);
            ours.step(&named, 1.0, 1.0, None).unwrap();
        }
        assert_eq!(w1.as_tensor().to_vec2::<f32>().unwrap(), w2.as_tensor().to_vec2::<f32>().unwrap());
    }

    #[test]
    fn clipping_bounds_the_global_norm_and_state_round_trips() {
        let w = Var::from_tensor(&Tensor::new(&[[3.0f64, 4.0]], &Device::Cpu).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[0.5f64], &Device::Cpu).unwrap()).unwrap();
        let groups = vec![Group { name: "g".into(), lr: 0.1, weight_decay: 0.0 }];
        let mut opt = AdamW::new(vec![("w".into(), w.clone(), 0), ("b".into(), b.clone(), 0)], groups.clone()).unwrap();
        let store = (w.as_tensor().sqr().unwrap().sum_all().unwrap() + b.as_tensor().sum_all().unwrap()).unwrap().backward().unwrap();
        let grads = named_gradients(&store, &opt.params());
        assert!(opt.missing_gradients(&grads).is_empty());
        let stats = opt.step(&grads, 1.0, 0.5, Some(1.0)).unwrap();
        // gradients (6, 8, 1) scaled by 0.5: norm 0.5 * sqrt(101)
        assert!((stats.grad_norm - 0.5 * 101f64.sqrt()).abs() < 1e-12);
        assert!((stats.clip_scale * stats.grad_norm - 1.0).abs() < 1e-5);
        let saved = opt.state_tensors();
        let mut other = AdamW::new(vec![("w".into(), w.clone(), 0), ("b".into(), b.clone(), 0)], groups).unwrap();
        other.load_state(&saved, opt.steps_taken()).unwrap();
        assert_eq!(other.state_tensors()["m.w"].to_vec2::<f64>().unwrap(), saved["m.w"].to_vec2::<f64>().unwrap());
        assert_eq!(other.steps_taken(), 1);
        assert!(other.load_state(&BTreeMap::new(), 1).unwrap_err().to_string().contains("m.w"));
    }

    #[test]
    fn warmup_then_cosine() {
        let s = LrSchedule { warmup: 10, total: 110, final_factor: 0.1 };
        assert!((s.factor(0) - 0.1).abs() < 1e-12);
        assert!((s.factor(9) - 1.0).abs() < 1e-12);
        assert!((s.factor(10) - 1.0).abs() < 1e-12);
        assert!((s.factor(60) - 0.55).abs() < 1e-12);
        assert!((s.factor(110) - 0.1).abs() < 1e-12);
        assert!((1..200).all(|t| t < 10 || s.factor(t) <= s.factor(t - 1)));
    }
}
