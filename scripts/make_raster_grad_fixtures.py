"""Independent oracle for splat-wgpu's rasterizer gradients: outputs and autograd gradients (float64, CPU)
of small scenes, written to fixtures/gsplat/raster_grads.json and read by
splat-wgpu/tests/gsplat_grad_parity.rs.

Projection: gsplat 1.5.3's pure-PyTorch reference (gsplat/cuda/_torch_impl.py): _quat_scale_to_covar_preci,
_fully_fused_projection (pinhole; means2d, conics, depths, compensations) and _spherical_harmonics (+ 0.5,
clamped at 0 before compositing, as gsplat.rendering does). gsplat's compositor needs CUDA (nerfacc), so the
compositor here is a small torch loop that follows the rules of gsplat >= 1.5 / splat-wgpu's RenderOptions
defaults literally:
  - cull: camera z outside [near, far], det(cov2d + eps2d I) <= 0, opacity (x compensation if antialiased)
    < alpha_min; the opacity-aware tile extent only decides which tiles a Gaussian is binned into, and every
    pixel with alpha >= alpha_min lies inside it, so this compositor simply visits every pixel;
  - front to back by depth (float32 depth bits, ties by index, as splat-wgpu's sort);
  - sigma = 0.5 (a dx^2 + c dy^2) + b dx dy with dx = mean - pixel centre (centres at +0.5); skip sigma < 0;
  - alpha = min(alpha_max, opacity exp(-sigma)); skip alpha < alpha_min;
  - stop when T (1 - alpha) <= transmittance_min, that Gaussian excluded;
  - rgb = sum(max(colour, 0) alpha T) + T_final background; alpha = 1 - T_final;
    depth = sum(z alpha T) (splat-wgpu's alpha-weighted depth sum, no background term).
The constants are the float32 values splat-wgpu's RenderOptions carry (eps2d = f32(0.3), alpha_min =
f32(1/255), ...), so a float64 comparison can be tight. gsplat's _persp_proj hard-codes its Jacobian clamp
factor 0.3 in float64, so the scenes keep every visible Gaussian inside the clamp limits (with a margin).

Loss = sum(rgb * P_rgb) + sum(alpha * P_alpha) + sum(depth * P_depth) with fixed random probes stored in
the fixture; the gradients are with respect to means, quats (wxyz, unnormalised), scales (linear), opacities
(activated), sh [N, K, 3] and the top 3x4 of w2c (camera centre -R^T t, splat-wgpu's convention), plus the
6-dof tangent [rho, omega] of a left-multiplied update exp(xi) w2c, also computed with gsplat.rendering's
own camera centre inverse(w2c)[:3, 3].

All inputs are rounded to float32 first, so splat-wgpu's f32 GPU path sees exactly the same scene.
Discrete decisions (culling, alpha_min skip, alpha_max clamp, the transmittance stop, colour clamp, depth
order, Jacobian clamp) are checked to sit well away from their thresholds (margins wide enough for f32);
a scene that fails is redrawn with the next seed.

Run: python scripts/make_raster_grad_fixtures.py   (python: a venv outside the repo with torch (CPU),
numpy and `pip install gsplat==1.5.3`; the pure-python gsplat wheel runs these functions without CUDA)
"""
import json
import os

import numpy as np
import torch
import gsplat
from gsplat.cuda._torch_impl import (
    _fully_fused_projection,
    _quat_scale_to_covar_preci,
    _spherical_harmonics,
)

OUT = os.path.join(os.path.dirname(__file__), "..", "fixtures", "gsplat", "raster_grads.json")
D = torch.float64
f32 = lambda v: float(np.float32(v))  # noqa: E731

# splat-wgpu RenderOptions::default(), as the f32 values the Rust code widens to f64.
OPTS = dict(eps2d=f32(0.3), near=f32(0.01), far=f32(1e10), alpha_min=f32(1.0 / 255.0), alpha_max=f32(0.999),
            transmittance_min=f32(1e-4), jacobian_clamp=0.3)
TILE = 16

# Margins (relative unless noted) that discrete decisions must keep; sized for the f32 GPU path.
M_ALPHA_MIN = 3e-4  # |alpha_raw / alpha_min - 1|
M_ALPHA_MAX = 1e-4  # |alpha_raw - alpha_max| (absolute)
M_T = 1e-3  # |T_next / transmittance_min - 1|
M_COLOR = 1e-4  # |colour| (absolute), the clamp at 0
M_DEPTH = 1e-5  # relative gap between the depths of any two visible Gaussians
M_NEAR = 1e-3  # |z - near| (absolute)
M_OPAC = 1e-4  # |opacity / alpha_min - 1| for the opacity cull
M_JAC = 1e-2  # every visible Gaussian has |x/z| at least this far inside the Jacobian clamp limits


