//! Loop retrieval for long sequences (design/STREAMING.md): one global descriptor per frame from DINOv2 tokens,
//! each frame's most similar frames far enough away in time, non-maximum suppression over those pairs, and the
//! frames of the loop chunk that the network runs again on each loop. The recipe and its defaults are
//! DA3-Streaming's / VGGT-Long's `loop_detector.py` (SALAD descriptors, faiss inner product, top-5, similarity
//! > 0.85, frame gap > 10, NMS over 25 frames; loop chunks of 2 x 20 frames from `sim3utils.get_frame_range`).
//!
//! Where this module departs from that code, on purpose:
//! - **Top-k among the allowed frames.** The reference takes faiss's top-k over all frames and then drops the
//!   neighbours closer than the gap; in a dense video a frame's k nearest descriptors are its temporal neighbours,
//!   so nothing would survive. Here the k best are chosen among the frames the gap allows.
//! - **NMS on both ends.** A candidate is dropped when a stronger kept candidate has *both* ends within
//!   `suppression` frames of its ends. The reference drops a candidate when *either* end lies near a kept loop's
//!   ends, so a place seen three times (frames 100, 500, 900) keeps one loop of the three; here it keeps all three,
//!   which a pose graph can use.
//! - **Loop chunk order.** [`loop_chunk_frames`] lists the frames in ascending order (the reference puts the later
//!   end's window first).
//!
//! **GeM on signed ViT features.** [`gem_pool`] is the GeM paper's definition, clamping at `eps` before the power:
//! `(mean_i max(x_i, eps)^p)^(1/p)` per channel with eps = 1e-6, what the public GeM layers compute
//! (`avg_pool(x.clamp(min=eps).pow(p)).pow(1/p)`, cnnimageretrieval-pytorch and the VPR code after it). A
//! channel's negative activations therefore count as nothing (it pools the positive part, ReLU-like), and the
//! result stays a true power mean: between the mean (p = 1) and the max (p -> inf) of the clamped values, and
//! scale-equivariant. The alternatives were rejected: pooling |x| makes opposite directions of the residual
//! stream (x and -x) indistinguishable; shifting by each image's minimum makes a descriptor depend on that image's
//! outlier token, so frames stop being comparable (a fixed shift would need statistics we do not have); a signed
//! power mean (sign(x)|x|^p) with odd p cancels a symmetric channel to 0 however strongly it fires. The sign
//! information GeM drops is what [`Descriptor::Cls`] keeps.
//!
//! **Calibration.** The 0.85 threshold was tuned for SALAD. Clamped GeM descriptors are non-negative (cosines lie
//! in [0, 1]) and DINOv2 features share a large common component, so unrelated frames of one scene can score above
//! 0.85; [`centre_descriptors`] removes the sequence's mean before the search. Likewise, `min_gap` = 10 frames is
//! KITTI's (~1 m per frame); in a dense video frames 11 apart show the same view, so set the gap to about a chunk.

use std::ops::Range;

use anyhow::{bail, ensure, Context, Result};
use rayon::prelude::*;

/// The global descriptor of a frame, from its final-layernorm DINOv2 tokens.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Descriptor {
    /// the CLS token (HF's `pooler_output`, what `Dinov2::global_features` gives)
    Cls,
    /// generalised-mean pooling of the patch tokens, per channel `(mean_i max(x_i, eps)^p)^(1/p)` ([`gem_pool`])
    Gem { p: f32 },
}

impl Default for Descriptor {
    fn default() -> Self {
        Self::Gem { p: 3.0 }
    }
}

impl std::str::FromStr for Descriptor {
    type Err = anyhow::Error;
    /// `cls`, `gem` (p = 3) or `gem:P`.
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "cls" => Self::Cls,
            "gem" => Self::default(),
            _ => match s.strip_prefix("gem:") {
                Some(p) => {
                    let p: f32 = p.parse().with_context(|| format!("descriptor `{s}`: the GeM power is not a number"))?;
                    ensure!(p.is_finite() && p > 0.0, "descriptor `{s}`: the GeM power must be positive");
                    Self::Gem { p }
                }
                None => bail!("unknown descriptor `{s}` (cls | gem | gem:P)"),
            },
        })
    }
}

/// The clamp of [`gem_pool`]: values below it count as `GEM_EPS`.
pub const GEM_EPS: f32 = 1e-6;

