"""Times gsplat's rasterization rules in PyTorch (CPU, float32) on the scene of splat-wgpu's
`examples/raster_bench.rs`, for a side-by-side ratio with splat-wgpu's CPU path.

Scene: the Middlebury Motorcycle fixture (fixtures/motorcycle) at the original 741x500: one Gaussian per pixel
of the half-resolution left photo (92,500), at its ground-truth depth (holes filled from the farthest known
neighbour), discs of 0.45 half-resolution pixels (0.9 px at 741x500) std-dev, opacity 0.98, SH degree 0,
rendered from the right camera. The same construction as splat-wgpu/tests/common/motorcycle.rs (block 1).

gsplat has no CPU rasterizer (its compositor and tile intersection are CUDA; `_isect_tiles` in its torch
reference is a per-Gaussian Python loop), so:
  - projection: gsplat 1.5.3's own pure-torch `_quat_scale_to_covar_preci`, `_fully_fused_projection`
    (pinhole, eps2d 0.3, near 0.01, 3.33-sigma radii) and `_spherical_harmonics` (+ 0.5, clamped at 0);
  - tiles: `_isect_tiles`'s rule vectorised (16x16 tiles, rect from the radii, key = tile << 32 | depth
    bits, stable sort so ties keep the index order);
  - compositing: per chunk of tiles of similar list lengths, a padded [tiles, 256 pixels, list] tensor with gsplat's rules: sigma < 0 and
    alpha < 1/255 skipped, alpha = min(0.999, o exp(-sigma)), stop when T (1 - alpha) <= 1e-4 (that Gaussian
    excluded), rgb = sum(c alpha T) + T_final bg; chunks of tiles bound the memory.
Backward: each tile chunk's autograd graph is run at once into leaf copies of the projected quantities,
then one backward through the projection (means, quats, scales, opacities, SH, w2c).
Loss (for the backward's output gradient): 0.5 |rgb - photo|^2, the right photo nearest-upsampled.

Run: python scripts/bench_gsplat_rules.py [--threads 2] [--repeats 5]
(python: a venv outside the repo with torch (CPU), numpy, pillow and `pip install gsplat==1.5.3`)
"""
import argparse
import json
import math
import os
import time

import numpy as np
import torch
from PIL import Image
import gsplat
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics

from tile_blend import ALPHA_MIN, TILE, blend, pixel_centres

FIX = os.path.join(os.path.dirname(__file__), "..", "fixtures", "motorcycle")
SH_C0 = 0.28209479177387814
TILES_PER_CHUNK = 16


def scene():
    meta = json.load(open(os.path.join(FIX, "meta.json")))
    left = np.asarray(Image.open(os.path.join(FIX, "left.png")).convert("RGB"), dtype=np.uint8)
    right = np.asarray(Image.open(os.path.join(FIX, "right.png")).convert("RGB"), dtype=np.uint8)
    d = np.asarray(Image.open(os.path.join(FIX, "left_depth_mm.png")), dtype=np.float64)
    h, w = d.shape
    z = np.where(d > 0, (d.astype(np.float32) / np.float32(1000.0)), 0).astype(np.float32)
    while (z == 0).any():  # holes: the farthest known 4-neighbour, repeatedly
        p = np.pad(z, 1)
        far = np.maximum.reduce([p[1:-1, :-2], p[1:-1, 2:], p[:-2, 1:-1], p[2:, 1:-1]])
        z = np.where(z == 0, far, z)
    f32 = np.float32
    fx, fy, cx, cy = f32(meta["fx"]), f32(meta["fy"]), f32(meta["cx_left"]), f32(meta["cy"])
    u = (np.arange(w, dtype=f32) + f32(0.5))[None, :]
    v = (np.arange(h, dtype=f32) + f32(0.5))[:, None]
    means = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1).reshape(-1, 3)
    s = (f32(0.45) * z / fx).reshape(-1)
    scales = np.stack([s, s, f32(0.1) * s], -1)
    n = means.shape[0]
    quats = np.tile(np.array([1, 0, 0, 0], f32), (n, 1))
    opac = np.full(n, 0.98, f32)
    rgb = left.reshape(-1, 3).astype(f32) / f32(255.0)
    sh = ((rgb - 0.5) / SH_C0).astype(f32)[:, None, :]
    # The right camera at the original resolution (x2; pixel centres at +0.5 scale with the focal length).
    W, H = 741, 2 * h
    K = np.array([[2 * fx, 0, 2 * f32(meta["cx_right"])], [0, 2 * fy, 2 * cy], [0, 0, 1]], f32)
    w2c = np.eye(4, dtype=f32)
    w2c[0, 3] = -meta["baseline_m"]
    ys, xs = np.arange(H) // 2, np.minimum(np.arange(W) // 2, right.shape[1] - 1)
    target = right[ys][:, xs].astype(f32) / f32(255.0)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    return dict(means=t(means), quats=t(quats), scales=t(scales), opac=t(opac), sh=t(sh), K=t(K), w2c=t(w2c),
                W=W, H=H, target=t(target))


def project(sc, means, quats, scales, opac, sh, w2c):
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False, triu=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(
        means, covars, w2c[None], sc["K"][None], sc["W"], sc["H"], eps2d=0.3, near_plane=0.01, far_plane=1e10)
    radii, means2d, depths, conics = radii[0], means2d[0], depths[0], conics[0]
    campos = torch.linalg.inv(w2c)[:3, 3]
    dirs = means - campos
    colors = torch.clamp_min(_spherical_harmonics(0, dirs, sh) + 0.5, 0.0)
    valid = (radii > 0).all(-1) & (opac >= ALPHA_MIN)
    return valid, radii, means2d, depths, conics, colors


