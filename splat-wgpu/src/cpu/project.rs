//! EWA projection of one Gaussian (gsplat's `fully_fused_projection` rules) and its exact VJP.
use crate::math::{mul3, quat_to_rot, quat_to_rot_vjp, transpose3, M3};
use crate::real::Real;
use crate::sh;
use crate::types::{CameraOf, GaussiansOf, RenderOptions, TILE};

/// Per-Gaussian output of the projection.
#[derive(Clone, Copy, Debug, Default)]
pub struct Projected<T> {
    pub valid: bool,
    pub xy: [T; 2],
    /// Conic (a, b, c) of `sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`.
    pub conic: [T; 3],
    /// Effective opacity (times the antialiasing compensation when enabled).
    pub opacity: T,
    /// SH colour + 0.5, before the clamp at 0.
    pub color: [T; 3],
    pub depth: T,
    pub radius: [T; 2],
    /// Tiles [x0, x1) x [y0, y1).
    pub tile_rect: [u32; 4],
}

/// Gradient of the loss with respect to the fields of [`Projected`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ProjectedGrad<T> {
    pub xy: [T; 2],
    pub conic: [T; 3],
    pub opacity: T,
    pub color: [T; 3],
    pub depth: T,
}

impl<T: Real> ProjectedGrad<T> {
    pub fn add(&mut self, o: &Self) {
        for a in 0..2 {
            self.xy[a] += o.xy[a];
        }
        for a in 0..3 {
            self.conic[a] += o.conic[a];
            self.color[a] += o.color[a];
        }
        self.opacity += o.opacity;
        self.depth += o.depth;
    }
}

/// Camera-derived constants shared by all Gaussians.
pub struct CamConsts<T> {
    pub w: M3<T>,
    pub t: [T; 3],
    pub campos: [T; 3],
    pub fx: T,
    pub fy: T,
    pub cx: T,
    pub cy: T,
    pub lim: [T; 4], // x_pos, x_neg, y_pos, y_neg
    pub width: T,
    pub height: T,
    pub tiles_x: u32,
    pub tiles_y: u32,
}

impl<T: Real> CamConsts<T> {
    pub fn new(cam: &CameraOf<T>, opts: &RenderOptions) -> Self {
        let m = &cam.w2c;
        let w = [[m[0][0], m[0][1], m[0][2]], [m[1][0], m[1][1], m[1][2]], [m[2][0], m[2][1], m[2][2]]];
        let (wd, ht) = (T::from_f64(cam.width as f64), T::from_f64(cam.height as f64));
        let half = T::from_f64(0.5);
        let k = T::from_f64(opts.jacobian_clamp as f64);
        let tan_x = half * wd / cam.fx;
        let tan_y = half * ht / cam.fy;
        let lim = [
            (wd - cam.cx) / cam.fx + k * tan_x,
            cam.cx / cam.fx + k * tan_x,
            (ht - cam.cy) / cam.fy + k * tan_y,
            cam.cy / cam.fy + k * tan_y,
        ];
        Self {
            w,
            t: [m[0][3], m[1][3], m[2][3]],
            campos: cam.position(),
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            lim,
            width: wd,
            height: ht,
            tiles_x: cam.width.div_ceil(TILE),
            tiles_y: cam.height.div_ceil(TILE),
        }
    }
}

/// Intermediates the VJP needs.
struct Inter<T> {
    qn: [T; 4],
    qlen: T,
    rot: M3<T>,
    scale: [T; 3],
    m: M3<T>,
    cov3: M3<T>,
    covc: M3<T>,
    pc: [T; 3],
    unclamped: [bool; 2],
    jac: [[T; 3]; 2],
    cov2: [T; 3],  // xx, xy, yy before blur
    covb: [T; 3],  // after blur
    det_b: T,
    comp: T,
    opacity_raw: T,
}

