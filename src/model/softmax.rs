//! The softmax of one row of attention scores, the CPU attention's inner loop (a quarter of the backbone's time
//! with a scalar `expf`).
//!
//! `exp` is `vecmath::exp_f32` (within one ulp of the correctly rounded value, branch-free, eight lanes per AVX2
//! vector, its fused multiply-adds explicit); the row sum accumulates in f64. It vectorises (AVX-512 or AVX2 with FMA
//! picked at run time, SSE2 otherwise; nothing is contracted implicitly, so every path gives the same bits). It replaced an f64 `exp` rounded once (the
//! correctly rounded value), which took 42 % of the attention's time against the products' 47 %.

use super::vecmath::{exp_f32, widest_vector_unit};

/// Lanes processed together: two AVX-512 (four AVX2) vectors of f64.
const LANES: usize = 16;

#[inline(always)]
fn softmax_row_body(row: &mut [f32], scale: f32) {
    let mut inv = 0.0;
    exp_row_body(row, scale, &mut inv);
    for x in row.iter_mut() {
        *x *= inv;
    }
}

/// `row <- exp(row * scale - max)`, `inv_sum <- 1 / sum` (f64 sum, rounded once): the softmax without its last
/// pass, for callers that scale their products' rows instead.
#[inline(always)]
fn exp_row_body(row: &mut [f32], scale: f32, inv_sum: &mut f32) {
    // the same f32 max and shift as the composed softmax; exp in f32, the sum in f64
    // `for` loops throughout: `fold` / `for_each` would be separate functions, compiled without the caller's
    // target features
    // the max in LANES independent lanes (a single running max is a serial chain of scalar compares); like
    // f32::max it skips NaN
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (m, &x) in lanes.iter_mut().zip(chunk) {
            *m = if x > *m { x } else { *m };
        }
    }
    let mut max = f32::NEG_INFINITY;
    for &x in lanes.iter().chain(chunks.remainder()) {
        max = if x > max { x } else { max };
    }
    let max = max * scale;
    let mut acc = [0f64; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        // two loops: the exp at full f32 width, then the widening sum (one fused loop ran at half width)
        for x in chunk.iter_mut() {
            *x = exp_f32(*x * scale - max);
        }
        for (&e, a) in chunk.iter().zip(acc.iter_mut()) {
            *a += e as f64;
        }
    }
    let mut sum: f64 = acc.iter().sum();
    for x in chunks.into_remainder() {
        let e = exp_f32(*x * scale - max);
        *x = e;
        sum += e as f64;
    }
    *inv_sum = (1.0 / sum) as f32;
}

widest_vector_unit! {
    /// `row <- softmax(row * scale)` in place (the same bits on every vector unit: the arithmetic is not
    /// contracted). Attention of 16 heads over 1542 tokens (2 threads, AMD EPYC Zen 3): 105 ms with it, 175 ms
    /// with the f64 exp it replaced.
    pub fn softmax_row(row: &mut [f32], scale: f32) => softmax_row_body
}

widest_vector_unit! {
    /// The unnormalised softmax: `row <- exp(row * scale - max(row * scale))`, `inv_sum <- 1 / sum(row)`.
    pub fn exp_row(row: &mut [f32], scale: f32, inv_sum: &mut f32) => exp_row_body
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_row_matches_the_f64_formula_on_both_paths() {
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 40.0
        };
        for len in [1, 7, 8, 9, 257, 1542] {
            let row: Vec<f32> = (0..len).map(|_| next()).collect();
            let scale = 0.125f32;
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x)) * scale;
            let e: Vec<f64> = row.iter().map(|&x| ((x * scale - max) as f64).exp()).collect();
            let sum: f64 = e.iter().sum();
            // the widest vector unit's copy against the plain one
            let mut paths = vec![row.clone(); 2];
            softmax_row(&mut paths[0], scale);
            softmax_row_body(&mut paths[1], scale);
            let bits = |v: &Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert!(paths.iter().all(|p| bits(p) == bits(&paths[0])), "len {len}: the vector paths disagree");
            // the unnormalised form the attention kernel uses, on both paths
            let (mut vector, mut plain) = (row.clone(), row.clone());
            let (mut inv_vector, mut inv_plain) = (0.0, 0.0);
            exp_row(&mut vector, scale, &mut inv_vector);
            exp_row_body(&mut plain, scale, &mut inv_plain);
            assert!(bits(&vector) == bits(&plain) && inv_vector == inv_plain, "len {len}: exp_row's paths disagree");
            let normalised: Vec<f32> = vector.iter().map(|&e| e * inv_vector).collect();
            assert_eq!(bits(&normalised), bits(&paths[0]), "len {len}: exp_row then scaling is not softmax_row");
            for got in &paths {
                for (g, e) in got.iter().zip(&e) {
                    let want = (e / sum) as f32;
                    assert!((g - want).abs() <= 2.0 * f32::EPSILON * want.max(f32::MIN_POSITIVE), "len {len}: {g} vs {want}");
                }
            }
        }
    }
}