def rot_from_axis_angle(v):
    th = np.linalg.norm(v)
    if th == 0:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def to_f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


class SceneBuilder:
    """Places Gaussians by their pixel position, depth and pixel size, then maps them to world space."""

    def __init__(self, rng, width, height, degree, rot_amount=0.2):
        self.rng, self.w, self.h, self.degree = rng, width, height, degree
        f = rng.uniform(0.8, 1.2) * width
        self.cam = dict(width=width, height=height, fx=f32(f), fy=f32(f * rng.uniform(0.9, 1.1)),
                        cx=f32(width * rng.uniform(0.4, 0.6)), cy=f32(height * rng.uniform(0.4, 0.6)))
        w2c = np.eye(4)
        w2c[:3, :3] = rot_from_axis_angle(rng.uniform(-rot_amount, rot_amount, 3))
        w2c[:3, 3] = rng.uniform(-0.5, 0.5, 3)
        self.w2c = to_f32(w2c)
        self.w2c[3] = [0, 0, 0, 1]
        self.rows = []  # (mean_c, quat, scale, opacity, sh, tag)

    def add(self, u, v, z, sigma_px, opacity, tag, aniso=(0.5, 2.0), quat=None, sh_dc_scale=1.2):
        rng = self.rng
        c = self.cam
        mean_c = np.array([(u - c["cx"]) * z / c["fx"], (v - c["cy"]) * z / c["fy"], z])
        s = sigma_px * abs(z) / c["fx"] * rng.uniform(*aniso, 3)
        q = rng.normal(size=4) * rng.uniform(0.5, 2.0) if quat is None else np.asarray(quat, float)
        k = (self.degree + 1) ** 2
        sh = rng.normal(scale=0.4, size=(k, 3))
        sh[0] = rng.normal(scale=sh_dc_scale, size=3)  # some colours below 0: the clamp
        self.rows.append((mean_c, q, s, opacity, sh, tag))

    def build(self):
        R, t = self.w2c[:3, :3], self.w2c[:3, 3]
        mc = np.stack([r[0] for r in self.rows])
        # world = R^{-1} (c - t); R is the f32-rounded rotation (not exactly orthonormal), so solve.
        means = np.linalg.solve(R, (mc - t).T).T
        return dict(
            means=to_f32(means),
            quats=to_f32(np.stack([r[1] for r in self.rows])),
            scales=to_f32(np.stack([r[2] for r in self.rows])),
            opacities=to_f32(np.array([r[3] for r in self.rows])),
            sh=to_f32(np.stack([r[4] for r in self.rows])),
            tags=[r[5] for r in self.rows],
        )


def random_gaussians(b, n, z_range=(1.5, 6.0), sigma_range=(0.8, 5.0), opac_range=(0.05, 0.97)):
    rng = b.rng
    for _ in range(n):
        u = rng.uniform(-0.08, 1.08) * b.w
        v = rng.uniform(-0.08, 1.08) * b.h
        b.add(u, v, rng.uniform(*z_range), rng.uniform(*sigma_range), rng.uniform(*opac_range), "random")


