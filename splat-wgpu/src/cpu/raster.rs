//! Tile binning and front-to-back compositing (forward and exact VJP) on the CPU.
use super::project::{Projected, ProjectedGrad};
use crate::real::Real;
use crate::types::{OutputGradsOf, RenderOptions, RenderOutputOf, TILE};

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

pub fn bin<T: Real>(proj: &[Projected<T>], width: u32, height: u32, o: &RenderOptions) -> Bins {
    let tiles_x = width.div_ceil(TILE);
    let tiles_y = height.div_ceil(TILE);
    let mut order: Vec<u32> = (0..proj.len() as u32).filter(|&i| proj[i as usize].valid).collect();
    order.sort_by_key(|&i| (proj[i as usize].depth.sort_key(), i));
    let mut lists = vec![Vec::new(); (tiles_x * tiles_y) as usize];
    for &i in &order {
        let r = proj[i as usize].tile_rect;
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                if tile_hit(&proj[i as usize], tx, ty, o.alpha_min) {
                    lists[(ty * tiles_x + tx) as usize].push(i);
                }
            }
        }
    }
    Bins { tiles_x, tiles_y, lists }
}

/// (sigma, dx, dy) of a projected Gaussian at pixel (x, y); delta = mean - pixel centre.
#[inline]
fn sigma<T: Real>(p: &Projected<T>, x: u32, y: u32) -> (T, T, T) {
    let half = T::from_f64(0.5);
    let dx = p.xy[0] - (T::from_f64(x as f64) + half);
    let dy = p.xy[1] - (T::from_f64(y as f64) + half);
    (half * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) + p.conic[1] * dx * dy, dx, dy)
}

/// Per-pixel state the backward pass needs.
pub struct PixelState<T> {
    pub t_final: Vec<T>,
    /// Number of list entries processed (exclusive end of the last contributor).
    pub last: Vec<u32>,
}

pub fn composite<T: Real>(proj: &[Projected<T>], bins: &Bins, width: u32, height: u32, o: &RenderOptions) -> (RenderOutputOf<T>, PixelState<T>) {
    let npix = (width * height) as usize;
    let mut out = RenderOutputOf { width, height, rgb: vec![[T::zero(); 3]; npix], alpha: vec![T::zero(); npix], depth: vec![T::zero(); npix] };
    let mut st = PixelState { t_final: vec![T::one(); npix], last: vec![0; npix] };
    let amin = T::from_f64(o.alpha_min as f64);
    let amax = T::from_f64(o.alpha_max as f64);
    let tmin = T::from_f64(o.transmittance_min as f64);
    let bg = o.background.map(|v| T::from_f64(v as f64));
    for y in 0..height {
        for x in 0..width {
            let list = &bins.lists[((y / TILE) * bins.tiles_x + x / TILE) as usize];
            let mut t = T::one();
            let mut c = [T::zero(); 3];
            let mut d = T::zero();
            let mut last = 0u32;
            for (j, &gid) in list.iter().enumerate() {
                let p = &proj[gid as usize];
                let (s, _, _) = sigma(p, x, y);
                if s < T::zero() {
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
    for y in 0..height {
        for x in 0..width {
            let i = (y * width + x) as usize;
            let list = &bins.lists[((y / TILE) * bins.tiles_x + x / TILE) as usize];
            let t_n = st.t_final[i];
            let g_c = go.rgb[i];
            let g_a = go.alpha[i];
            let g_d = go.depth[i];
            // Terms behind the current Gaussian that its alpha scales: background and alpha.
            let tail = (g_c[0] * bg[0] + g_c[1] * bg[1] + g_c[2] * bg[2]) * t_n - g_a * t_n;
            let mut t = t_n;
            let mut s_c = T::zero(); // sum over later Gaussians of g_c . c alpha T  (and depth)
            for j in (0..st.last[i] as usize).rev() {
                let gid = list[j] as usize;
                let p = &proj[gid];
                let (s, dx, dy) = sigma(p, x, y);
                if s < T::zero() {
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
                let g = &mut gp[gid];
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
    }
}
