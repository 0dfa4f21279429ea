//! 3×3, stride-1, padding-1 convolutions by Winograd's minimal filtering F(m×m, 3×3) (Lavin & Gray, "Fast
//! Algorithms for Convolutional Neural Networks", 2016): every m×m output tile comes from its (m+2)×(m+2) input
//! tile through (m+2)² products per (input, output) channel pair instead of 9m², so the convolution becomes
//! (m+2)² matrix products of [co, c] transformed kernels with [c, tiles] transformed inputs. `Y = Aᵀ [(G g Gᵀ) ⊙
//! (Bᵀ d B)] A`, summed over input channels; the kernel transform runs in f64 and is rounded once.
//!
//! Only F(2×2, 3×3) is used (2.25× fewer multiply-adds than the direct sum, transform coefficients 0, ±1, ±½):
//! F(4×4, 3×3) (4× fewer) was tried and moved the parity fixtures' Gaussian rotations to 5.2e-5, past their
//! bound (3e-5 then, 5e-5 now), and its larger transforms made it no faster here.
//!
//! The transforms run over whole rows of tiles: each input row is split into its m phases (pixels m·k + q),
//! so that every combination is one contiguous, vectorisable loop over the tiles of the row.

use candle_core::WithDType;
use rayon::prelude::*;

use super::blas::{gemm_into, zero, Threads};
use super::vecmath::{vector_unit, Simd};

/// Bytes of one block of transformed input tiles (and of its products): bounds the scratch memory, and keeps
/// a block's operands in cache between the transforms and the products.
const BLOCK_BYTES: usize = 8 << 20;

/// Fewest tiles per block, so that the products keep a wide inner loop even for 1024-channel maps.
const MIN_BLOCK_TILES: usize = 64;

/// The three matrices of one F(M×M, 3×3): `bt` [a, a], `g` [a, 3], `at` [M, a], row-major, a = M + 2. M is a
/// constant so that the loops over a tile's M pixels unroll and the loops over tiles vectorise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Tiling<const M: usize> {
    bt: &'static [f64],
    g: &'static [f64],
    at: &'static [f64],
}

/// F(2×2, 3×3): interpolation points 0, ±1, ∞; every transform coefficient is 0, ±1 or ±½.
pub(crate) const F2: Tiling<2> = Tiling {
    #[rustfmt::skip]
    bt: &[1., 0., -1., 0.,  0., 1., 1., 0.,  0., -1., 1., 0.,  0., 1., 0., -1.],
    #[rustfmt::skip]
    g: &[1., 0., 0.,  0.5, 0.5, 0.5,  0.5, -0.5, 0.5,  0., 0., 1.],
    #[rustfmt::skip]
    at: &[1., 1., 1., 0.,  0., 1., -1., -1.],
};

/// The geometry of a batch: input [n, c, h, w], weight [co, c, 3, 3], output [n, co, h, w].
#[derive(Clone, Copy, Debug)]
pub(crate) struct Conv3x3 {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub co: usize,
}

/// `dst = Σ_j coef[j] · src(j)` over the nonzero coefficients, one contiguous pass per term.
#[inline(always)]
fn combine<'a, T: WithDType>(dst: &mut [T], coef: &[f64], src: impl Fn(usize) -> &'a [T]) {
    let mut first = true;
    for (j, &cf) in coef.iter().enumerate() {
        if cf == 0.0 {
            continue;
        }
        let (s, cf) = (src(j), T::from_f64(cf));
        // `for` loops, not `for_each`, so that they are inlined into (and widened for) the AVX2 caller
        if first {
            for (d, &v) in dst.iter_mut().zip(s) {
                *d = v * cf;
            }
            first = false;
        } else {
            for (d, &v) in dst.iter_mut().zip(s) {
                *d += v * cf;
            }
        }
    }
    if first {
        dst.fill(zero::<T>());
    }
}