def special_gaussians(b, stack=True):
    """The cases the fixture must cover; the caller picks which scenes get which."""
    rng = b.rng
    W, H = b.w, b.h
    # alpha_max clamp: opacity 1 with the mean ~0.1 px from a pixel centre, so the centre pixel's raw alpha
    # exp(-sigma) is above 0.999 (sigma < 1e-3).
    px, py = int(W * 0.3) + 0.5, int(H * 0.6) + 0.5
    b.add(px + 0.06, py - 0.05, 1.2, 4.0, 1.0, "clamp_0999", aniso=(0.9, 1.1))
    px, py = int(W * 0.75) + 0.5, int(H * 0.8) + 0.5
    b.add(px - 0.1, py + 0.08, 1.3, 5.0, 0.99995, "clamp_0999", aniso=(0.9, 1.1))
    if stack:
        # T <= 1e-4 early stop: a stack of near-opaque Gaussians over one spot (front to back).
        sx, sy = W * 0.65, H * 0.4
        for j, op in enumerate([0.97, 0.95, 0.98, 0.9, 0.96, 0.93]):
            b.add(sx + rng.uniform(-1, 1), sy + rng.uniform(-1, 1), 1.6 + 0.25 * j, rng.uniform(3.0, 5.0), op,
                  "opaque_stack", aniso=(0.8, 1.25))
    # near-plane culled: in front of the camera but z < near (0.01), and one behind the camera.
    b.add(W * 0.5, H * 0.5, 0.004, 6.0, 0.9, "near_culled")
    b.add(W * 0.4, H * 0.45, -1.5, 6.0, 0.9, "behind_camera")
    # opacity below alpha_min: culled.
    b.add(W * 0.2, H * 0.3, 2.5, 3.0, 0.002, "opacity_culled")
    # sub-pixel: world scale far below a pixel; the 0.3 px^2 blur makes the footprint.
    for _ in range(3):
        b.add(rng.uniform(2, W - 2), rng.uniform(2, H - 2), rng.uniform(1.5, 4.0), rng.uniform(0.01, 0.1),
              rng.uniform(0.5, 0.95), "subpixel")
    # partly off-screen: means just outside each image edge, footprints reaching in.
    b.add(-2.5, H * rng.uniform(0.2, 0.8), rng.uniform(2, 4), 4.0, 0.8, "offscreen_left")
    b.add(W + 3.0, H * rng.uniform(0.2, 0.8), rng.uniform(2, 4), 5.0, 0.7, "offscreen_right")
    b.add(W * rng.uniform(0.2, 0.8), -2.0, rng.uniform(2, 4), 3.5, 0.85, "offscreen_top")
    b.add(W * rng.uniform(0.2, 0.8), H + 2.5, rng.uniform(2, 4), 4.5, 0.75, "offscreen_bottom")
    # wholly off-screen (within the clamp limits): visible in projection terms but touches no pixel.
    b.add(-0.13 * W, H * 0.5, 3.0, 0.3, 0.6, "offscreen_far")


def w2c_generator(xi):
    """4x4 first-order update exp(xi) ~ I + A(xi), xi = [rho, omega] (gradient at 0 only needs first order)."""
    r, w = xi[:3], xi[3:]
    z = torch.zeros((), dtype=D)
    A = torch.stack([
        torch.stack([z, -w[2], w[1], r[0]]),
        torch.stack([w[2], z, -w[0], r[1]]),
        torch.stack([-w[1], w[0], z, r[2]]),
        torch.stack([z, z, z, z]),
    ])
    return torch.eye(4, dtype=D) + A


