"""Record gsplat 1.5.3's pure-PyTorch projection outputs for small fixture scenes (CPU, float64).

Writes fixtures/gsplat/projection.json, read by splat-wgpu/tests/gsplat_parity.rs.
Uses gsplat/cuda/_torch_impl.py: _quat_scale_to_covar_preci, _fully_fused_projection (pinhole, eps2d 0.3,
fixed 3.33-sigma radii: the torch reference has no opacity-aware extent) and _spherical_harmonics
(colours + 0.5 as gsplat.rendering does before its clamp at 0).

Run: python scripts/make_gsplat_fixtures.py   (python: the reference venv outside the repo, with
`pip install gsplat==1.5.3`)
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

OUT = os.path.join(os.path.dirname(__file__), "..", "fixtures", "gsplat", "projection.json")


def rot_from_axis_angle(v):
    th = np.linalg.norm(v)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def make_scene(rng, n, degree, width, height):
    f = 0.8 * width
    cam = dict(width=width, height=height, fx=f, fy=f * 1.1, cx=width * 0.47, cy=height * 0.55)
    w2c = np.eye(4)
    w2c[:3, :3] = rot_from_axis_angle(rng.uniform(-0.15, 0.15, 3))
    w2c[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    cam["w2c"] = w2c.tolist()
    z = rng.uniform(1.0, 8.0, n)
    spread = np.where(np.arange(n) % 8 == 3, 1.2, 0.6)  # some far off-axis: Jacobian clamp, off-screen
    means_c = np.stack([rng.uniform(-1, 1, n) * spread * z, rng.uniform(-1, 1, n) * spread * z * 0.8, z], -1)
    means_c[np.arange(n) % 8 == 5, 2] *= -1  # behind the camera
    R, t = w2c[:3, :3], w2c[:3, 3]
    means = (means_c - t) @ R  # world = R^T (c - t)
    base = np.where(np.arange(n) % 8 == 0, 0.5, np.where(np.arange(n) % 8 == 1, 0.003, 0.08))
    scales = base[:, None] * rng.uniform(0.2, 2.0, (n, 3))
    quats = rng.normal(size=(n, 4)) * rng.uniform(0.5, 2.0, (n, 1))  # unnormalised
    opac = rng.uniform(0.05, 1.0, n)
    k = (degree + 1) ** 2
    sh = rng.normal(scale=0.3, size=(n, k, 3))
    return cam, means, quats, scales, opac, sh


def run(cam, means, quats, scales, opac, sh, degree):
    d = torch.float64
    tm = torch.tensor(means, dtype=d)
    covars, _ = _quat_scale_to_covar_preci(torch.tensor(quats, dtype=d), torch.tensor(scales, dtype=d), compute_preci=False)
    viewmats = torch.tensor(cam["w2c"], dtype=d)[None]
    K = torch.tensor([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], dtype=d)[None]
    radii, means2d, depths, conics, comp = _fully_fused_projection(
        tm, covars, viewmats, K, cam["width"], cam["height"], eps2d=0.3, near_plane=0.01, far_plane=1e10,
        calc_compensations=True,
    )
    campos = torch.inverse(viewmats)[0, :3, 3]
    colors = _spherical_harmonics(degree, tm - campos, torch.tensor(sh, dtype=d)) + 0.5
    return dict(
        radii=radii[0].tolist(),
        means2d=means2d[0].tolist(),
        depths=depths[0].tolist(),
        conics=conics[0].tolist(),
        compensations=comp[0].tolist(),
        colors=colors.tolist(),
    )


def main():
    rng = np.random.default_rng(20261213)
    scenes = []
    for degree, (w, h) in [(3, (160, 120)), (1, (97, 64)), (0, (64, 96)), (2, (200, 150))]:
        cam, means, quats, scales, opac, sh = make_scene(rng, 64, degree, w, h)
        out = run(cam, means, quats, scales, opac, sh, degree)
        scenes.append(dict(camera=cam, sh_degree=degree, means=means.tolist(), quats_wxyz=quats.tolist(),
                           scales=scales.tolist(), opacities=opac.tolist(), sh=sh.reshape(len(means), -1).tolist(),
                           gsplat=out))
    doc = dict(source=f"gsplat {gsplat.__version__} gsplat/cuda/_torch_impl.py, torch {torch.__version__}, float64, CPU",
               eps2d=0.3, near=0.01, far=1e10, scenes=scenes)
    tmp = OUT + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f)
    os.replace(tmp, OUT)
    print("wrote", OUT, os.path.getsize(OUT), "bytes;", sum((np.array(s["gsplat"]["radii"]) > 0).all(-1).sum() for s in scenes), "visible")


if __name__ == "__main__":
    main()