impl Descriptor {
    /// The L2-normalised descriptor of one image from its final-layernorm tokens: `(1 + patches) x dim` values,
    /// row-major, the CLS token first (one image of `Dinov2::forward`'s `[B, 1 + Np, D]`).
    pub fn compute(&self, tokens: &[f32], dim: usize) -> Result<Vec<f32>> {
        ensure!(dim > 0, "a descriptor needs at least one channel");
        ensure!(
            !tokens.is_empty() && tokens.len().is_multiple_of(dim),
            "{} token values are not a whole number of {dim}-channel tokens",
            tokens.len()
        );
        if let Some(k) = tokens.iter().position(|x| !x.is_finite()) {
            bail!("token {} channel {} is {}", k / dim, k % dim, tokens[k]);
        }
        let count = tokens.len() / dim;
        let mut v = match *self {
            Self::Cls => tokens[..dim].to_vec(),
            Self::Gem { p } => {
                ensure!(p.is_finite() && p > 0.0, "the GeM power {p} is not positive");
                ensure!(count >= 2, "GeM pools patch tokens, and these tokens hold only the CLS token");
                gem_pool(&tokens[dim..], count - 1, dim, p)
            }
        };
        l2_normalise(&mut v);
        ensure!(v.iter().any(|&x| x != 0.0), "the {self:?} descriptor is zero and has no direction");
        Ok(v)
    }
}

/// Generalised-mean pooling over `tokens` rows of `dim` channels: per channel `(mean_i max(x_i, eps)^p)^(1/p)`
/// with `eps` = [`GEM_EPS`] (the GeM paper's clamp; see the module notes for why on signed features). A channel
/// that is never above `eps` gives `eps`. Each channel is scaled by its maximum before the power, so no p
/// overflows; integer p up to 16 use repeated products.
///
/// # Panics
/// When `patch_tokens.len() != tokens * dim`, either is 0, or `p` is not a positive finite number. Values must be
/// finite ([`Descriptor::compute`] checks all of this and returns errors instead).
pub fn gem_pool(patch_tokens: &[f32], tokens: usize, dim: usize, p: f32) -> Vec<f32> {
    assert!(
        tokens > 0 && dim > 0 && patch_tokens.len() == tokens * dim,
        "gem_pool: {} values are not {tokens} tokens x {dim} channels",
        patch_tokens.len()
    );
    assert!(p.is_finite() && p > 0.0, "gem_pool: the power {p} is not positive and finite");
    let mut max = vec![GEM_EPS; dim];
    for row in patch_tokens.chunks_exact(dim) {
        for (m, &x) in max.iter_mut().zip(row) {
            *m = m.max(x);
        }
    }
    let inv: Vec<f32> = max.iter().map(|m| 1.0 / m).collect();
    let integer = (p.fract() == 0.0 && p <= 16.0).then_some(p as i32);
    let mut acc = vec![0f64; dim];
    for row in patch_tokens.chunks_exact(dim) {
        for ((a, &x), &s) in acc.iter_mut().zip(row).zip(&inv) {
            let r = x.max(GEM_EPS) * s; // in (0, 1]
            *a += match integer {
                Some(k) => r.powi(k),
                None => r.powf(p),
            } as f64;
        }
    }
    acc.iter().zip(&max).map(|(&a, &m)| ((a / tokens as f64).powf(1.0 / p as f64) * m as f64) as f32).collect()
}

/// Scales `v` to unit Euclidean length (accumulated in f64). A zero or non-finite vector is left as it is.
pub fn l2_normalise(v: &mut [f32]) {
    let norm = v.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
    if norm > 0.0 && norm.is_finite() {
        let inv = 1.0 / norm;
        for x in v {
            *x = (*x as f64 * inv) as f32;
        }
    }
}

/// Subtracts the sequence's mean descriptor from every descriptor and L2-normalises them again, so that the
/// component all frames share (the scene, DINOv2's common direction) no longer counts in their cosines and a
/// threshold separates revisits from mere same-scene frames. Needs two frames or more of one length; an error
/// names a frame whose centred descriptor is zero (it equals the mean: all frames alike).
pub fn centre_descriptors(descriptors: &mut [Vec<f32>]) -> Result<()> {
    ensure!(descriptors.len() >= 2, "centring needs two descriptors or more, not {}", descriptors.len());
    let dim = descriptors[0].len();
    for (i, d) in descriptors.iter().enumerate() {
        ensure!(d.len() == dim, "frame {i}'s descriptor has {} values, frame 0's {dim}", d.len());
    }
    let mut mean = vec![0f64; dim];
    for d in descriptors.iter() {
        for (m, &x) in mean.iter_mut().zip(d) {
            *m += x as f64;
        }
    }
    let n = descriptors.len() as f64;
    for (i, d) in descriptors.iter_mut().enumerate() {
        for (x, &m) in d.iter_mut().zip(&mean) {
            *x = (*x as f64 - m / n) as f32;
        }
        l2_normalise(d);
        ensure!(d.iter().any(|&x| x != 0.0), "frame {i}'s descriptor equals the mean: nothing is left after centring");
    }
    Ok(())
}

