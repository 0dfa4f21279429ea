//! The CPU attention's kernel on AVX2 + FMA: softmax(q kᵀ · scale) v for one (batch, head) pair, blocked so every
//! operand stays in cache, with the keys packed once per pair.
//!
//! Through `gemm` each block of query rows re-packed all of K and V and wrote a [rows, keys] score block far larger
//! than L2 (6 MB at 24 views), which the softmax and the second product then streamed from L3: 1.2x torch's flash
//! attention there. Here K is packed once into tiles of 16 keys, the scores of 48 query rows are computed by a 6x16
//! register tile over blocks of 64 keys (16 KiB of K, L1-resident across the row tiles), their exponentials are
//! `softmax`'s (the same max shift, f32 exp, f64 sum), and P·V runs in 6x16 register tiles over the same key blocks
//! of V; each output row is then divided by its sum (d products per row instead of nk, torch's order too). Each score
//! is one dot product scaled once, each output an f32 sum over the keys in order.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::softmax::exp_row;

/// Query rows of a register tile, and its columns: keys of a score tile, output channels of a P·V tile.
const TILE_ROWS: usize = 6;
const TILE_KEYS: usize = 16;
const PV_COLS: usize = TILE_KEYS;
/// Keys per cache block: 64 keys of 64 channels are 16 KiB of K (or V), half of L1.
const BLOCK_KEYS: usize = 64;
/// Query rows whose scores are kept at once.
const QUERY_BLOCK: usize = 48;

/// Whether this CPU runs the kernel for heads of `head_dim` channels (a multiple of 16: DA3's heads have 64).
pub(crate) fn available(head_dim: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        head_dim % PV_COLS == 0 && head_dim > 0 && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = head_dim;
        false
    }
}

/// Buffers of one worker, reused across the pairs it runs.
#[derive(Default)]
pub(crate) struct Scratch {
    packed_keys: Vec<f32>,
    queries: Vec<f32>,
    scores: Vec<f32>,
    outputs: Vec<f32>,
    inv_sums: Vec<f32>,
}

