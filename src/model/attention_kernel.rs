//! The CPU attention's kernel: softmax(q kᵀ · scale) v for one (batch, head) pair, blocked so every operand stays
//! in cache, with the keys packed once per pair; register tiles on AVX-512F (6 query rows x 32 columns) or on
//! AVX2 + FMA (6 x 16), whichever the CPU has.
//!
//! Through `gemm` each block of query rows re-packed all of K and V and wrote a [rows, keys] score block far larger
//! than L2 (6 MB at 24 views), which the softmax and the second product then streamed from L3: 1.2x torch's flash
//! attention there. Here K is packed once into tiles of as many keys as a tile has columns, the scores of 48 query
//! rows are computed by the register tile over blocks of 64 keys (16 KiB of K, L1-resident across the row tiles),
//! their exponentials are `softmax`'s (the same max shift, f32 exp, f64 sum), and P·V runs in register tiles over
//! the same key blocks of V; each output row is then divided by its sum (d products per row instead of nk, torch's
//! order too). Each score is one dot product over the channels in order, scaled once, and each output an f32 sum
//! over the keys in order, whatever the register width: both tilings give the same bits (tested).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::softmax::exp_row;
use super::vecmath::{vector_unit, Simd};

/// Query rows of a register tile.
const TILE_ROWS: usize = 6;
/// Keys per cache block: 64 keys of 64 channels are 16 KiB of K (or V), half of L1.
const BLOCK_KEYS: usize = 64;
/// Query rows whose scores are kept at once.
const QUERY_BLOCK: usize = 48;

/// The register tiles a CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Tiling {
    /// 6 x 32 on AVX-512F: 12 accumulators, two loads and six broadcasts per step.
    Avx512,
    /// 6 x 16 on AVX2 + FMA: 12 accumulators in 15 of the 16 vector registers.
    Avx2,
}

impl Tiling {
    /// Columns of a tile: keys of a score tile, output channels of a P·V tile.
    const fn columns(self) -> usize {
        match self {
            Tiling::Avx512 => 32,
            Tiling::Avx2 => 16,
        }
    }

    /// Whether this CPU runs these tiles for heads of `head_dim` channels (a multiple of the tile's columns).
    pub(crate) fn runs(self, head_dim: usize) -> bool {
        // the model's one vector-unit probe (AVX-512F + FMA, else AVX2 + FMA)
        let cpu = match (self, vector_unit()) {
            (Tiling::Avx512, unit) => unit == Simd::Avx512,
            (Tiling::Avx2, unit) => unit != Simd::Baseline,
        };
        cpu && head_dim > 0 && head_dim.is_multiple_of(self.columns())
    }