/// The loop search's parameters (VGGT-Long's `loop_detector.py` defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopSearch {
    /// partners kept per frame: its most similar frames among those the gap allows
    pub top_k: usize,
    /// a pair counts when its cosine similarity is above this (strictly)
    pub min_similarity: f32,
    /// a pair counts when its frames are more than this many frames apart (strictly)
    pub min_gap: usize,
    /// NMS window: a candidate goes when a stronger kept one has both ends within this many frames of its ends
    /// (0 keeps every pair)
    pub suppression: usize,
}

impl Default for LoopSearch {
    fn default() -> Self {
        Self { top_k: 5, min_similarity: 0.85, min_gap: 10, suppression: 25 }
    }
}

/// A loop: frames `a < b` whose descriptors' cosine similarity is `similarity`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopCandidate {
    pub a: usize,
    pub b: usize,
    pub similarity: f32,
}

/// Rows of the similarity matrix one task computes: each descriptor of the other frames is read once per block and
/// stays in L1 while the block's rows (8 x 1.5 KiB at 384 channels) meet it.
const ROW_BLOCK: usize = 8;

/// The loops in a sequence of L2-normalised descriptors, one per frame: for every frame its `top_k` most similar
/// frames among those more than `min_gap` frames away whose similarity is above `min_similarity`; the union of
/// these pairs, each as `a < b`; then non-maximum suppression (strongest first, ties by `(a, b)`): a pair is
/// dropped when a stronger kept pair has both ends within `suppression` frames of its ends. Sorted by `(a, b)`;
/// the same input gives the same output on any number of threads.
///
/// The cost is the full similarity matrix, N^2 D multiply-adds (3,000 frames of 384: 3.5 G), computed in parallel
/// row blocks without storing it (memory O(N k)). Errors: no descriptors, an empty one, lengths that differ, a
/// non-finite value, a norm off 1 by more than 1e-3, `top_k` = 0, a non-finite threshold.
pub fn find_loops(descriptors: &[Vec<f32>], search: &LoopSearch) -> Result<Vec<LoopCandidate>> {
    let dim = check_descriptors(descriptors)?;
    ensure!(search.top_k >= 1, "top_k must be at least 1");
    ensure!(search.min_similarity.is_finite(), "the similarity threshold {} is not finite", search.min_similarity);
    let n = descriptors.len();
    let flat: Vec<f32> = descriptors.concat();
    let mut pairs: Vec<LoopCandidate> = (0..n.div_ceil(ROW_BLOCK))
        .into_par_iter()
        .flat_map_iter(|block| {
            let rows = block * ROW_BLOCK..((block + 1) * ROW_BLOCK).min(n);
            block_partners(&flat, dim, rows, search)
        })
        .collect();
    // each pair found from both ends carries the same similarity (the dot product is symmetric bit for bit)
    pairs.sort_by(|x, y| (x.a, x.b).cmp(&(y.a, y.b)).then(y.similarity.total_cmp(&x.similarity)));
    pairs.dedup_by_key(|c| (c.a, c.b));
    let mut kept = non_maximum_suppression(pairs, search.suppression);
    kept.sort_by_key(|c| (c.a, c.b));
    Ok(kept)
}

/// The frame count's descriptors' common length, or why they cannot be searched.
fn check_descriptors(descriptors: &[Vec<f32>]) -> Result<usize> {
    ensure!(!descriptors.is_empty(), "no descriptors: a loop search needs one per frame");
    let dim = descriptors[0].len();
    ensure!(dim > 0, "frame 0's descriptor is empty");
    for (i, d) in descriptors.iter().enumerate() {
        ensure!(d.len() == dim, "frame {i}'s descriptor has {} values, frame 0's has {dim}", d.len());
        if let Some(k) = d.iter().position(|x| !x.is_finite()) {
            bail!("frame {i}'s descriptor has {} at channel {k}", d[k]);
        }
        let norm = d.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
        ensure!((norm - 1.0).abs() <= 1e-3, "frame {i}'s descriptor has norm {norm:.6}, not 1 (l2_normalise it)");
    }
    Ok(dim)
}