/// `out[n, d] = softmax(q kᵀ · scale) v` for q [n, d], k and v [nk, d], all row-major.
///
/// # Panics
/// If [`available`] is false for `d` or a slice is shorter than its shape.
pub(crate) fn attend(q: &[f32], k: &[f32], v: &[f32], (n, nk, d): (usize, usize, usize), scale: f32, out: &mut [f32], scratch: &mut Scratch) {
    assert!(available(d), "attention kernel: needs AVX2 + FMA and a head size divisible by {PV_COLS}");
    assert!(q.len() >= n * d && k.len() >= nk * d && v.len() >= nk * d && out.len() >= n * d, "attention kernel: short slices");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the CPU has AVX2 and FMA (checked above); every slice covers its shape (checked above).
    unsafe {
        attend_avx2(q, k, v, (n, nk, d), scale, out, scratch)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2(q: &[f32], k: &[f32], v: &[f32], (n, nk, d): (usize, usize, usize), scale: f32, out: &mut [f32], scratch: &mut Scratch) {
    if n == 0 {
        return;
    }
    let padded_keys = nk.next_multiple_of(TILE_KEYS);
    // K as tiles of 16 keys, channel-major inside a tile: [padded_keys / 16][d][16], zero past the last key
    let packed = &mut scratch.packed_keys;
    packed.clear();
    packed.resize(padded_keys * d, 0.0);
    for (j, key) in k.chunks_exact(d).take(nk).enumerate() {
        let tile = &mut packed[(j / TILE_KEYS) * d * TILE_KEYS..][..d * TILE_KEYS];
        for (c, &x) in key.iter().enumerate() {
            tile[c * TILE_KEYS + j % TILE_KEYS] = x;
        }
    }
    let block_rows = QUERY_BLOCK.min(n.next_multiple_of(TILE_ROWS));
    scratch.queries.resize(block_rows * d, 0.0);
    scratch.scores.resize(block_rows * padded_keys, 0.0);
    scratch.outputs.resize(block_rows * d, 0.0);
    scratch.inv_sums.resize(block_rows, 0.0);
    let (queries, scores, outputs, inv_sums) = (&mut scratch.queries, &mut scratch.scores, &mut scratch.outputs, &mut scratch.inv_sums);
    for q0 in (0..n).step_by(QUERY_BLOCK) {
        let rows = QUERY_BLOCK.min(n - q0);
        let tile_rows = rows.next_multiple_of(TILE_ROWS);
        // the block's queries, padded with zero rows to whole tiles (their results are dropped)
        queries[..rows * d].copy_from_slice(&q[q0 * d..(q0 + rows) * d]);
        queries[rows * d..tile_rows * d].fill(0.0);
        for kb in (0..padded_keys).step_by(BLOCK_KEYS) {
            let kend = (kb + BLOCK_KEYS).min(padded_keys);
            for r in (0..tile_rows).step_by(TILE_ROWS) {
                for t in (kb..kend).step_by(TILE_KEYS) {
                    score_tile(queries.as_ptr().add(r * d), packed.as_ptr().add(t * d), d, scores.as_mut_ptr().add(r * padded_keys + t), padded_keys, scale);
                }
            }
        }
        for (row, inv) in scores.chunks_exact_mut(padded_keys).zip(inv_sums.iter_mut()).take(rows) {
            exp_row(&mut row[..nk], 1.0, inv);
        }
        for kb in (0..nk).step_by(BLOCK_KEYS) {
            let kend = (kb + BLOCK_KEYS).min(nk);
            for r in (0..tile_rows).step_by(TILE_ROWS) {
                for c in (0..d).step_by(PV_COLS) {
                    value_tile(
                        scores.as_ptr().add(r * padded_keys), padded_keys, v.as_ptr().add(c), d, kb..kend,
                        outputs.as_mut_ptr().add(r * d + c), d, kb == 0,
                    );
                }
            }
        }
        // the softmax's normalisation, applied to the d outputs of a row instead of its nk weights
        for ((dst, src), &inv) in out[q0 * d..(q0 + rows) * d].chunks_exact_mut(d).zip(outputs.chunks_exact(d)).zip(inv_sums.iter()) {
            for (o, &x) in dst.iter_mut().zip(src) {
                *o = x * inv;
            }
        }
    }
}

/// `acc[6 rows][16] += Σ_{i in range} a[r·a_stride + i] · b[i·b_stride .. +16]`: the register tile of both products
/// (scores: a = queries, b = a packed key tile; outputs: a = weights, b = rows of V). 12 accumulators, two loads of
/// b and one broadcast: 15 of the 16 vector registers (a 3x32 tile spilled to the stack).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_6x16(a: *const f32, a_stride: usize, b: *const f32, b_stride: usize, range: std::ops::Range<usize>, acc: &mut [__m256; 2 * TILE_ROWS]) {
    for i in range {
        let b0 = _mm256_loadu_ps(b.add(i * b_stride));
        let b1 = _mm256_loadu_ps(b.add(i * b_stride + 8));
        for r in 0..TILE_ROWS {
            let x = _mm256_broadcast_ss(&*a.add(r * a_stride + i));
            acc[2 * r] = _mm256_fmadd_ps(x, b0, acc[2 * r]);
            acc[2 * r + 1] = _mm256_fmadd_ps(x, b1, acc[2 * r + 1]);
        }
    }
}

/// `s[6, 16] = scale · q[6, d] · tileᵀ` for one packed tile of 16 keys ([d][16]); `s` rows `s_stride` apart.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_tile(q: *const f32, tile: *const f32, d: usize, s: *mut f32, s_stride: usize, scale: f32) {
    let mut acc = [_mm256_setzero_ps(); 2 * TILE_ROWS];
    tile_6x16(q, d, tile, TILE_KEYS, 0..d, &mut acc);
    let scale = _mm256_set1_ps(scale);
    for (r, pair) in acc.chunks_exact(2).enumerate() {
        _mm256_storeu_ps(s.add(r * s_stride), _mm256_mul_ps(pair[0], scale));
        _mm256_storeu_ps(s.add(r * s_stride + 8), _mm256_mul_ps(pair[1], scale));
    }
}

/// `o[6, 16] (+)= p[6, keys] · v[keys, 16]`: starts from zero when `first`, else from `o`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn value_tile(p: *const f32, p_stride: usize, v: *const f32, v_stride: usize, keys: std::ops::Range<usize>, o: *mut f32, o_stride: usize, first: bool) {
    let mut acc = [_mm256_setzero_ps(); 2 * TILE_ROWS];
    if !first {
        for (r, pair) in acc.chunks_exact_mut(2).enumerate() {
            pair[0] = _mm256_loadu_ps(o.add(r * o_stride));
            pair[1] = _mm256_loadu_ps(o.add(r * o_stride + 8));
        }
    }
    tile_6x16(p, p_stride, v, v_stride, keys, &mut acc);
    for (r, pair) in acc.chunks_exact(2).enumerate() {
        _mm256_storeu_ps(o.add(r * o_stride), pair[0]);
        _mm256_storeu_ps(o.add(r * o_stride + 8), pair[1]);
    }
}