impl<const M: usize> Tiling<M> {
    /// Input tile side.
    const A: usize = M + 2;

    /// The kernel transform `G g Gᵀ` of every (output, input) channel pair, as a² [co, c] matrices.
    fn transform_kernels<T: WithDType>(&self, co: usize, c: usize, wt: &[T]) -> Vec<T> {
        let a = Self::A;
        let mut u = vec![zero::<T>(); a * a * co * c];
        for (pair, k) in wt.chunks_exact(9).enumerate() {
            // G k: [a, 3], then (G k) Gᵀ: [a, a]
            let mut gk = vec![0f64; a * 3];
            for r in 0..a {
                for j in 0..3 {
                    gk[r * 3 + j] = (0..3).map(|t| self.g[r * 3 + t] * k[t * 3 + j].to_f64()).sum();
                }
            }
            for r in 0..a {
                for s in 0..a {
                    let v: f64 = (0..3).map(|t| gk[r * 3 + t] * self.g[s * 3 + t]).sum();
                    u[(r * a + s) * co * c + pair] = T::from_f64(v);
                }
            }
        }
        u
    }

    /// The column half of `Bᵀ d B` for one input row (`None`: a padding row) and every tile of a tile row:
    /// `out` = [a][tw], entry (s, tx) combining the row's pixels M·tx - 1 ..= M·tx + M. `phases` is scratch of
    /// M·(tw+1).
    #[inline(always)]
    fn column_combos<T: WithDType>(&self, row: Option<&[T]>, tw: usize, phases: &mut [T], out: &mut [T]) {
        let Some(row) = row else {
            out.fill(zero::<T>());
            return;
        };
        // phase q holds pixels M·k + q - 1 (the padded row's M·k + q), zero outside the row; pixel j of tile tx is
        // then phase j % M at index tx + j / M. Each phase is a stride-M copy of the row (no branch per pixel, so
        // it vectorises)
        phases.fill(zero::<T>());
        for (q, ph) in phases.chunks_exact_mut(tw + 1).enumerate() {
            let (dst, src) = if q == 0 {
                (&mut ph[1..], row.get(M - 1..).unwrap_or(&[]))
            } else {
                (&mut ph[..], &row[(q - 1).min(row.len())..])
            };
            let groups = src.chunks_exact(M);
            let tail = groups.remainder().first();
            let n = groups.len().min(dst.len());
            for (d, group) in dst[..n].iter_mut().zip(groups) {
                *d = group[0];
            }
            if let (Some(&v), Some(d)) = (tail, dst.get_mut(n)) {
                *d = v;
            }
        }
        let pixel = |j: usize| &phases[(j % M) * (tw + 1) + j / M..][..tw];
        for (s, dst) in out.chunks_exact_mut(tw).enumerate() {
            combine(dst, &self.bt[s * Self::A..(s + 1) * Self::A], pixel);
        }
    }

    /// How a batch is cut into blocks of whole tile rows (image i's tile row ty is row i·th + ty): (th, tw, tile
    /// rows per block, ld = the row stride of the transformed tiles, padded so that a channel's rows do not share
    /// cache sets).
    fn blocking<T>(&self, g: &Conv3x3) -> (usize, usize, usize, usize) {
        let Conv3x3 { n, c, h, w, co } = *g;
        let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
        let target = (BLOCK_BYTES / (Self::A * Self::A * c.max(co) * std::mem::size_of::<T>())).max(MIN_BLOCK_TILES);
        let rows_per_block = (target / tw).clamp(1, n * th);
        (th, tw, rows_per_block, rows_per_block * tw + 16)
    }

    /// The block's transformed input tiles `Bᵀ d B` into `v` = [c][a²][ld] (channel ci's rows side by side).
    fn transform_inputs<T: WithDType>(&self, block: &Block, x: &[T], v: &mut [T]) {
        v.par_chunks_mut(Self::A * Self::A * block.ld).enumerate().for_each(|(ci, vc)| match vector_unit() {
            // SAFETY: the CPU has the instructions `simd` found
            Simd::Avx512 => unsafe { self.transform_channel_avx512(block, x, ci, vc) },
            Simd::Avx2 => unsafe { self.transform_channel_avx2(block, x, ci, vc) },
            Simd::Baseline => self.transform_channel(block, x, ci, vc),
        });
    }

