//! Tile binning and front-to-back compositing (forward and exact VJP) on the CPU.
use super::project::{Projected, ProjectedGrad};
use crate::real::Real;
use crate::types::{OutputGradsOf, RenderOptions, RenderOutputOf, TILE};
use rayon::prelude::*;

/// Visible Gaussians in depth order (ties by index, as the GPU's stable sort), binned into tiles.
pub struct Bins {
    pub tiles_x: u32,
    pub tiles_y: u32,
    pub lists: Vec<Vec<u32>>,
}

/// Whether any pixel centre of tile (tx, ty) can get alpha >= alpha_min from `p`: the minimum of sigma over
/// the tile's box of pixel centres is compared with ln(opacity / alpha_min), with a margin of 1e-3 so
/// that only tiles where every pixel is surely skipped are dropped (rounding can never make a dropped pair
/// matter, so CPU and GPU images agree even if their lists differ by such pairs).
pub fn tile_hit<T: Real>(p: &Projected<T>, tx: u32, ty: u32, alpha_min: f32) -> bool {
    let t = T::from_f64(TILE as f64);
    let half = T::from_f64(0.5);
    let x0 = T::from_f64(tx as f64) * t + half;
    let x1 = x0 + t - T::one();
    let y0 = T::from_f64(ty as f64) * t + half;
    let y1 = y0 + t - T::one();
    let [mx, my] = p.xy;
    if mx >= x0 && mx <= x1 && my >= y0 && my <= y1 {
        return true;
    }
    let [a, b, c] = p.conic;
    let thr = (p.opacity / T::from_f64(alpha_min as f64)).ln() + T::from_f64(1e-3);
    let sig = |dx: T, dy: T| half * (a * dx * dx + c * dy * dy) + b * dx * dy;
    // Edges at fixed x: delta x fixed, minimise over delta y in [my - y1, my - y0] (and symmetrically).
    let mut best = T::from_f64(f64::INFINITY);
    for px in [x0, x1] {
        let dx = mx - px;
        let dy = (-(b * dx) / c).max(my - y1).min(my - y0);
        best = best.min(sig(dx, dy));
    }
    for py in [y0, y1] {
        let dy = my - py;
        let dx = (-(b * dy) / a).max(mx - x1).min(mx - x0);
        best = best.min(sig(dx, dy));
    }
    !(best > thr)
}

/// Visible Gaussians per rayon task in the binning and the projections: enough work to amortise a task.
pub(crate) const GAUSSIANS_PER_TASK: usize = 4096;

pub fn bin<T: Real>(proj: &[Projected<T>], width: u32, height: u32, o: &RenderOptions) -> Bins {
    let tiles_x = width.div_ceil(TILE);
    let tiles_y = height.div_ceil(TILE);
    let mut order: Vec<u32> = (0..proj.len() as u32).into_par_iter().filter(|&i| proj[i as usize].valid).collect();
    // The keys are unique (index tie-break), so the unstable sort gives the one stable order.
    order.par_sort_unstable_by_key(|&i| (proj[i as usize].depth.sort_key(), i));
    // Tile tests in parallel, each chunk's (tile, id) pairs in depth order; the scatter keeps that order.
    let pairs: Vec<Vec<(u32, u32)>> = order
        .par_chunks(GAUSSIANS_PER_TASK)
        .map(|chunk| {
            let mut v = Vec::with_capacity(chunk.len() * 2);
            for &i in chunk {
                let r = proj[i as usize].tile_rect;
                for ty in r[2]..r[3] {
                    for tx in r[0]..r[1] {
                        if tile_hit(&proj[i as usize], tx, ty, o.alpha_min) {
                            v.push((ty * tiles_x + tx, i));
                        }
                    }
                }
            }
            v
        })
        .collect();
    let mut counts = vec![0usize; (tiles_x * tiles_y) as usize];
    for &(t, _) in pairs.iter().flatten() {
        counts[t as usize] += 1;
    }
    let mut lists: Vec<Vec<u32>> = counts.iter().map(|&c| Vec::with_capacity(c)).collect();
    for &(t, i) in pairs.iter().flatten() {
        lists[t as usize].push(i);
    }
    Bins { tiles_x, tiles_y, lists }
}