fn mat_vec<T: Real>(a: &M3<T>, v: [T; 3]) -> [T; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

fn forward<T: Real>(g: &GaussiansOf<T>, i: usize, c: &CamConsts<T>, o: &RenderOptions) -> (Projected<T>, Option<Inter<T>>) {
    let invalid = (Projected::default(), None);
    let mean = g.means[i];
    let q = g.quats_wxyz[i];
    let s = g.scales[i];
    let op = g.opacities[i];
    if !(mean.iter().chain(q.iter()).chain(s.iter()).all(|v| v.is_finite()) && op.is_finite()) {
        return invalid;
    }
    let wm = mat_vec(&c.w, mean);
    let pc = [wm[0] + c.t[0], wm[1] + c.t[1], wm[2] + c.t[2]];
    let z = pc[2];
    if !(z >= T::from_f64(o.near as f64) && z <= T::from_f64(o.far as f64)) {
        return invalid;
    }
    let q2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if !(q2 > T::from_f64(1e-12)) {
        return invalid;
    }
    let qlen = q2.sqrt();
    let qn = [q[0] / qlen, q[1] / qlen, q[2] / qlen, q[3] / qlen];
    let rot = quat_to_rot(qn);
    let mut m = rot;
    for row in m.iter_mut() {
        for j in 0..3 {
            row[j] *= s[j];
        }
    }
    let cov3 = mul3(&m, &transpose3(&m));
    let covc = mul3(&mul3(&c.w, &cov3), &transpose3(&c.w));
    let rz = T::one() / z;
    let ux = pc[0] * rz;
    let uy = pc[1] * rz;
    let uxc = ux.max(-c.lim[1]).min(c.lim[0]);
    let uyc = uy.max(-c.lim[3]).min(c.lim[2]);
    let unclamped = [ux >= -c.lim[1] && ux <= c.lim[0], uy >= -c.lim[3] && uy <= c.lim[2]];
    let jac = [[c.fx * rz, T::zero(), -c.fx * uxc * rz], [T::zero(), c.fy * rz, -c.fy * uyc * rz]];
    // cov2 = J covc J^T
    let mut jc = [[T::zero(); 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            jc[a][b] = jac[a][0] * covc[0][b] + jac[a][1] * covc[1][b] + jac[a][2] * covc[2][b];
        }
    }
    let dot = |a: &[T; 3], b: &[T; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cov2 = [dot(&jc[0], &jac[0]), dot(&jc[0], &jac[1]), dot(&jc[1], &jac[1])];
    let eps = T::from_f64(o.eps2d as f64);
    let covb = [cov2[0] + eps, cov2[1], cov2[2] + eps];
    let det_o = cov2[0] * cov2[2] - cov2[1] * cov2[1];
    let det_b = covb[0] * covb[2] - covb[1] * covb[1];
    if !(det_b > T::zero()) {
        return invalid;
    }
    let comp = if o.antialiased { (det_o / det_b).max(T::zero()).sqrt() } else { T::one() };
    let conic = [covb[2] / det_b, -covb[1] / det_b, covb[0] / det_b];
    let opacity = op * comp;
    let amin = T::from_f64(o.alpha_min as f64);
    if !(opacity >= amin) {
        return invalid;
    }
    let extent_max = T::from_f64(o.extent_sigma as f64);
    let extent = if o.opacity_aware_extent { extent_max.min((T::from_f64(2.0) * (opacity / amin).ln()).sqrt()) } else { extent_max };
    let radius = [(extent * covb[0].sqrt()).ceil(), (extent * covb[2].sqrt()).ceil()];
    let rclip = T::from_f64(o.radius_clip as f64);
    if radius[0] <= rclip && radius[1] <= rclip {
        return invalid;
    }
    let xy = [c.fx * pc[0] * rz + c.cx, c.fy * pc[1] * rz + c.cy];
    if !(xy[0] + radius[0] > T::zero() && xy[0] - radius[0] < c.width && xy[1] + radius[1] > T::zero() && xy[1] - radius[1] < c.height) {
        return invalid;
    }
    let tile = T::from_f64(TILE as f64);
    let clampt = |v: T, hi: u32| -> u32 {
        let v = v.to_f64();
        if v <= 0.0 {
            0
        } else if v >= hi as f64 {
            hi
        } else {
            v as u32
        }
    };
    let rect = [
        clampt((xy[0] / tile - radius[0] / tile).floor(), c.tiles_x),
        clampt((xy[0] / tile + radius[0] / tile).ceil(), c.tiles_x),
        clampt((xy[1] / tile - radius[1] / tile).floor(), c.tiles_y),
        clampt((xy[1] / tile + radius[1] / tile).ceil(), c.tiles_y),
    ];
    if rect[1] <= rect[0] || rect[3] <= rect[2] {
        return invalid;
    }
    let k = g.num_sh();
    let coeffs = &g.sh[i * k..(i + 1) * k];
    let color = sh::eval(coeffs, g.sh_degree, [mean[0] - c.campos[0], mean[1] - c.campos[1], mean[2] - c.campos[2]]);
    if !(xy.iter().chain(conic.iter()).chain(color.iter()).all(|v| v.is_finite()) && opacity.is_finite()) {
        return invalid;
    }
    let p = Projected { valid: true, xy, conic, opacity, color, depth: z, radius, tile_rect: rect };
    let inter = Inter { qn, qlen, rot, scale: s, m, cov3, covc, pc, unclamped, jac, cov2, covb, det_b, comp, opacity_raw: op };
    (p, Some(inter))
}

/// Projects Gaussian `i`.
pub fn project<T: Real>(g: &GaussiansOf<T>, i: usize, c: &CamConsts<T>, o: &RenderOptions) -> Projected<T> {
    forward(g, i, c, o).0
}

/// Accumulators of the VJP for everything but the per-Gaussian outputs.
pub struct CamGrad<T> {
    pub w: M3<T>,
    pub t: [T; 3],
}

/// Adds the VJP of [`project`] for Gaussian `i` into the per-Gaussian gradient slots and the camera accumulator.
#[allow(clippy::too_many_arguments)]
pub fn project_vjp<T: Real>(
    g: &GaussiansOf<T>,
    i: usize,
    c: &CamConsts<T>,
    o: &RenderOptions,
    gp: &ProjectedGrad<T>,
    g_mean: &mut [T; 3],
    g_quat: &mut [T; 4],
    g_scale: &mut [T; 3],
    g_opac: &mut T,
    g_sh: &mut [[T; 3]],
    cam: &mut CamGrad<T>,
) {
    let (p, inter) = forward(g, i, c, o);
    let Some(it) = inter else { return };
    let zero = T::zero();
    let two = T::from_f64(2.0);
    let half = T::from_f64(0.5);
    let mean = g.means[i];

    // Colour: the compositor clamps at 0, its gradient is already masked by the rasterizer's VJP.
    let k = g.num_sh();
    let coeffs = &g.sh[i * k..(i + 1) * k];
    let v = [mean[0] - c.campos[0], mean[1] - c.campos[1], mean[2] - c.campos[2]];
    let g_v = sh::eval_vjp(coeffs, g.sh_degree, v, gp.color, g_sh);
    let mut gm = g_v; // world mean
    // campos = -W^T t: d campos_i = -sum_j (dW_ji t_j + W_ji dt_j).
    for j in 0..3 {
        for a in 0..3 {
            cam.w[j][a] += g_v[a] * c.t[j]; // g_campos = -g_v
            cam.t[j] += g_v[a] * c.w[j][a];
        }
    }

    // Opacity and compensation.
    *g_opac += gp.opacity * it.comp;
    let mut g_cov2 = [zero; 3]; // matrix-convention gradient entries (00, 01 (= 10), 11)
    if o.antialiased && it.comp > zero {
        let g_comp = gp.opacity * it.opacity_raw;
        // comp = sqrt(det_o / det_b); d det / dS = adj(S) in matrix convention.
        let det_o = it.cov2[0] * it.cov2[2] - it.cov2[1] * it.cov2[1];
        let f = g_comp / (two * it.comp);
        let a1 = f / it.det_b;
        let a2 = f * det_o / (it.det_b * it.det_b);
        g_cov2[0] += a1 * it.cov2[2] - a2 * it.covb[2];
        g_cov2[2] += a1 * it.cov2[0] - a2 * it.covb[0];
        g_cov2[1] += -a1 * it.cov2[1] + a2 * it.covb[1];
    }
    // Conic = inv(covb): G_S = -Q G_Q Q with G_Q = [[ga, gb/2], [gb/2, gc]].
    let q = [[p.conic[0], p.conic[1]], [p.conic[1], p.conic[2]]];
    let gq = [[gp.conic[0], half * gp.conic[1]], [half * gp.conic[1], gp.conic[2]]];
    let mut qg = [[zero; 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            qg[a][b] = q[a][0] * gq[0][b] + q[a][1] * gq[1][b];
        }
    }
    let mut gs = [[zero; 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            gs[a][b] = -(qg[a][0] * q[0][b] + qg[a][1] * q[1][b]);
        }
    }
    let gs = [[gs[0][0] + g_cov2[0], gs[0][1] + g_cov2[1]], [gs[1][0] + g_cov2[1], gs[1][1] + g_cov2[2]]];

    // cov2 = J covc J^T: g_J = 2 G J covc, g_covc = J^T G J.
    let jac = &it.jac;
    let mut g_j = [[zero; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            let mut s = zero;
            for r in 0..2 {
                for kk in 0..3 {
                    s += gs[a][r] * jac[r][kk] * it.covc[kk][b];
                }
            }
            g_j[a][b] = two * s;
        }
    }
    let mut g_covc = [[zero; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut s = zero;
            for r in 0..2 {
                for l in 0..2 {
                    s += jac[r][a] * gs[r][l] * jac[l][b];
                }
            }
            g_covc[a][b] = s;
        }
    }

    // Camera-space mean.
    let pc = it.pc;
    let rz = T::one() / pc[2];
    let rz2 = rz * rz;
    let mut g_pc = [zero, zero, gp.depth];
    g_pc[0] += gp.xy[0] * c.fx * rz;
    g_pc[1] += gp.xy[1] * c.fy * rz;
    g_pc[2] -= (gp.xy[0] * c.fx * pc[0] + gp.xy[1] * c.fy * pc[1]) * rz2;
    // J00 = fx/z, J11 = fy/z, J02 = -fx clamp(x/z)/z, J12 = -fy clamp(y/z)/z.
    g_pc[2] -= (g_j[0][0] * c.fx + g_j[1][1] * c.fy) * rz2;
    let axes = [(0usize, c.fx, c.lim[0], c.lim[1]), (1usize, c.fy, c.lim[2], c.lim[3])];
    for (ax, f, lp, ln) in axes {
        let u = pc[ax] * rz;
        let uc = u.max(-ln).min(lp);
        let gj = g_j[ax][2];
        g_pc[2] += gj * f * uc * rz2;
        if it.unclamped[ax] {
            // d uc / d x = 1/z, d uc / d z = -x/z^2
            g_pc[ax] -= gj * f * rz2;
            g_pc[2] += gj * f * pc[ax] * rz2 * rz;
        }
    }

    // covc = W cov3 W^T; pc = W mean + t.
    let w = &c.w;
    let wc3 = mul3(w, &it.cov3);
    let g_cov3 = mul3(&mul3(&transpose3(w), &g_covc), w);
    let gw_cov = mul3(&g_covc, &wc3); // times 2 below (g_covc symmetric)
    for a in 0..3 {
        for b in 0..3 {
            cam.w[a][b] += two * gw_cov[a][b] + g_pc[a] * mean[b];
        }
        cam.t[a] += g_pc[a];
    }
    for b in 0..3 {
        gm[b] += w[0][b] * g_pc[0] + w[1][b] * g_pc[1] + w[2][b] * g_pc[2];
    }
    for b in 0..3 {
        g_mean[b] += gm[b];
    }

    // cov3 = M M^T, M = R S.
    let g_m = mul3(&g_cov3, &it.m);
    let mut g_rot = [[zero; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            g_rot[a][b] = two * g_m[a][b] * it.scale[b];
        }
    }
    for b in 0..3 {
        g_scale[b] += two * (g_m[0][b] * it.rot[0][b] + g_m[1][b] * it.rot[1][b] + g_m[2][b] * it.rot[2][b]);
    }
    let g_qn = quat_to_rot_vjp(it.qn, &g_rot);
    let d = it.qn[0] * g_qn[0] + it.qn[1] * g_qn[1] + it.qn[2] * g_qn[2] + it.qn[3] * g_qn[3];
    for a in 0..4 {
        g_quat[a] += (g_qn[a] - it.qn[a] * d) / it.qlen;
    }
}