def render(scene, cam, opts, probes, campos_mode="rt", want_margins=False):
    """Forward + loss. Returns (outputs, loss, leaves, margins)."""
    W, H = cam["width"], cam["height"]
    means = torch.tensor(scene["means"], dtype=D, requires_grad=True)
    quats = torch.tensor(scene["quats"], dtype=D, requires_grad=True)
    scales = torch.tensor(scene["scales"], dtype=D, requires_grad=True)
    opac = torch.tensor(scene["opacities"], dtype=D, requires_grad=True)
    sh = torch.tensor(scene["sh"], dtype=D, requires_grad=True)
    w2c0 = torch.tensor(cam["w2c"], dtype=D, requires_grad=True)
    xi = torch.zeros(6, dtype=D, requires_grad=True)
    w2c = w2c_generator(xi) @ w2c0
    K = torch.tensor([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], dtype=D)

    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    _, means2d, depths, conics, comp = _fully_fused_projection(
        means, covars, w2c[None], K[None], W, H, eps2d=opts["eps2d"], near_plane=opts["near"],
        far_plane=opts["far"], calc_compensations=opts["antialiased"])
    means2d, depths, conics = means2d[0], depths[0], conics[0]
    if campos_mode == "rt":  # splat-wgpu: camera centre -R^T t
        campos = -(w2c[:3, :3].T @ w2c[:3, 3])
    else:  # gsplat.rendering: inverse(viewmats)[..., :3, 3]
        campos = torch.inverse(w2c)[:3, 3]
    colors = _spherical_harmonics(scene["degree"], means - campos, sh) + 0.5
    op_eff = opac * comp[0] if opts["antialiased"] else opac

    # Visibility (no gradient): the culls of the projection.
    with torch.no_grad():
        cov_det = 1.0 / (conics[:, 0] * conics[:, 2] - conics[:, 1] ** 2)
        valid = (depths >= opts["near"]) & (depths <= opts["far"]) & (cov_det > 0) & (op_eff >= opts["alpha_min"])
        vis = [i for i in range(len(depths)) if bool(valid[i])]
        order = sorted(vis, key=lambda i: (np.float32(depths[i].item()), i))

    ys, xs = torch.meshgrid(torch.arange(H, dtype=D), torch.arange(W, dtype=D), indexing="ij")
    pxc, pyc = xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5
    P = W * H
    T = torch.ones(P, dtype=D)
    C = torch.zeros(P, 3, dtype=D)
    Dsum = torch.zeros(P, dtype=D)
    done = torch.zeros(P, dtype=torch.bool)
    bg = torch.tensor(opts["background"], dtype=D)
    amin, amax, tmin = opts["alpha_min"], opts["alpha_max"], opts["transmittance_min"]
    m = dict(alpha_min=np.inf, alpha_max=np.inf, t_stop=np.inf, clamped=0, stopped=0, skipped_lt_min=0,
             contributions=0)
    touched = set()
    for i in order:
        dx = means2d[i, 0] - pxc
        dy = means2d[i, 1] - pyc
        a, b, c = conics[i, 0], conics[i, 1], conics[i, 2]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        raw = op_eff[i] * torch.exp(-sigma)
        alpha = torch.clamp(raw, max=amax)
        with torch.no_grad():
            live = ~done & (sigma >= 0)
            keep = live & (alpha >= amin)
            next_t = T * (1 - alpha)
            stop = keep & (next_t <= tmin)
            use = keep & ~stop
            if want_margins:
                r = raw[live].numpy()
                if r.size:
                    m["alpha_min"] = min(m["alpha_min"], np.min(np.abs(r / amin - 1)))
                rk = raw[keep].numpy()
                if rk.size:
                    m["alpha_max"] = min(m["alpha_max"], np.min(np.abs(rk - amax)))
                    m["t_stop"] = min(m["t_stop"], np.min(np.abs(next_t[keep].numpy() / tmin - 1)))
                m["clamped"] += int((keep & (raw > amax)).sum())
                m["stopped"] += int(stop.sum())
                m["skipped_lt_min"] += int((live & ~keep & (raw > 0.1 * amin)).sum())
                m["contributions"] += int(use.sum())
                if bool(use.any()):
                    touched.add(i)
            done = done | stop
        w = torch.where(use, alpha * T, torch.zeros_like(T))
        C = C + w[:, None] * torch.clamp(colors[i], min=0.0)[None, :]
        Dsum = Dsum + w * depths[i]
        T = torch.where(use, T * (1 - alpha), T)
    rgb = C + T[:, None] * bg[None, :]
    alpha_img = 1 - T
    loss = (rgb * probes["rgb"]).sum() + (alpha_img * probes["alpha"]).sum() + (Dsum * probes["depth"]).sum()
    if want_margins:
        with torch.no_grad():
            z = depths.numpy()
            m["near"] = float(np.min(np.abs(z - opts["near"])))
            oe = op_eff.detach().numpy()
            m["opacity"] = float(np.min(np.abs(oe / amin - 1)))
            zs = np.sort(z[vis])
            m["depth_gap"] = float(np.min(np.diff(zs) / zs[1:])) if len(zs) > 1 else np.inf
            col = colors.detach().numpy()[sorted(touched)]
            m["color"] = float(np.min(np.abs(col))) if col.size else np.inf
            # Jacobian clamp: every visible Gaussian inside the limits by M_JAC (relative to the limit).
            fx, fy, cx, cy = cam["fx"], cam["fy"], cam["cx"], cam["cy"]
            k = opts["jacobian_clamp"]
            lims = [(W - cx) / fx + k * 0.5 * W / fx, cx / fx + k * 0.5 * W / fx,
                    (H - cy) / fy + k * 0.5 * H / fy, cy / fy + k * 0.5 * H / fy]
            pc = (np.array(cam["w2c"])[:3, :3] @ scene["means"].T).T + np.array(cam["w2c"])[:3, 3]
            jm = np.inf
            for i in vis:
                ux, uy = pc[i, 0] / pc[i, 2], pc[i, 1] / pc[i, 2]
                jm = min(jm, (lims[0] - ux) / lims[0], (ux + lims[1]) / lims[1], (lims[2] - uy) / lims[2],
                         (uy + lims[3]) / lims[3])
            m["jacobian"] = float(jm)
            # Conditioning of the conics (sigma >= 0 must survive rounding).
            cn = conics.detach().numpy()[vis]
            ev = [np.linalg.eigvalsh(np.array([[q[0], q[1]], [q[1], q[2]]])) for q in cn]
            m["conic_cond"] = float(max(e[1] / e[0] for e in ev)) if ev else 0.0
            m["visible"] = len(vis)
            m["touching"] = len(touched)
            m["touched"] = sorted(touched)
    outs = dict(rgb=rgb, alpha=alpha_img, depth=Dsum)
    leaves = dict(means=means, quats=quats, scales=scales, opacities=opac, sh=sh, w2c=w2c0, xi=xi)
    return outs, loss, leaves, m