/// The candidate pairs of the frames `rows`: each one's `top_k` best partners, as `a < b`.
fn block_partners(flat: &[f32], dim: usize, rows: Range<usize>, search: &LoopSearch) -> Vec<LoopCandidate> {
    let n = flat.len() / dim;
    let k = search.top_k;
    // per row: the best partners so far, best first ((similarity desc, frame asc))
    let mut best: Vec<Vec<(f32, usize)>> = vec![Vec::with_capacity(k + 1); rows.len()];
    for j in 0..n {
        let dj = &flat[j * dim..(j + 1) * dim];
        for (slot, i) in rows.clone().enumerate() {
            if i.abs_diff(j) <= search.min_gap {
                continue;
            }
            let s = dot(&flat[i * dim..(i + 1) * dim], dj);
            if s <= search.min_similarity {
                continue;
            }
            let list = &mut best[slot];
            // j rises, so an equal similarity never displaces an earlier frame
            if list.len() == k && s <= list[k - 1].0 {
                continue;
            }
            let at = list.partition_point(|&(t, _)| t >= s);
            list.insert(at, (s, j));
            list.truncate(k);
        }
    }
    rows.zip(best)
        .flat_map(|(i, list)| {
            list.into_iter().map(move |(s, j)| LoopCandidate { a: i.min(j), b: i.max(j), similarity: s })
        })
        .collect()
}

/// Greedy NMS, strongest first (ties by `(a, b)`): a candidate is kept unless a kept one has both ends within
/// `window` frames of its ends. The result is in the order kept.
fn non_maximum_suppression(mut candidates: Vec<LoopCandidate>, window: usize) -> Vec<LoopCandidate> {
    candidates.sort_by(|x, y| y.similarity.total_cmp(&x.similarity).then((x.a, x.b).cmp(&(y.a, y.b))));
    let mut kept: Vec<LoopCandidate> = Vec::new();
    for c in candidates {
        if !kept.iter().any(|k| k.a.abs_diff(c.a) <= window && k.b.abs_diff(c.b) <= window) {
            kept.push(c);
        }
    }
    kept
}

/// Dot product with eight independent sums (vectorisable, and the same bits for `dot(a, b)` and `dot(b, a)`).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut acc = [0f32; 8];
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// The window of one loop end, DA3-Streaming's `get_frame_range`: the `2 * half_window` frames
/// `centre - half_window .. centre + half_window` (half-open, so 10 before the end, the end and 9 after for
/// `half_window` = 10), shifted, not shortened, to lie inside `bounds` (the sequence, or the chunk the end belongs
/// to, as the reference does); all of `bounds` when it is shorter. The window always holds `centre`.
pub fn loop_window(centre: usize, bounds: Range<usize>, half_window: usize) -> Result<Range<usize>> {
    ensure!(half_window >= 1, "a loop window needs a half-width of at least one frame");
    ensure!(bounds.contains(&centre), "frame {centre} is not in {bounds:?}");
    let size = 2 * half_window;
    Ok(if centre < bounds.start + half_window {
        bounds.start..(bounds.start + size).min(bounds.end)
    } else if centre + half_window > bounds.end {
        bounds.end.saturating_sub(size).max(bounds.start)..bounds.end
    } else {
        centre - half_window..centre + half_window
    })
}