    /// `relu?(conv(x, wt) + bias)`, all [n, c, h, w] / [co, c, 3, 3] / [co] row-major.
    pub(crate) fn forward<T: WithDType>(&self, g: &Conv3x3, x: &[T], wt: &[T], bias: Option<&[T]>, relu: bool) -> Vec<T> {
        let Conv3x3 { n, c, h, w, co } = *g;
        let aa = Self::A * Self::A;
        let (th, tw, rows_per_block, ld) = self.blocking::<T>(g);
        let u = self.transform_kernels(co, c, wt);
        let mut v = vec![zero::<T>(); c * aa * ld];
        let m_stride = co * ld + 16;
        let mut prods = vec![zero::<T>(); aa * m_stride];
        let mut y = vec![zero::<T>(); n * co * h * w];
        for r0 in (0..n * th).step_by(rows_per_block) {
            let block = Block { g: *g, th, tw, ld, m_stride, r0, rows: rows_per_block.min(n * th - r0) };
            let len = block.rows * tw;
            self.transform_inputs(&block, x, &mut v);
            // a² products M_ξ [co, len] = U_ξ [co, c] · V_ξ [c, len], one per task
            prods.par_chunks_mut(m_stride).enumerate().for_each(|(xi, mx)| {
                // SAFETY: lhs is U_ξ, [co, c] row-major inside `u`; rhs is V_ξ, [c, len] with row stride a²·ld
                // inside `v`; dst is [co, len] with row stride ld inside this task's own chunk of `prods`.
                unsafe {
                    gemm_into(
                        (co, len, c),
                        mx.as_mut_ptr(), ld, (false, T::from_f64(1.0)),
                        u.as_ptr().add(xi * co * c), (1, c),
                        v.as_ptr().add(xi * ld), (1, aa * ld),
                        Threads::One,
                    );
                }
            });
            // outputs: plane (i, o) takes the tile rows of image i in this block
            let (first, last) = (r0 / th, (r0 + block.rows - 1) / th);
            y[first * co * h * w..(last + 1) * co * h * w].par_chunks_mut(h * w).enumerate().for_each(|(j, out)| {
                let (i, o) = (first + j / co, j % co);
                let b = bias.map_or(zero::<T>(), |b| b[o]);
                match vector_unit() {
                    // SAFETY: the CPU has the instructions `simd` found
                    Simd::Avx512 => unsafe { self.finish_plane_avx512(&block, &prods, (i, o), b, relu, out) },
                    Simd::Avx2 => unsafe { self.finish_plane_avx2(&block, &prods, (i, o), b, relu, out) },
                    Simd::Baseline => self.finish_plane(&block, &prods, (i, o), b, relu, out),
                }
            });
        }
        y
    }

