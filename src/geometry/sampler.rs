//! Random index sources for the ray → pose RANSAC.
//!
//! The reference draws every random choice as `torch.randperm(n)[:k]` from torch's global
//! generator, in this order: 100 hypothesis rows (`randperm(n_sample)[:8]`, shared by all
//! views), then, for each view whose best hypothesis has more than 8000 inliers,
//! `randperm(keep_len)[:8000]`. The solver asks a [`RansacSampler`] for exactly these calls.
//! Two sources exist:
//! * [`RecordedPermutations`]: replays permutations recorded from the reference (tests);
//! * [`SeededSampler`]: a reproducible generator for users (the reference itself is not
//!   seeded, so there is no stream to match; only the shapes and the distribution —
//!   uniformly random distinct indices — are the same).

use super::numpy_rng::NumpyPcg64;
use anyhow::{bail, ensure, Result};
use std::collections::VecDeque;

/// One `torch.randperm(n)[:k]` call: k distinct indices in 0..n.
pub trait RansacSampler {
    fn randperm_prefix(&mut self, n: usize, k: usize) -> Result<Vec<usize>>;
}

/// Replays recorded `torch.randperm` outputs in call order.
///
/// Each entry is a full recorded permutation of 0..n (or at least its first k values).
/// A call whose `n` differs from the next recording's length is an error: it means the
/// solver and the recording disagree about the call sequence.
#[derive(Clone, Debug, Default)]
pub struct RecordedPermutations {
    queue: VecDeque<Vec<usize>>,
    /// Population size each recording was drawn from (its length for full permutations).
    sizes: VecDeque<usize>,
}

impl RecordedPermutations {
    /// Full recorded permutations, in the order the reference drew them.
    pub fn from_permutations(perms: Vec<Vec<usize>>) -> Result<Self> {
        let mut out = Self::default();
        for (k, p) in perms.into_iter().enumerate() {
            let n = p.len();
            let mut seen = vec![false; n];
            for &v in &p {
                ensure!(v < n && !seen[v], "recorded randperm #{k} is not a permutation of 0..{n}");
                seen[v] = true;
            }
            out.sizes.push_back(n);
            out.queue.push_back(p);
        }
        Ok(out)
    }

    /// The reference's recorded `[n_iter, 8]` hypothesis table (drawn from `randperm(n_sample)`)
    /// followed by full permutations for the later (inlier subsample) calls.
    pub fn from_table_and_permutations(
        table: &[Vec<usize>],
        n_sample: usize,
        later: Vec<Vec<usize>>,
    ) -> Result<Self> {
        let mut out = Self::default();
        for (r, row) in table.iter().enumerate() {
            ensure!(
                row.iter().all(|&v| v < n_sample),
                "recorded hypothesis row {r} has an index >= n_sample {n_sample}"
            );
            out.sizes.push_back(n_sample);
            out.queue.push_back(row.clone());
        }
        let rest = Self::from_permutations(later)?;
        out.sizes.extend(rest.sizes);
        out.queue.extend(rest.queue);
        Ok(out)
    }

    /// Recordings not consumed yet.
    pub fn remaining(&self) -> usize {
        self.queue.len()
    }
}

impl RansacSampler for RecordedPermutations {
    fn randperm_prefix(&mut self, n: usize, k: usize) -> Result<Vec<usize>> {
        let (Some(p), Some(size)) = (self.queue.pop_front(), self.sizes.pop_front()) else {
            bail!("recorded randperm tables exhausted (asked for randperm({n})[:{k}])");
        };
        ensure!(
            size == n,
            "recorded randperm was drawn from {size} values, the solver asks for randperm({n})"
        );
        ensure!(p.len() >= k.min(n), "recorded randperm has {} values, need {k}", p.len());
        Ok(p[..k.min(n)].to_vec())
    }
}

/// Default seed of [`SeededSampler::default`].
pub const DEFAULT_RANSAC_SEED: u64 = 42;

/// Reproducible sampler: a partial Fisher–Yates shuffle driven by numpy's PCG64 stream
/// (`np.random.default_rng(seed)`), so a run is repeatable across platforms and versions.
#[derive(Clone, Debug)]
pub struct SeededSampler {
    rng: NumpyPcg64,
}

impl SeededSampler {
    pub fn new(seed: u64) -> Self {
        SeededSampler { rng: NumpyPcg64::from_seed(seed) }
    }
}

impl Default for SeededSampler {
    fn default() -> Self {
        Self::new(DEFAULT_RANSAC_SEED)
    }
}

impl RansacSampler for SeededSampler {
    fn randperm_prefix(&mut self, n: usize, k: usize) -> Result<Vec<usize>> {
        ensure!((n as u64) < u32::MAX as u64, "randperm({n}) is beyond the sampler's range");
        let k = k.min(n);
        // Sparse partial Fisher-Yates: only the touched slots are stored.
        let mut swapped = std::collections::HashMap::<usize, usize>::new();
        let mut out = Vec::with_capacity(k);
        for i in 0..k {
            let j = i + self.rng.next_bounded(n - i);
            let vj = *swapped.get(&j).unwrap_or(&j);
            let vi = *swapped.get(&i).unwrap_or(&i);
            swapped.insert(j, vi);
            out.push(vj);
        }
        Ok(out)
    }
}