/// The frames of the loop chunk for the loop `(a, b)` in a sequence of `frames` frames: the [`loop_window`] of
/// each end within the sequence, merged, without repeats, ascending. DA3-Streaming's 40-frame loop chunk is
/// `half_window` = 10: 2 x 20 frames, fewer where the windows overlap (`|a - b| < 20`) or the sequence is shorter
/// than 20. Errors: an end outside the sequence, `half_window` = 0.
pub fn loop_chunk_frames(a: usize, b: usize, frames: usize, half_window: usize) -> Result<Vec<usize>> {
    ensure!(a < frames && b < frames, "the loop ({a}, {b}) does not lie in a sequence of {frames} frames");
    let (wa, wb) = (loop_window(a, 0..frames, half_window)?, loop_window(b, 0..frames, half_window)?);
    let mut out: Vec<usize> = wa.chain(wb).collect();
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// xorshift64*: deterministic numbers for the hand-made sequences
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            ((self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40) as f32) / (1u64 << 24) as f32
        }
        fn normal(&mut self) -> f32 {
            let (u, v) = (self.next().max(1e-7), self.next());
            (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
        }
    }

    fn unit(mut v: Vec<f32>) -> Vec<f32> {
        l2_normalise(&mut v);
        v
    }

    fn one_hot(i: usize, dim: usize) -> Vec<f32> {
        (0..dim).map(|k| if k == i { 1.0 } else { 0.0 }).collect()
    }

    fn cos(a: &[f32], b: &[f32]) -> f32 {
        dot(a, b)
    }

    /// A smooth walk through descriptor space: channel c of frame i is cos(w_c i + phi_c) with frequencies in
    /// [0.15, 0.6] rad per frame, so frames close in time are alike and frames more than ~10 apart are not.
    fn walk(frames: usize, dim: usize, rng: &mut Rng) -> Vec<Vec<f32>> {
        let w: Vec<f32> = (0..dim).map(|_| 0.15 + 0.45 * rng.next()).collect();
        let phi: Vec<f32> = (0..dim).map(|_| std::f32::consts::TAU * rng.next()).collect();
        (0..frames).map(|i| unit((0..dim).map(|c| (w[c] * i as f32 + phi[c]).cos()).collect())).collect()
    }

    /// Frames `to..to + len` revisit `from..from + len`: the same descriptors plus a little noise (0.05 of a unit
    /// vector's per-channel size), and the middle frame an exact copy (so the strongest pair is known).
    fn plant(d: &mut [Vec<f32>], from: usize, to: usize, len: usize, rng: &mut Rng) {
        for k in 0..len {
            let noise = if k == len / 2 { 0.0 } else { 0.05 / (d[from].len() as f32).sqrt() };
            d[to + k] = unit(d[from + k].iter().map(|&x| x + noise * rng.normal()).collect());
        }
    }

    #[test]
    fn a_planted_revisit_is_found_exactly() {
        let mut rng = Rng(0x5eed);
        let mut d = walk(240, 64, &mut rng);
        // the walk alone has no loop
        assert_eq!(find_loops(&d, &LoopSearch::default()).unwrap(), vec![]);
        plant(&mut d, 40, 150, 11, &mut rng);
        let loops = find_loops(&d, &LoopSearch::default()).unwrap();
        assert_eq!(loops.len(), 1, "{loops:?}");
        assert_eq!((loops[0].a, loops[0].b), (45, 155));
        assert!((loops[0].similarity - 1.0).abs() < 1e-5);
        // a second revisit far from the first (both ends more than 25 frames away) is a second loop
        plant(&mut d, 90, 200, 11, &mut rng);
        let loops = find_loops(&d, &LoopSearch::default()).unwrap();
        let ends: Vec<(usize, usize)> = loops.iter().map(|c| (c.a, c.b)).collect();
        assert_eq!(ends, vec![(45, 155), (95, 205)]);
        // and without NMS the revisits are many pairs, of which those two are the strongest
        let all = find_loops(&d, &LoopSearch { suppression: 0, ..LoopSearch::default() }).unwrap();
        assert!(all.len() > 10, "{}", all.len());
        assert!(all.iter().all(|c| (c.a.abs_diff(45) <= 15 && c.b.abs_diff(155) <= 15)
            || (c.a.abs_diff(95) <= 15 && c.b.abs_diff(205) <= 15)), "{all:?}");
        assert!(all.windows(2).all(|w| (w[0].a, w[0].b) < (w[1].a, w[1].b)), "sorted by (a, b), no repeats");
    }

    #[test]
    fn the_gap_must_be_exceeded() {
        let dim = 32;
        let mut d: Vec<Vec<f32>> = (0..30).map(|i| one_hot(i, dim)).collect();
        d[20] = d[10].clone(); // 10 frames apart: not more than min_gap
        assert_eq!(find_loops(&d, &LoopSearch::default()).unwrap(), vec![]);
        let mut d: Vec<Vec<f32>> = (0..30).map(|i| one_hot(i, dim)).collect();
        d[21] = d[10].clone();
        assert_eq!(find_loops(&d, &LoopSearch::default()).unwrap(), vec![LoopCandidate { a: 10, b: 21, similarity: 1.0 }]);
        // the gap is measured both ways: the later frame finds the earlier one too, once
        let only = find_loops(&d, &LoopSearch { min_gap: 11, ..LoopSearch::default() }).unwrap();
        assert!(only.is_empty());
    }

    #[test]
    fn the_similarity_must_exceed_the_threshold() {
        // 20 orthogonal frames, but frame 16 leans towards frame 3 by the cosine c
        let with_cosine = |c: f32| {
            let mut d: Vec<Vec<f32>> = (0..20).map(|i| one_hot(i, 32)).collect();
            d[16] = one_hot(3, 32).iter().zip(one_hot(31, 32)).map(|(x, y)| c * x + (1.0 - c * c).sqrt() * y).collect();
            d
        };
        let loops = find_loops(&with_cosine(0.86), &LoopSearch::default()).unwrap();
        assert_eq!(loops.len(), 1);
        assert_eq!((loops[0].a, loops[0].b), (3, 16));
        assert!((loops[0].similarity - 0.86).abs() < 1e-6);
        assert_eq!(find_loops(&with_cosine(0.84), &LoopSearch::default()).unwrap(), vec![]);
        // strictly above: a threshold equal to the similarity excludes the pair
        let s = loops[0].similarity;
        assert_eq!(find_loops(&with_cosine(0.86), &LoopSearch { min_similarity: s, ..LoopSearch::default() }).unwrap(), vec![]);
    }

    #[test]
    fn top_k_limits_each_frames_partners() {
        // frames 20, 40, 60 lean towards frame 0 by cosines 0.99, 0.97, 0.95 (and so towards each other by the
        // products 0.9603, 0.9405, 0.9215); everything else is orthogonal
        let dim = 128;
        let mut d: Vec<Vec<f32>> = (0..100).map(|i| one_hot(i, dim)).collect();
        for (f, c) in [(20usize, 0.99f32), (40, 0.97), (60, 0.95)] {
            let mut v = vec![0.0; dim];
            v[0] = c;
            v[100 + f / 20] = (1.0 - c * c).sqrt();
            d[f] = v;
        }
        let ends = |k: usize| -> Vec<(usize, usize)> {
            let s = LoopSearch { top_k: k, min_similarity: 0.9, suppression: 0, ..LoopSearch::default() };
            find_loops(&d, &s).unwrap().iter().map(|c| (c.a, c.b)).collect()
        };
        // each frame's single best partner is frame 0
        assert_eq!(ends(1), vec![(0, 20), (0, 40), (0, 60)]);
        // the second best: frame 0's is 40, 20's is 40, 40's is 20, 60's is 20
        assert_eq!(ends(2), vec![(0, 20), (0, 40), (0, 60), (20, 40), (20, 60)]);
        assert_eq!(ends(5), vec![(0, 20), (0, 40), (0, 60), (20, 40), (20, 60), (40, 60)]);
    }

    #[test]
    fn nms_keeps_the_strongest_of_a_cluster_and_loops_far_apart() {
        let c = |a, b, similarity| LoopCandidate { a, b, similarity };
        let cands = vec![
            c(10, 100, 0.95),
            c(12, 103, 0.99), // the strongest of the cluster
            c(20, 110, 0.90), // both ends within 25 of (12, 103)
            c(37, 128, 0.97), // both ends exactly 25 away: suppressed (within means <=)
            c(38, 103, 0.96), // one end 26 away: kept
            c(12, 400, 0.91), // shares an end with the strongest, the other far: kept (a third visit)
            c(200, 300, 0.88), // far from everything: kept
            c(210, 290, 0.87), // near (200, 300) only
        ];
        let mut kept = non_maximum_suppression(cands.clone(), 25);
        kept.sort_by_key(|c| (c.a, c.b));
        let ends: Vec<(usize, usize)> = kept.iter().map(|c| (c.a, c.b)).collect();
        assert_eq!(ends, vec![(12, 103), (12, 400), (38, 103), (200, 300)]);
        // order does not matter, and a window of 0 keeps every distinct pair
        let mut rev = cands.clone();
        rev.reverse();
        let mut again = non_maximum_suppression(rev, 25);
        again.sort_by_key(|c| (c.a, c.b));
        assert_eq!(again, kept);
        assert_eq!(non_maximum_suppression(cands.clone(), 0).len(), cands.len());
        // equal similarities: the smaller (a, b) wins
        let tie = non_maximum_suppression(vec![c(50, 150, 0.9), c(40, 140, 0.9)], 25);
        assert_eq!(tie, vec![c(40, 140, 0.9)]);
    }

    #[test]
    fn gem_on_a_hand_example() {
        // 2 tokens x 3 channels: [1, -2, 0.5], [3, 4, 0.5]
        let x = [1.0f32, -2.0, 0.5, 3.0, 4.0, 0.5];
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 * y.abs().max(1.0));
        // p = 1: the mean of the clamped values (-2 counts as eps)
        assert!(close(&gem_pool(&x, 2, 3, 1.0), &[2.0, (GEM_EPS + 4.0) / 2.0, 0.5]));
        // p = 2: root mean square of the clamped values
        assert!(close(&gem_pool(&x, 2, 3, 2.0), &[5f32.sqrt(), 8f32.sqrt(), 0.5]));
        // p = 3: ((1 + 27) / 2)^(1/3), ((0 + 64) / 2)^(1/3)
        assert!(close(&gem_pool(&x, 2, 3, 3.0), &[14f32.cbrt(), 32f32.cbrt(), 0.5]));
        // a non-integer power goes through powf: p = 2.5
        let want = [((1.0f64 + 3f64.powf(2.5)) / 2.0).powf(0.4) as f32, ((4f64.powf(2.5)) / 2.0).powf(0.4) as f32, 0.5];
        assert!(close(&gem_pool(&x, 2, 3, 2.5), &want));
        // a large power tends to the max, without overflow however large the values
        let big: Vec<f32> = x.iter().map(|v| v * 1e30).collect();
        let g = gem_pool(&big, 2, 3, 200.0);
        assert!((g[0] / 3e30 - 1.0).abs() < 0.01 && (g[1] / 4e30 - 1.0).abs() < 0.01, "{g:?}");
        // a channel never above eps pools to eps
        assert_eq!(gem_pool(&[-1.0, -3.0], 2, 1, 3.0), vec![GEM_EPS]);
    }

    #[test]
    fn descriptors_from_tokens() {
        // CLS [3, 4], then the two patch tokens of the hand example's first two channels
        let tokens = [3.0f32, 4.0, 1.0, -2.0, 3.0, 4.0];
        let cls = Descriptor::Cls.compute(&tokens, 2).unwrap();
        assert!(close2(&cls, &[0.6, 0.8]));
        let gem = Descriptor::default().compute(&tokens, 2).unwrap();
        let raw = [14f32.cbrt(), 32f32.cbrt()];
        let n = (raw[0] * raw[0] + raw[1] * raw[1]).sqrt();
        assert!(close2(&gem, &[raw[0] / n, raw[1] / n]), "{gem:?}");
        assert_eq!("gem".parse::<Descriptor>().unwrap(), Descriptor::Gem { p: 3.0 });
        assert_eq!("gem:2.5".parse::<Descriptor>().unwrap(), Descriptor::Gem { p: 2.5 });
        assert_eq!("cls".parse::<Descriptor>().unwrap(), Descriptor::Cls);
        assert!("gem:-1".parse::<Descriptor>().is_err() && "mean".parse::<Descriptor>().is_err());
        // bad tokens
        let err = |r: Result<Vec<f32>>| r.unwrap_err().to_string();
        assert!(err(Descriptor::Cls.compute(&tokens[..5], 2)).contains("whole number"));
        assert!(err(Descriptor::default().compute(&tokens[..2], 2)).contains("only the CLS"));
        assert!(err(Descriptor::Cls.compute(&[0.0, 0.0, 1.0, 1.0], 2)).contains("zero"));
        assert!(err(Descriptor::Cls.compute(&[0.0, f32::NAN], 2)).contains("NaN"));
        assert!(err(Descriptor::Gem { p: 0.0 }.compute(&tokens, 2)).contains("not positive"));
    }

    fn close2(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn normalising() {
        let mut v = [3.0f32, 4.0];
        l2_normalise(&mut v);
        assert_eq!(v, [0.6, 0.8]);
        let mut z = [0.0f32; 3];
        l2_normalise(&mut z);
        assert_eq!(z, [0.0; 3]);
        // centring removes what all frames share: three frames along a common direction plus their own
        let mut d = vec![unit(vec![1.0, 0.3, 0.0, 0.0]), unit(vec![1.0, 0.0, 0.3, 0.0]), unit(vec![1.0, 0.0, 0.0, 0.3])];
        assert!(cos(&d[0], &d[1]) > 0.9);
        centre_descriptors(&mut d).unwrap();
        assert!(cos(&d[0], &d[1]) < 0.0 && d.iter().all(|v| (cos(v, v) - 1.0).abs() < 1e-6));
        assert!(centre_descriptors(&mut d[..1]).is_err());
        let mut same = vec![vec![1.0, 0.0], vec![1.0, 0.0]];
        assert!(centre_descriptors(&mut same).unwrap_err().to_string().contains("frame 0"));
    }

    #[test]
    fn bad_descriptors_are_errors() {
        let s = LoopSearch::default();
        let err = |d: &[Vec<f32>], s: &LoopSearch| find_loops(d, s).unwrap_err().to_string();
        assert!(err(&[], &s).contains("no descriptors"));
        assert!(err(&[vec![]], &s).contains("empty"));
        assert!(err(&[one_hot(0, 4), one_hot(1, 4), one_hot(2, 3)], &s).contains("frame 2's descriptor has 3 values, frame 0's has 4"));
        assert!(err(&[one_hot(0, 4), vec![1.0, 1.0, 0.0, 0.0]], &s).contains("frame 1's descriptor has norm 1.414214"));
        assert!(err(&[vec![f32::NAN, 0.0]], &s).contains("NaN"));
        assert!(err(&[one_hot(0, 4)], &LoopSearch { top_k: 0, ..s }).contains("top_k"));
        assert!(err(&[one_hot(0, 4)], &LoopSearch { min_similarity: f32::NAN, ..s }).contains("threshold"));
        // one frame, or frames too few for the gap: no loops, no error
        assert_eq!(find_loops(&[one_hot(0, 4)], &s).unwrap(), vec![]);
        assert_eq!(find_loops(&vec![one_hot(0, 4); 11], &s).unwrap(), vec![]);
    }

    #[test]
    fn the_same_loops_on_every_run() {
        let mut rng = Rng(7);
        let mut d = walk(400, 48, &mut rng);
        plant(&mut d, 30, 300, 15, &mut rng);
        plant(&mut d, 100, 250, 15, &mut rng);
        let first = find_loops(&d, &LoopSearch::default()).unwrap();
        assert!(!first.is_empty());
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            assert_eq!(pool.install(|| find_loops(&d, &LoopSearch::default()).unwrap()), first);
        }
    }

    #[test]
    fn loop_chunks_are_two_windows_of_twenty() {
        let f = |a, b, n| loop_chunk_frames(a, b, n, 10).unwrap();
        assert_eq!(f(100, 300, 1000), (90..110).chain(290..310).collect::<Vec<_>>());
        // clipped at the ends: the window moves inside and keeps 20 frames, the end frame among them
        assert_eq!(f(3, 500, 1000), (0..20).chain(490..510).collect::<Vec<_>>());
        assert_eq!(f(10, 995, 1000), (0..20).chain(980..1000).collect::<Vec<_>>());
        assert_eq!(f(0, 999, 1000), (0..20).chain(980..1000).collect::<Vec<_>>());
        // overlapping windows merge without repeats
        assert_eq!(f(100, 112, 1000), (90..122).collect::<Vec<_>>());
        // a sequence shorter than a window is the whole sequence
        assert_eq!(f(2, 13, 15), (0..15).collect::<Vec<_>>());
        // the order of the ends does not matter
        assert_eq!(f(300, 100, 1000), f(100, 300, 1000));
        // windows within a chunk, as the reference bounds them
        assert_eq!(loop_window(125, 120..240, 10).unwrap(), 120..140);
        assert_eq!(loop_window(235, 120..240, 10).unwrap(), 220..240);
        assert_eq!(loop_window(130, 120..240, 10).unwrap(), 120..140);
        assert_eq!(loop_window(230, 120..240, 10).unwrap(), 220..240);
        for c in 0..50 {
            let w = loop_window(c, 0..50, 10).unwrap();
            assert!(w.contains(&c) && w.len() == 20 && w.end <= 50, "{c}: {w:?}");
        }
        assert!(loop_chunk_frames(5, 1000, 1000, 10).unwrap_err().to_string().contains("(5, 1000) does not lie in a sequence of 1000"));
        assert!(loop_chunk_frames(5, 50, 1000, 0).is_err());
    }

    /// A 3,000-frame sequence of 384-channel descriptors: the planted revisit is found among everything else.
    #[test]
    fn three_thousand_frames() {
        let mut rng = Rng(11);
        let (n, dim) = (3000, 384);
        let mut d = walk(n, dim, &mut rng);
        plant(&mut d, 500, 2500, 21, &mut rng);
        let loops = find_loops(&d, &LoopSearch::default()).unwrap();
        assert!(loops.iter().any(|c| (c.a, c.b) == (510, 2510)), "{loops:?}");
    }
}