def margins_ok(m):
    bad = []
    if not m["alpha_min"] > M_ALPHA_MIN:
        bad.append(f"alpha_min margin {m['alpha_min']:.2e}")
    if not m["alpha_max"] > M_ALPHA_MAX:
        bad.append(f"alpha_max margin {m['alpha_max']:.2e}")
    if not m["t_stop"] > M_T:
        bad.append(f"T stop margin {m['t_stop']:.2e}")
    if not m["color"] > M_COLOR:
        bad.append(f"colour margin {m['color']:.2e}")
    if not m["depth_gap"] > M_DEPTH:
        bad.append(f"depth gap {m['depth_gap']:.2e}")
    if not m["near"] > M_NEAR:
        bad.append(f"near margin {m['near']:.2e}")
    if not m["opacity"] > M_OPAC:
        bad.append(f"opacity margin {m['opacity']:.2e}")
    if not m["jacobian"] > M_JAC:
        bad.append(f"Jacobian clamp margin {m['jacobian']:.2e}")
    if not m["conic_cond"] < 1e4:
        bad.append(f"conic condition {m['conic_cond']:.1e}")
    return bad


SCENES = [
    # name, width, height, SH degree, random Gaussians, special cases, antialiased, background
    ("deg3_specials_40x33", 40, 33, 3, 24, "all", False, (0.25, 0.5, 0.75)),
    ("deg0_opaque_stack_36x28", 36, 28, 0, 16, "all", False, (0.0, 0.0, 0.0)),
    ("deg1_small_24x20", 24, 20, 1, 12, "none", False, (1.0, 1.0, 1.0)),
    ("deg2_specials_33x27", 33, 27, 2, 20, "nostack", False, (0.125, 0.0, 0.5)),
    ("deg1_antialiased_31x22", 31, 22, 1, 18, "all", True, (0.5, 0.25, 0.0)),
]