/// What the per-pixel loops read of a Gaussian, gathered per tile so that they stream through one array.
#[derive(Clone, Copy)]
struct Splat<T> {
    xy: [T; 2],
    conic: [T; 3],
    opacity: T,
    /// sigma above which alpha < alpha_min for sure (ln(opacity / alpha_min) + 1e-3, as `tile_hit`): lets
    /// the loops skip the exp where it could only confirm the skip, so every decision is unchanged.
    sigma_max: T,
    color: [T; 3],
    depth: T,
}

fn gather<T: Real>(proj: &[Projected<T>], list: &[u32], amin: T) -> Vec<Splat<T>> {
    let margin = T::from_f64(1e-3);
    list.iter()
        .map(|&gid| {
            let p = &proj[gid as usize];
            Splat { xy: p.xy, conic: p.conic, opacity: p.opacity, sigma_max: (p.opacity / amin).ln() + margin, color: p.color, depth: p.depth }
        })
        .collect()
}

/// (sigma, dx, dy) of a splat at pixel (x, y); delta = mean - pixel centre.
#[inline]
fn sigma<T: Real>(p: &Splat<T>, x: u32, y: u32) -> (T, T, T) {
    let half = T::from_f64(0.5);
    let dx = p.xy[0] - (T::from_f64(x as f64) + half);
    let dy = p.xy[1] - (T::from_f64(y as f64) + half);
    (half * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) + p.conic[1] * dx * dy, dx, dy)
}

/// Pixels of tile `t` in row-major order within the tile (clipped at the image border).
fn tile_pixels(bins: &Bins, t: usize, width: u32, height: u32) -> impl Iterator<Item = (u32, u32)> {
    let (tx, ty) = (t as u32 % bins.tiles_x, t as u32 / bins.tiles_x);
    let (x0, y0) = (tx * TILE, ty * TILE);
    (y0..(y0 + TILE).min(height)).flat_map(move |y| (x0..(x0 + TILE).min(width)).map(move |x| (x, y)))
}

/// Per-pixel state the backward pass needs.
pub struct PixelState<T> {
    pub t_final: Vec<T>,
    /// Number of list entries processed (exclusive end of the last contributor).
    pub last: Vec<u32>,
}

/// One composited pixel: rgb, depth, final transmittance, list entries used.
type PixelOut<T> = ([T; 3], T, T, u32);

/// Front-to-back compositing, one rayon task per tile (pixels are independent, so the result does not depend
/// on the number of threads).
pub fn composite<T: Real>(proj: &[Projected<T>], bins: &Bins, width: u32, height: u32, o: &RenderOptions) -> (RenderOutputOf<T>, PixelState<T>) {
    let npix = (width * height) as usize;
    let amin = T::from_f64(o.alpha_min as f64);
    let amax = T::from_f64(o.alpha_max as f64);
    let tmin = T::from_f64(o.transmittance_min as f64);
    let bg = o.background.map(|v| T::from_f64(v as f64));
    let tiles: Vec<Vec<PixelOut<T>>> = (0..bins.lists.len())
        .into_par_iter()
        .map(|ti| {
            let splats = gather(proj, &bins.lists[ti], amin);
            tile_pixels(bins, ti, width, height)
                .map(|(x, y)| {
                    let mut t = T::one();
                    let mut c = [T::zero(); 3];
                    let mut d = T::zero();
                    let mut last = 0u32;
                    for (j, p) in splats.iter().enumerate() {
                        let (s, _, _) = sigma(p, x, y);
                        if s < T::zero() || s > p.sigma_max {
                            continue;
                        }
                        let alpha = (p.opacity * (-s).exp()).min(amax);
                        if alpha < amin {
                            continue;
                        }
                        let next_t = t * (T::one() - alpha);
                        if next_t <= tmin {
                            break;
                        }
                        let w = alpha * t;
                        for ch in 0..3 {
                            c[ch] += p.color[ch].max(T::zero()) * w;
                        }
                        d += p.depth * w;
                        t = next_t;
                        last = j as u32 + 1;
                    }
                    (c, d, t, last)
                })
                .collect()
        })
        .collect();
    let mut out = RenderOutputOf { width, height, rgb: vec![[T::zero(); 3]; npix], alpha: vec![T::zero(); npix], depth: vec![T::zero(); npix] };
    let mut st = PixelState { t_final: vec![T::one(); npix], last: vec![0; npix] };
    for (ti, px) in tiles.iter().enumerate() {
        for ((x, y), &(c, d, t, last)) in tile_pixels(bins, ti, width, height).zip(px) {
            let i = (y * width + x) as usize;
            out.rgb[i] = [c[0] + t * bg[0], c[1] + t * bg[1], c[2] + t * bg[2]];
            out.alpha[i] = T::one() - t;
            out.depth[i] = d;
            st.t_final[i] = t;
            st.last[i] = last;
        }
    }
    (out, st)
}