@torch.no_grad()
def isect(means2d, radii, depths, valid, tw, th):
    """`_isect_tiles` + `_isect_offset_encode`, vectorised: per tile, its Gaussian ids in depth order."""
    tmin = torch.floor(means2d / TILE - radii / TILE).int()
    tmax = torch.ceil(means2d / TILE + radii / TILE).int()
    tmin[:, 0].clamp_(0, tw), tmax[:, 0].clamp_(0, tw)
    tmin[:, 1].clamp_(0, th), tmax[:, 1].clamp_(0, th)
    ext = (tmax - tmin).clamp_min(0)
    counts = (ext[:, 0] * ext[:, 1]) * valid
    gid = torch.repeat_interleave(torch.arange(len(counts)), counts)
    local = torch.arange(len(gid)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    ew = ext[gid, 0]
    tile = (tmin[gid, 1] + local // ew) * tw + tmin[gid, 0] + local % ew
    key = (tile.long() << 32) | (depths.float()[gid].view(torch.int32).long() & 0xFFFFFFFF)
    key, order = torch.sort(key, stable=True)
    flat = gid[order]
    tile_counts = torch.bincount(key >> 32, minlength=tw * th)
    return flat, tile_counts


def composite(means2d, conics, opac, colors, depths, flat, tile_counts, tw, th, W, H, bg, go=None):
    """Composites tile chunks; with `go` it also back-propagates each chunk's part of sum(go * rgb)."""
    offsets = torch.cumsum(tile_counts, 0) - tile_counts
    rgb = torch.zeros(th * TILE, tw * TILE, 3)
    px, py = pixel_centres()
    if go is not None:
        gpad = torch.zeros(th * TILE, tw * TILE, 3)
        gpad[:H, :W] = go
    by_count = torch.argsort(tile_counts, stable=True)  # chunks of similar list lengths pad little
    for c0 in range(0, tw * th, TILES_PER_CHUNK):
        tiles = by_count[c0:c0 + TILES_PER_CHUNK]
        cnt, off = tile_counts[tiles], offsets[tiles]
        L = int(cnt.max())
        if L == 0:
            continue
        j = torch.arange(L)
        present = j[None, :] < cnt[:, None]  # [B, L]
        ids = flat[(off[:, None] + j[None, :]).clamp_max(len(flat) - 1) * present]
        tx, ty = (tiles % tw).float() * TILE, (tiles // tw).float() * TILE
        with torch.enable_grad() if go is not None else torch.no_grad():
            wgt, t_final = blend(means2d[ids], conics[ids], opac[ids], tx, ty, px, py, present)
            col = colors[ids]
            out = torch.einsum("bpl,blc->bpc", wgt, col) + t_final[..., None] * bg
            img = out.reshape(-1, TILE, TILE, 3)
            if go is not None:
                gt = torch.stack([gpad[int(y):int(y) + TILE, int(x):int(x) + TILE] for x, y in zip(tx, ty)])
                (img * gt).sum().backward()
        for b, (x, y) in enumerate(zip(tx.int().tolist(), ty.int().tolist())):
            rgb[y:y + TILE, x:x + TILE] = img[b].detach()
    return rgb[:H, :W]


def render(sc, grad=False, go=None):
    params = [sc[k].clone().requires_grad_(grad) for k in ("means", "quats", "scales", "opac", "sh", "w2c")]
    with torch.enable_grad() if grad else torch.no_grad():
        valid, radii, means2d, depths, conics, colors = project(sc, *params)
    tw, th = math.ceil(sc["W"] / TILE), math.ceil(sc["H"] / TILE)
    flat, tile_counts = isect(means2d.detach(), radii, depths.detach(), valid, tw, th)
    proj = [means2d, conics, params[3], colors, depths]
    leaves = [p.detach().requires_grad_(grad) for p in proj]
    rgb = composite(*leaves, flat, tile_counts, tw, th, sc["W"], sc["H"], torch.zeros(3), go if grad else None)
    if grad:
        pairs = [(p, l.grad) for p, l in zip(proj, leaves) if l.grad is not None]
        torch.autograd.backward([p for p, _ in pairs], [g for _, g in pairs])
        return rgb, [p.grad for p in params], len(flat)
    return rgb, None, len(flat)


def best_median(f, reps):
    """Best and median wall seconds, median CPU seconds (all threads: on a contended machine wall time
    mostly measures the other jobs)."""
    ts, cs = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        f()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    ts.sort(), cs.sort()
    return ts[0], ts[len(ts) // 2], cs[len(cs) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sc = scene()
    rgb, _, nisect = render(sc)
    go = rgb - sc["target"]
    print(f"gsplat {gsplat.__version__} rules, torch {torch.__version__}, {a.threads} threads, float32 CPU: "
          f"{len(sc['means'])} Gaussians, {sc['W']}x{sc['H']}, {nisect} tile intersections")
    f = best_median(lambda: render(sc), a.repeats)
    fb = best_median(lambda: render(sc, True, go), a.repeats)
    print("| stage | best s | median s | median CPU s (all threads) |\n|---|---|---|---|")
    print(f"| forward | {f[0]:.4f} | {f[1]:.4f} | {f[2]:.2f} |")
    print(f"| forward+backward | {fb[0]:.4f} | {fb[1]:.4f} | {fb[2]:.2f} |")


if __name__ == "__main__":
    main()