def rnd(a, digits):
    """Round to `digits` significant digits (keeps the JSON small; values are then exact in the file)."""
    return [float(f"{v:.{digits}g}") for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def make_scene(name, W, H, degree, n_random, specials, aa, bg, seed):
    rng = np.random.default_rng(seed)
    b = SceneBuilder(rng, W, H, degree)
    if specials != "none":
        special_gaussians(b, stack=(specials == "all"))
    random_gaussians(b, n_random)
    perm = rng.permutation(len(b.rows))  # storage order independent of depth order
    b.rows = [b.rows[i] for i in perm]
    sc = b.build()
    sc["degree"] = degree
    cam = dict(b.cam, w2c=b.w2c.tolist())
    opts = dict(OPTS, antialiased=aa, background=list(bg))
    probes = dict(rgb=torch.tensor(np.round(rng.normal(size=(H * W, 3)), 3), dtype=D),
                  alpha=torch.tensor(np.round(rng.normal(size=H * W), 3), dtype=D),
                  depth=torch.tensor(np.round(rng.normal(scale=0.3, size=H * W), 3), dtype=D))
    return sc, cam, opts, probes


def main():
    torch.set_grad_enabled(True)
    scenes = []
    for si, (name, W, H, degree, n_random, specials, aa, bg) in enumerate(SCENES):
        for attempt in range(200):
            seed = 20261215 + 1000 * si + attempt
            sc, cam, opts, probes = make_scene(name, W, H, degree, n_random, specials, aa, bg, seed)
            outs, loss, leaves, m = render(sc, cam, opts, probes, want_margins=True)
            bad = margins_ok(m)
            tags = sc["tags"]
            touched_tags = {tags[i] for i in m["touched"]}
            need = {"subpixel", "offscreen_left", "offscreen_right", "offscreen_top", "offscreen_bottom"} if specials != "none" else set()
            if specials == "all":
                need |= {"clamp_0999", "opaque_stack"}
            if not need <= touched_tags:
                bad.append(f"cases not rendered: {sorted(need - touched_tags)}")
            # (antialiased: the compensation keeps opacity * comp below 0.999, so no pixel clamps there)
            if specials == "all" and ((m["clamped"] == 0 and not aa) or m["stopped"] == 0):
                bad.append(f"clamped {m['clamped']} stopped {m['stopped']}")
            if not bad:
                break
            print(f"{name} seed {seed}: redraw ({'; '.join(bad)})")
        else:
            raise SystemExit(f"{name}: no seed kept the margins")
        loss.backward()
        g = {k: v.grad.detach().numpy() for k, v in leaves.items()}
        # gsplat.rendering's camera centre (inverse(viewmats)): only the tangent is comparable.
        _, loss_inv, leaves_inv, _ = render(sc, cam, opts, probes, campos_mode="inverse")
        loss_inv.backward()
        xi_inv = leaves_inv["xi"].grad.detach().numpy()
        print(f"{name}: seed {seed}, {len(tags)} Gaussians ({m['visible']} visible, {m['touching']} render), "
              f"{m['contributions']} pixel contributions, {m['clamped']} clamped at alpha_max, {m['stopped']} "
              f"pixels stopped at T <= 1e-4; margins: alpha_min {m['alpha_min']:.1e}, alpha_max {m['alpha_max']:.1e}, "
              f"T {m['t_stop']:.1e}, colour {m['color']:.1e}, depth gap {m['depth_gap']:.1e}, near {m['near']:.1e}, "
              f"opacity {m['opacity']:.1e}, Jacobian {m['jacobian']:.1e}; loss {loss.item():.6f}; "
              f"tangent |rt - inverse| {np.abs(g['xi'] - xi_inv).max():.1e}")
        DG = 15  # significant digits of the recorded outputs and gradients
        scenes.append(dict(
            name=name, seed=seed, sh_degree=degree, antialiased=aa, background=list(bg),
            camera=cam, tags=tags,
            means=sc["means"].tolist(), quats_wxyz=sc["quats"].tolist(), scales=sc["scales"].tolist(),
            opacities=sc["opacities"].tolist(), sh=sc["sh"].reshape(-1, 3).tolist(),
            probes=dict(rgb=probes["rgb"].reshape(-1).tolist(), alpha=probes["alpha"].tolist(),
                        depth=probes["depth"].tolist()),
            torch=dict(
                loss=loss.item(),
                rgb=rnd(outs["rgb"].detach(), DG), alpha=rnd(outs["alpha"].detach(), DG),
                depth=rnd(outs["depth"].detach(), DG),
                grad_means=rnd(g["means"], DG), grad_quats_wxyz=rnd(g["quats"], DG),
                grad_scales=rnd(g["scales"], DG), grad_opacities=rnd(g["opacities"], DG),
                grad_sh=rnd(g["sh"], DG), grad_w2c=rnd(g["w2c"][:3], DG),
                grad_w2c_tangent=rnd(g["xi"], DG), grad_w2c_tangent_gsplat_inverse=rnd(xi_inv, DG),
            ),
            stats=dict(visible=m["visible"], rendering=m["touching"], clamped_pixels=m["clamped"],
                       stopped_pixels=m["stopped"], min_margins=dict(
                           alpha_min=m["alpha_min"], alpha_max=m["alpha_max"], t_stop=m["t_stop"],
                           color=m["color"], depth_gap=m["depth_gap"], near=m["near"], opacity=m["opacity"],
                           jacobian=m["jacobian"])),
        ))
    doc = dict(
        source=f"gsplat {gsplat.__version__} gsplat/cuda/_torch_impl.py projection + SH, torch "
               f"{torch.__version__} autograd, float64, CPU; compositor in scripts/make_raster_grad_fixtures.py",
        options=dict((k, v) for k, v in OPTS.items()),
        loss="sum(rgb * probes.rgb) + sum(alpha * probes.alpha) + sum(depth * probes.depth)",
        layout="images row-major [H*W] (rgb [H*W*3]); grad_sh [N*K*3]; grad_w2c top 3x4 row-major; "
               "grad_w2c_tangent [rho, omega] of exp(xi) w2c",
        scenes=scenes,
    )
    tmp = OUT + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, separators=(",", ":"))
    os.replace(tmp, OUT)
    print("wrote", OUT, os.path.getsize(OUT), "bytes")


if __name__ == "__main__":
    main()