    /// The widest tiling this CPU runs for `head_dim`, if any.
    pub(crate) fn best(head_dim: usize) -> Option<Tiling> {
        [Tiling::Avx512, Tiling::Avx2].into_iter().find(|t| t.runs(head_dim))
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

/// `out[n, d] = softmax(q kᵀ · scale) v` for q [n, d], k and v [nk, d], all row-major, on `tiling`'s tiles.
///
/// # Panics
/// If the CPU does not run `tiling` for `d`, or a slice is shorter than its shape.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attend(tiling: Tiling, q: &[f32], k: &[f32], v: &[f32], (n, nk, d): (usize, usize, usize), scale: f32, out: &mut [f32], scratch: &mut Scratch) {
    assert!(tiling.runs(d), "attention kernel: this CPU does not run {tiling:?} tiles for heads of {d} channels");
    assert!(q.len() >= n * d && k.len() >= nk * d && v.len() >= nk * d && out.len() >= n * d, "attention kernel: short slices");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the CPU has the tiling's instructions (checked above); every slice covers its shape (checked above).
    unsafe {
        match tiling {
            Tiling::Avx512 => attend_avx512(q, k, v, (n, nk, d), scale, out, scratch),
            Tiling::Avx2 => attend_avx2(q, k, v, (n, nk, d), scale, out, scratch),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn attend_avx512(q: &[f32], k: &[f32], v: &[f32], shape: (usize, usize, usize), scale: f32, out: &mut [f32], scratch: &mut Scratch) {
    attend_blocked::<Avx512Tiles>(q, k, v, shape, scale, out, scratch)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2(q: &[f32], k: &[f32], v: &[f32], shape: (usize, usize, usize), scale: f32, out: &mut [f32], scratch: &mut Scratch) {
    attend_blocked::<Avx2Tiles>(q, k, v, shape, scale, out, scratch)
}

/// The two register-tile products of one tiling (see [`tile_6x16`] / [`tile_6x32`]).
trait Tiles {
    /// Tile columns.
    const COLS: usize;

    /// `s[6, COLS] = scale · q[6, d] · tileᵀ` for one packed tile of COLS keys ([d][COLS]); `s` rows `s_stride` apart.
    unsafe fn score_tile(q: *const f32, tile: *const f32, d: usize, s: *mut f32, s_stride: usize, scale: f32);

    /// `o[6, COLS] (+)= p[6, keys] · v[keys, COLS]`: starts from zero when `first`, else from `o`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn value_tile(p: *const f32, p_stride: usize, v: *const f32, v_stride: usize, keys: std::ops::Range<usize>, o: *mut f32, o_stride: usize, first: bool);
}

/// The blocked attention over a tiling's register tiles; inlined into each `target_feature` entry above.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn attend_blocked<T: Tiles>(q: &[f32], k: &[f32], v: &[f32], (n, nk, d): (usize, usize, usize), scale: f32, out: &mut [f32], scratch: &mut Scratch) {
    if n == 0 {
        return;
    }
    let cols = T::COLS;
    let padded_keys = nk.next_multiple_of(cols);
    // K as tiles of `cols` keys, channel-major inside a tile: [padded_keys / cols][d][cols], zero past the last key
    let packed = &mut scratch.packed_keys;
    packed.clear();
    packed.resize(padded_keys * d, 0.0);
    for (j, key) in k.chunks_exact(d).take(nk).enumerate() {
        let tile = &mut packed[(j / cols) * d * cols..][..d * cols];
        for (c, &x) in key.iter().enumerate() {
            tile[c * cols + j % cols] = x;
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
                for t in (kb..kend).step_by(cols) {
                    T::score_tile(queries.as_ptr().add(r * d), packed.as_ptr().add(t * d), d, scores.as_mut_ptr().add(r * padded_keys + t), padded_keys, scale);
                }
            }
        }
        for (row, inv) in scores.chunks_exact_mut(padded_keys).zip(inv_sums.iter_mut()).take(rows) {
            exp_row(&mut row[..nk], 1.0, inv);
        }
        for kb in (0..nk).step_by(BLOCK_KEYS) {
            let kend = (kb + BLOCK_KEYS).min(nk);
            for r in (0..tile_rows).step_by(TILE_ROWS) {
                for c in (0..d).step_by(cols) {
                    T::value_tile(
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

/// The AVX-512 twin of [`tile_6x16`] over 32 columns: 12 accumulators of 16 lanes, two loads of b and six
/// broadcasts per step (a 12x16 tile would need 13 loads for its 12 multiply-adds).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn tile_6x32(a: *const f32, a_stride: usize, b: *const f32, b_stride: usize, range: std::ops::Range<usize>, acc: &mut [__m512; 2 * TILE_ROWS]) {
    for i in range {
        let b0 = _mm512_loadu_ps(b.add(i * b_stride));
        let b1 = _mm512_loadu_ps(b.add(i * b_stride + 16));
        for r in 0..TILE_ROWS {
            let x = _mm512_set1_ps(*a.add(r * a_stride + i));
            acc[2 * r] = _mm512_fmadd_ps(x, b0, acc[2 * r]);
            acc[2 * r + 1] = _mm512_fmadd_ps(x, b1, acc[2 * r + 1]);
        }
    }
}

/// Both tilings' score and value tiles from one body: `$tile` is the register tile, `$w` the lanes of a register.
macro_rules! tiles {
    ($name:ident, $feature:literal, $reg:ty, $w:literal, $tile:ident, $zero:ident, $load:ident, $store:ident, $mul:ident, $set1:ident) => {
        struct $name;

        #[cfg(target_arch = "x86_64")]
        impl Tiles for $name {
            const COLS: usize = 2 * $w;

            #[inline(always)]
            unsafe fn score_tile(q: *const f32, tile: *const f32, d: usize, s: *mut f32, s_stride: usize, scale: f32) {
                #[target_feature(enable = $feature)]
                unsafe fn go(q: *const f32, tile: *const f32, d: usize, s: *mut f32, s_stride: usize, scale: f32) {
                    let mut acc: [$reg; 2 * TILE_ROWS] = [$zero(); 2 * TILE_ROWS];
                    $tile(q, d, tile, 2 * $w, 0..d, &mut acc);
                    let scale = $set1(scale);
                    for (r, pair) in acc.chunks_exact(2).enumerate() {
                        $store(s.add(r * s_stride), $mul(pair[0], scale));
                        $store(s.add(r * s_stride + $w), $mul(pair[1], scale));
                    }
                }
                go(q, tile, d, s, s_stride, scale)
            }

            #[inline(always)]
            unsafe fn value_tile(p: *const f32, p_stride: usize, v: *const f32, v_stride: usize, keys: std::ops::Range<usize>, o: *mut f32, o_stride: usize, first: bool) {
                #[target_feature(enable = $feature)]
                #[allow(clippy::too_many_arguments)]
                unsafe fn go(p: *const f32, p_stride: usize, v: *const f32, v_stride: usize, keys: std::ops::Range<usize>, o: *mut f32, o_stride: usize, first: bool) {
                    let mut acc: [$reg; 2 * TILE_ROWS] = [$zero(); 2 * TILE_ROWS];
                    if !first {
                        for (r, pair) in acc.chunks_exact_mut(2).enumerate() {
                            pair[0] = $load(o.add(r * o_stride));
                            pair[1] = $load(o.add(r * o_stride + $w));
                        }
                    }
                    $tile(p, p_stride, v, v_stride, keys, &mut acc);
                    for (r, pair) in acc.chunks_exact(2).enumerate() {
                        $store(o.add(r * o_stride), pair[0]);
                        $store(o.add(r * o_stride + $w), pair[1]);
                    }
                }
                go(p, p_stride, v, v_stride, keys, o, o_stride, first)
            }
        }
    };
}

tiles!(Avx2Tiles, "avx2,fma", __m256, 8, tile_6x16, _mm256_setzero_ps, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_mul_ps, _mm256_set1_ps);
tiles!(Avx512Tiles, "avx512f", __m512, 16, tile_6x32, _mm512_setzero_ps, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_mul_ps, _mm512_set1_ps);