    /// The weight gradient [co, c, 3, 3] of `forward` from its input `x` and output gradient `gy` ([n, co, h, w]):
    /// `dg = Gᵀ [Σ_tiles (Bᵀ d B) ⊙ (A dY Aᵀ)] G`, so the a² products P_ξ [co, c] = Ŷ_ξ [co, tiles] · V_ξ [c, tiles]ᵀ
    /// replace the direct sum's 9 (the same 2.25× fewer multiply-adds as the forward); the input tiles are the
    /// forward's transform, the gradient tiles `A dY Aᵀ` of each m×m output tile (zero past the map's edge).
    pub(crate) fn weight_gradient<T: WithDType>(&self, g: &Conv3x3, x: &[T], gy: &[T]) -> Vec<T> {
        let Conv3x3 { n, c, co, .. } = *g;
        let (a, aa) = (Self::A, Self::A * Self::A);
        let (th, tw, rows_per_block, ld) = self.blocking::<T>(g);
        let mut v = vec![zero::<T>(); c * aa * ld];
        let mut e = vec![zero::<T>(); co * aa * ld];
        // P_ξ accumulated over the blocks: [a²][co][c]
        let mut p = vec![zero::<T>(); aa * co * c];
        for r0 in (0..n * th).step_by(rows_per_block) {
            let block = Block { g: *g, th, tw, ld, m_stride: 0, r0, rows: rows_per_block.min(n * th - r0) };
            let len = block.rows * tw;
            self.transform_inputs(&block, x, &mut v);
            e.par_chunks_mut(aa * ld).enumerate().for_each(|(o, ec)| match vector_unit() {
                // SAFETY: the CPU has the instructions `simd` found
                Simd::Avx512 => unsafe { self.transform_gradient_avx512(&block, gy, o, ec) },
                Simd::Avx2 => unsafe { self.transform_gradient_avx2(&block, gy, o, ec) },
                Simd::Baseline => self.transform_gradient(&block, gy, o, ec),
            });
            p.par_chunks_mut(co * c).enumerate().for_each(|(xi, px)| {
                // SAFETY: dst is P_ξ, [co, c] row-major (accumulated); lhs is Ŷ_ξ, [co, len] with row stride a²·ld
                // inside `e`; rhs is V_ξᵀ, [len, c] read from the [c, len] V_ξ (row stride a²·ld) inside `v`.
                unsafe {
                    gemm_into(
                        (co, c, len),
                        px.as_mut_ptr(), c, (true, T::from_f64(1.0)),
                        e.as_ptr().add(xi * ld), (1, aa * ld),
                        v.as_ptr().add(xi * ld), (aa * ld, 1),
                        Threads::One,
                    );
                }
            });
        }
        let mut dw = vec![zero::<T>(); co * c * 9];
        dw.par_chunks_mut(9).enumerate().for_each(|(pair, k)| {
            for j in 0..3 {
                for l in 0..3 {
                    let mut acc = 0f64;
                    for r in 0..a {
                        for s in 0..a {
                            acc += self.g[r * 3 + j] * p[(r * a + s) * co * c + pair].to_f64() * self.g[s * 3 + l];
                        }
                    }
                    k[j * 3 + l] = T::from_f64(acc);
                }
            }
        });
        dw
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
    unsafe fn transform_gradient_avx2<T: WithDType>(&self, blk: &Block, gy: &[T], o: usize, ec: &mut [T]) {
        self.transform_gradient(blk, gy, o, ec)
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,fma"))]
    unsafe fn transform_gradient_avx512<T: WithDType>(&self, blk: &Block, gy: &[T], o: usize, ec: &mut [T]) {
        self.transform_gradient(blk, gy, o, ec)
    }

    /// `A dY Aᵀ` of output channel `o`'s m×m gradient tiles for the block's tile rows, into `ec` = [a²][ld].
    #[inline(always)]
    fn transform_gradient<T: WithDType>(&self, blk: &Block, gy: &[T], o: usize, ec: &mut [T]) {
        let (a, tw, ld) = (Self::A, blk.tw, blk.ld);
        let Conv3x3 { co, h, w, .. } = blk.g;
        let mut phases = vec![zero::<T>(); M * tw];
        // column half, [m][a][tw]: entry (dy, s, tx) = Σ_dx dY[M·ty + dy][M·tx + dx] · at[dx][s]
        let mut half = vec![zero::<T>(); M * a * tw];
        // at's columns, as coefficient rows
        let at_cols: Vec<f64> = (0..a).flat_map(|s| (0..M).map(move |d| self.at[d * a + s])).collect();
        for r in 0..blk.rows {
            let (i, ty) = ((blk.r0 + r) / blk.th, (blk.r0 + r) % blk.th);
            let plane = &gy[(i * co + o) * h * w..(i * co + o + 1) * h * w];
            for dy in 0..M {
                let y = M * ty + dy;
                if y >= h {
                    half[dy * a * tw..(dy + 1) * a * tw].fill(zero::<T>());
                    continue;
                }
                let row = &plane[y * w..(y + 1) * w];
                // phase dx holds pixels M·tx + dx, zero past the row's end
                phases.fill(zero::<T>());
                for (dx, ph) in phases.chunks_exact_mut(tw).enumerate() {
                    for (d, &v) in ph.iter_mut().zip(row.iter().skip(dx).step_by(M)) {
                        *d = v;
                    }
                }
                for s in 0..a {
                    let dst = &mut half[(dy * a + s) * tw..][..tw];
                    combine(dst, &at_cols[s * M..(s + 1) * M], |dx| &phases[dx * tw..][..tw]);
                }
            }
            for sr in 0..a {
                for s in 0..a {
                    let dst = &mut ec[(sr * a + s) * ld + r * tw..][..tw];
                    combine(dst, &at_cols[sr * M..(sr + 1) * M], |dy| &half[(dy * a + s) * tw..][..tw]);
                }
            }
        }
    }

    /// The transformed tiles of input channel `ci` for the block's tile rows, into `vc` = [a²][ld].
    #[inline(always)]
    fn transform_channel<T: WithDType>(&self, blk: &Block, x: &[T], ci: usize, vc: &mut [T]) {
        let (a, tw, ld) = (Self::A, blk.tw, blk.ld);
        let Conv3x3 { c, h, w, .. } = blk.g;
        let mut phases = vec![zero::<T>(); M * (tw + 1)];
        // column combos of the last a input rows, slot (iy + 1) % a; consecutive tile rows share a - M of them
        let mut cc = vec![zero::<T>(); a * a * tw];
        let mut held: Vec<Option<(usize, isize)>> = vec![None; a];
        for r in 0..blk.rows {
            let (i, ty) = ((blk.r0 + r) / blk.th, (blk.r0 + r) % blk.th);
            let plane = &x[(i * c + ci) * h * w..(i * c + ci + 1) * h * w];
            let slot = |dr: usize| (M * ty + dr) % a;
            for dr in 0..a {
                let iy = (M * ty + dr) as isize - 1;
                if held[slot(dr)] != Some((i, iy)) {
                    let row = (iy >= 0 && iy < h as isize).then(|| &plane[iy as usize * w..(iy as usize + 1) * w]);
                    self.column_combos(row, tw, &mut phases, &mut cc[slot(dr) * a * tw..][..a * tw]);
                    held[slot(dr)] = Some((i, iy));
                }
            }
            // the row half of Bᵀ d B: combine the a input rows
            for sr in 0..a {
                for s in 0..a {
                    let dst = &mut vc[(sr * a + s) * ld + r * tw..][..tw];
                    combine(dst, &self.bt[sr * a..(sr + 1) * a], |dr| &cc[(slot(dr) * a + s) * tw..][..tw]);
                }
            }
        }
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
    unsafe fn transform_channel_avx2<T: WithDType>(&self, blk: &Block, x: &[T], ci: usize, vc: &mut [T]) {
        self.transform_channel(blk, x, ci, vc)
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,fma"))]
    unsafe fn transform_channel_avx512<T: WithDType>(&self, blk: &Block, x: &[T], ci: usize, vc: &mut [T]) {
        self.transform_channel(blk, x, ci, vc)
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,fma"))]
    unsafe fn finish_plane_avx512<T: WithDType>(&self, blk: &Block, prods: &[T], at: (usize, usize), b: T, relu: bool, out: &mut [T]) {
        self.finish_plane(blk, prods, at, b, relu, out)
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
    unsafe fn finish_plane_avx2<T: WithDType>(&self, blk: &Block, prods: &[T], at: (usize, usize), b: T, relu: bool, out: &mut [T]) {
        self.finish_plane(blk, prods, at, b, relu, out)
    }

    /// Output plane `(i, o)`'s rows in this block: `Aᵀ M A` of its tiles' products, plus bias, ReLU'd if asked.
    #[inline(always)]
    fn finish_plane<T: WithDType>(&self, blk: &Block, prods: &[T], (i, o): (usize, usize), b: T, relu: bool, out: &mut [T]) {
        let (m, a, th, tw, ld) = (M, Self::A, blk.th, blk.tw, blk.ld);
        let Conv3x3 { h, w, .. } = blk.g;
        let mut half = vec![zero::<T>(); m * a * tw];
        let mut yy = vec![zero::<T>(); m * m * tw];
        for r in (i * th).max(blk.r0)..((i + 1) * th).min(blk.r0 + blk.rows) {
            let ty = r - i * th;
            let base = (r - blk.r0) * tw;
            let prod = |xi: usize| &prods[xi * blk.m_stride + o * ld + base..][..tw];
            // the row half of Aᵀ M A ([m][a] rows over the tiles), then the column half ([m][m])
            for dy in 0..m {
                for s in 0..a {
                    let dst = &mut half[(dy * a + s) * tw..][..tw];
                    combine(dst, &self.at[dy * a..(dy + 1) * a], |r| prod(r * a + s));
                }
            }
            for dy in 0..m {
                for dx in 0..m {
                    let dst = &mut yy[(dy * m + dx) * tw..][..tw];
                    combine(dst, &self.at[dx * a..(dx + 1) * a], |s| &half[(dy * a + s) * tw..][..tw]);
                }
            }
            // interleave the M columns of each tile into the output row (groups of M pixels: vectorises)
            for dy in 0..m.min(h - m * ty) {
                let dst = &mut out[(m * ty + dy) * w..(m * ty + dy + 1) * w];
                let cols = &yy[dy * m * tw..(dy + 1) * m * tw];
                let finish = |v: T| {
                    let t = v + b;
                    if !relu || t > zero::<T>() { t } else { zero::<T>() }
                };
                let mut groups = dst.chunks_exact_mut(M);
                for (tx, group) in (&mut groups).enumerate() {
                    for (dx, d) in group.iter_mut().enumerate() {
                        *d = finish(cols[dx * tw + tx]);
                    }
                }
                for (dx, d) in groups.into_remainder().iter_mut().enumerate() {
                    *d = finish(cols[dx * tw + w / M]);
                }
            }
        }
    }
}

/// One block of tile rows of a [`Tiling::forward`]: rows `r0 .. r0 + rows` of the batch's `n·th` tile rows.
struct Block {
    g: Conv3x3,
    th: usize,
    tw: usize,
    /// row stride of the transformed tiles and of the products
    ld: usize,
    /// stride between the products of two ξ
    m_stride: usize,
    r0: usize,
    rows: usize,
}

// The transforms are plain loops that the compiler widens in the `_avx2` / `_avx512` copies (rows of 8-112 tiles:
// 512-bit registers take half the instructions), picked by the model's one vector-unit probe; additions and
// multiplications are never contracted, so every copy gives the same bits.
#[cfg(test)]
mod tests {
    use super::*;

    /// The direct 3×3 sum in f64.
    fn direct(g: &Conv3x3, x: &[f64], wt: &[f64], bias: &[f64], relu: bool) -> Vec<f64> {
        let Conv3x3 { n, c, h, w, co } = *g;
        let mut y = vec![0.0; n * co * h * w];
        for i in 0..n {
            for o in 0..co {
                for r in 0..h {
                    for s in 0..w {
                        let mut acc = bias[o];
                        for ci in 0..c {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (iy, ix) = (r as isize + ky as isize - 1, s as isize + kx as isize - 1);
                                    if iy >= 0 && iy < h as isize && ix >= 0 && ix < w as isize {
                                        acc += wt[((o * c + ci) * 3 + ky) * 3 + kx] * x[((i * c + ci) * h + iy as usize) * w + ix as usize];
                                    }
                                }
                            }
                        }
                        y[((i * co + o) * h + r) * w + s] = if relu { acc.max(0.0) } else { acc };
                    }
                }
            }
        }
        y
    }

    fn values(len: usize, seed: u64) -> Vec<f64> {
        let mut state = seed;
        (0..len)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_the_direct_sum_on_odd_and_even_maps_and_several_blocks() {
        // (n, c, h, w, co): odd sizes leave partial edge tiles; the last case has more tiles than one block
        for (n, c, h, w, co) in [(1, 1, 1, 1, 1), (2, 3, 5, 7, 4), (3, 8, 6, 4, 5), (2, 4, 1, 9, 3), (3, 2, 40, 37, 2)] {
            let g = Conv3x3 { n, c, h, w, co };
            let (x, wt, bias) = (values(n * c * h * w, 1), values(co * c * 9, 2), values(co, 3));
            for relu in [false, true] {
                let want = direct(&g, &x, &wt, &bias, relu);
                let got = F2.forward(&g, &x, &wt, Some(&bias), relu);
                let err = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                assert!(err < 1e-13, "{n}x{c}x{h}x{w} -> {co}, relu {relu}: f64 error {err}");
                let (xf, wf, bf): (Vec<f32>, Vec<f32>, Vec<f32>) = (
                    x.iter().map(|&v| v as f32).collect(),
                    wt.iter().map(|&v| v as f32).collect(),
                    bias.iter().map(|&v| v as f32).collect(),
                );
                let got = F2.forward(&g, &xf, &wf, Some(&bf), relu);
                let err = want.iter().zip(&got).map(|(a, &b)| (a - b as f64).abs()).fold(0.0, f64::max);
                assert!(err < 2e-6 * (c as f64 * 9.0).sqrt(), "{n}x{c}x{h}x{w} -> {co}, relu {relu}: f32 error {err}");
            }
        }
    }

    /// The direct weight gradient Σ dY[o, y, x] · x_pad[ci, y + ky - 1, x + kx - 1] in f64.
    fn direct_weight_gradient(g: &Conv3x3, x: &[f64], gy: &[f64]) -> Vec<f64> {
        let Conv3x3 { n, c, h, w, co } = *g;
        let mut dw = vec![0.0; co * c * 9];
        for i in 0..n {
            for o in 0..co {
                for ci in 0..c {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let mut acc = 0.0;
                            for r in 0..h {
                                for s in 0..w {
                                    let (iy, ix) = (r as isize + ky as isize - 1, s as isize + kx as isize - 1);
                                    if iy >= 0 && iy < h as isize && ix >= 0 && ix < w as isize {
                                        acc += gy[((i * co + o) * h + r) * w + s] * x[((i * c + ci) * h + iy as usize) * w + ix as usize];
                                    }
                                }
                            }
                            dw[((o * c + ci) * 3 + ky) * 3 + kx] += acc;
                        }
                    }
                }
            }
        }
        dw
    }

    #[test]
    fn the_weight_gradient_matches_the_direct_sum() {
        // odd sizes leave partial edge tiles (their outputs do not exist: no gradient); the last has several blocks
        for (n, c, h, w, co) in [(1, 1, 1, 1, 1), (2, 3, 5, 7, 4), (3, 8, 6, 4, 5), (2, 4, 1, 9, 3), (2, 1024, 30, 30, 2)] {
            let g = Conv3x3 { n, c, h, w, co };
            let (x, gy) = (values(n * c * h * w, 8), values(n * co * h * w, 9));
            let want = direct_weight_gradient(&g, &x, &gy);
            let got = F2.weight_gradient(&g, &x, &gy);
            let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            let err = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max) / scale;
            assert!(err < 1e-13, "{n}x{c}x{h}x{w} -> {co}: relative f64 error {err}");
        }
    }

    #[test]
    fn blocks_smaller_than_an_image_cover_every_tile() {
        // 1024 channels in f64 -> blocks of 64 tiles (4 tile rows): a 30x30 map has 15 per image, blocks start mid-image
        let g = Conv3x3 { n: 2, c: 1024, h: 30, w: 30, co: 2 };
        let (x, wt) = (values(2 * 1024 * 900, 4), values(2 * 1024 * 9, 5));
        let want = direct(&g, &x, &wt, &[0.0, 0.0], false);
        let got = F2.forward(&g, &x, &wt, None, false);
        let err = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-12, "error {err}");
    }

    #[test]
    fn the_vectorised_transforms_give_the_same_bits_as_the_plain_ones() {
        // every copy up to the widest the CPU has
        let have = match vector_unit() {
            Simd::Avx512 => vec![Simd::Avx2, Simd::Avx512],
            Simd::Avx2 => vec![Simd::Avx2],
            Simd::Baseline => vec![],
        };
        if have.is_empty() {
            eprintln!("no AVX2 + FMA on this CPU: only the plain transforms exist here, nothing to compare");
            return;
        }
        // a row of 37 tiles: full 16- and 8-wide vectors plus a tail
        let g = Conv3x3 { n: 2, c: 3, h: 9, w: 73, co: 2 };
        let (th, tw) = (5, 37);
        let blk = Block { g, th, tw, ld: 2 * th * tw + 16, m_stride: 2 * (2 * th * tw + 16) + 16, r0: 0, rows: 2 * th };
        let x: Vec<f32> = values(2 * 3 * 9 * 73, 6).iter().map(|&v| v as f32).collect();
        let prods: Vec<f32> = values(16 * blk.m_stride, 7).iter().map(|&v| v as f32).collect();
        let mut plain = vec![0f32; 16 * blk.ld];
        F2.transform_channel(&blk, &x, 1, &mut plain);
        let mut plain_out = vec![0f32; 9 * 73];
        F2.finish_plane(&blk, &prods, (1, 1), 0.25, true, &mut plain_out);
        // the gradient transform reads [n, co, h, w]: the same values as two output channels
        let mut plain_grad = vec![0f32; 16 * blk.ld];
        F2.transform_gradient(&blk, &x[..2 * 2 * 9 * 73], 1, &mut plain_grad);
        for level in have {
            let (mut wide, mut wide_out, mut wide_grad) = (vec![0f32; 16 * blk.ld], vec![0f32; 9 * 73], vec![0f32; 16 * blk.ld]);
            // SAFETY: the CPU has the level's instructions (checked above)
            unsafe {
                match level {
                    Simd::Avx512 => F2.transform_channel_avx512(&blk, &x, 1, &mut wide),
                    _ => F2.transform_channel_avx2(&blk, &x, 1, &mut wide),
                }
                match level {
                    Simd::Avx512 => F2.finish_plane_avx512(&blk, &prods, (1, 1), 0.25, true, &mut wide_out),
                    _ => F2.finish_plane_avx2(&blk, &prods, (1, 1), 0.25, true, &mut wide_out),
                }
                match level {
                    Simd::Avx512 => F2.transform_gradient_avx512(&blk, &x[..2 * 2 * 9 * 73], 1, &mut wide_grad),
                    _ => F2.transform_gradient_avx2(&blk, &x[..2 * 2 * 9 * 73], 1, &mut wide_grad),
                }
            }
            assert!(plain_grad.iter().zip(&wide_grad).all(|(a, b)| a.to_bits() == b.to_bits()), "{level:?} gradient transforms differ");
            assert!(plain.iter().zip(&wide).all(|(a, b)| a.to_bits() == b.to_bits()), "{level:?} input transforms differ");
            assert!(plain_out.iter().zip(&wide_out).all(|(a, b)| a.to_bits() == b.to_bits()), "{level:?} output transforms differ");
        }
    }
}