/// VJP of [`composite`]: per-Gaussian gradients of the projected quantities (back-to-front replay).
/// Each tile sums its Gaussians' gradients over its pixels (rayon task per tile, buffers aligned with the
/// tile's list), then the tiles are added into `gp` in tile order: the same sums in the same order whatever
/// the number of threads, so results are bit-reproducible.
#[allow(clippy::too_many_arguments)]
pub fn composite_vjp<T: Real>(
    proj: &[Projected<T>],
    bins: &Bins,
    st: &PixelState<T>,
    width: u32,
    height: u32,
    o: &RenderOptions,
    go: &OutputGradsOf<T>,
    gp: &mut [ProjectedGrad<T>],
) {
    let amin = T::from_f64(o.alpha_min as f64);
    let amax = T::from_f64(o.alpha_max as f64);
    let bg = o.background.map(|v| T::from_f64(v as f64));
    let half = T::from_f64(0.5);
    let tiles: Vec<Vec<ProjectedGrad<T>>> = (0..bins.lists.len())
        .into_par_iter()
        .map(|ti| {
            let pixels: Vec<(u32, u32)> = tile_pixels(bins, ti, width, height).collect();
            // Only the entries some pixel used get a gradient.
            let used = pixels.iter().map(|&(x, y)| st.last[(y * width + x) as usize] as usize).max().unwrap_or(0);
            let splats = gather(proj, &bins.lists[ti][..used], amin);
            let mut acc = vec![ProjectedGrad::default(); used];
            for (x, y) in pixels {
                let i = (y * width + x) as usize;
                let t_n = st.t_final[i];
                let g_c = go.rgb[i];
                let g_a = go.alpha[i];
                let g_d = go.depth[i];
                // Terms behind the current Gaussian that its alpha scales: background and alpha.
                let tail = (g_c[0] * bg[0] + g_c[1] * bg[1] + g_c[2] * bg[2]) * t_n - g_a * t_n;
                let mut t = t_n;
                let mut s_c = T::zero(); // sum over later Gaussians of g_c . c alpha T  (and depth)
                for j in (0..st.last[i] as usize).rev() {
                    let p = &splats[j];
                    let (s, dx, dy) = sigma(p, x, y);
                    if s < T::zero() || s > p.sigma_max {
                        continue;
                    }
                    let vis = (-s).exp();
                    let raw = p.opacity * vis;
                    let alpha = raw.min(amax);
                    if alpha < amin {
                        continue;
                    }
                    let one_m = T::one() - alpha;
                    let tj = t / one_m;
                    let w = alpha * tj;
                    let used = p.color.map(|v| v.max(T::zero()));
                    let g = &mut acc[j];
                    for ch in 0..3 {
                        if p.color[ch] > T::zero() {
                            g.color[ch] += g_c[ch] * w;
                        }
                    }
                    g.depth += g_d * w;
                    let own = g_c[0] * used[0] + g_c[1] * used[1] + g_c[2] * used[2] + g_d * p.depth;
                    let g_alpha = tj * own - (s_c + tail) / one_m;
                    s_c += own * w;
                    t = tj;
                    if raw <= amax {
                        g.opacity += vis * g_alpha;
                        let g_s = -raw * g_alpha;
                        g.conic[0] += half * g_s * dx * dx;
                        g.conic[1] += g_s * dx * dy;
                        g.conic[2] += half * g_s * dy * dy;
                        g.xy[0] += g_s * (p.conic[0] * dx + p.conic[1] * dy);
                        g.xy[1] += g_s * (p.conic[1] * dx + p.conic[2] * dy);
                    }
                }
            }
            acc
        })
        .collect();
    for (list, acc) in bins.lists.iter().zip(&tiles) {
        for (&gid, a) in list.iter().zip(acc) {
            gp[gid as usize].add(a);
        }
    }
}
