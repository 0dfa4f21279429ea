#!/usr/bin/env python3
"""Small reference fixtures for the Rust geometry module (tests/geometry.rs).

Runs the reference package's own functions (depth_anything_3, e3nn, evo, numpy) on seeded
random inputs and writes fixtures/geometry/*.safetensors (float64 unless noted).

Usage: python scripts/make_geometry_fixtures.py [out_dir]   (python: the reference venv outside the repo)
"""
import math
import os
import sys

import numpy as np
from reference_env import require_pinned_torch

require_pinned_torch()  # before the first torch import: names the pin instead of an import error

import torch
from safetensors.numpy import save_file

from depth_anything_3.api import DepthAnything3
from depth_anything_3.model.utils.transform import (
    cam_quat_xyzw_to_world_quat_wxyz,
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
)
from depth_anything_3.specs import Prediction
from depth_anything_3.utils.export.glb import _depths_to_world_points_with_colors
from depth_anything_3.utils.geometry import affine_inverse
from depth_anything_3.utils.pose_align import align_poses_umeyama
from depth_anything_3.utils.sh_helpers import project_to_so3_strict, rotate_sh
from e3nn.o3 import matrix_to_angles, wigner_D

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "geometry")
os.makedirs(OUT, exist_ok=True)
torch.manual_seed(0)
rng = np.random.default_rng(0)


def save(name, tensors):
    arrays = {k: np.ascontiguousarray(v.numpy() if torch.is_tensor(v) else np.asarray(v)) for k, v in tensors.items()}
    tmp = os.path.join(OUT, name + ".tmp")
    save_file(arrays, tmp)
    os.replace(tmp, os.path.join(OUT, name))
    print(name, {k: (a.dtype.str, a.shape) for k, a in arrays.items()})


def random_rotations(n):
    q = torch.randn(n, 4, dtype=torch.float64)
    return quat_to_mat(q)


def random_w2c(n, scale=2.0):
    e = torch.zeros(n, 4, 4, dtype=torch.float64)
    e[:, :3, :3] = random_rotations(n)
    e[:, :3, 3] = torch.randn(n, 3, dtype=torch.float64) * scale
    e[:, 3, 3] = 1.0
    return e


# 1. Quaternions. Rotations near each axis' 180-degree turn exercise every mat_to_quat branch,
# and perturbed (non-orthonormal) matrices pin down the exact candidate formula.
quats = torch.randn(64, 4, dtype=torch.float64) * torch.rand(64, 1, dtype=torch.float64).mul(3).add(0.2)
rots = [random_rotations(40)]
for axis in range(3):
    q = torch.zeros(6, 4, dtype=torch.float64)
    q[:, axis] = 1.0
    q[:, 3] = torch.linspace(-0.05, 0.05, 6, dtype=torch.float64)
    rots.append(quat_to_mat(q))
rots.append(torch.eye(3, dtype=torch.float64)[None])
rots.append(random_rotations(12) + 0.05 * torch.randn(12, 3, 3, dtype=torch.float64))
rots = torch.cat(rots)
gs_raw = torch.randn(32, 4, dtype=torch.float64)
gs_c2w = affine_inverse(random_w2c(32))
gs_norm = gs_raw / (gs_raw.norm(dim=-1, keepdim=True) + 1e-8)
gs_world = cam_quat_xyzw_to_world_quat_wxyz(gs_norm[None], gs_c2w[None])[0]
save(
    "quaternions.safetensors",
    {
        "quat": quats,
        "quat_to_mat": quat_to_mat(quats),
        "rot": rots,
        "mat_to_quat": mat_to_quat(rots),
        "gs_raw": gs_raw,
        "gs_c2w": gs_c2w,
        "gs_world_quat": gs_world,
    },
)

# 2. Pose encoding (H != W so the fov order matters).
H, W = 280, 504
enc = torch.cat(
    [
        torch.randn(16, 3, dtype=torch.float64),
        torch.randn(16, 4, dtype=torch.float64),
        torch.rand(16, 2, dtype=torch.float64) * 1.5 + 0.3,
    ],
    dim=-1,
)
c2w_dec, k_dec = pose_encoding_to_extri_intri(enc[None], (H, W))
w2c_dec = affine_inverse(torch.cat([c2w_dec, torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(1, 16, 1, 4)], -2))
w2c_in = random_w2c(16)
k_in = torch.zeros(16, 3, 3, dtype=torch.float64)
k_in[:, 0, 0] = torch.rand(16, dtype=torch.float64) * 400 + 200
k_in[:, 1, 1] = torch.rand(16, dtype=torch.float64) * 400 + 200
k_in[:, 0, 2] = W / 2
k_in[:, 1, 2] = H / 2
k_in[:, 2, 2] = 1
# CameraEnc: c2ws = affine_inverse(ext); extri_intri_to_pose_encoding(c2ws, ixt, (H, W)) (returns .float()).
enc_in = extri_intri_to_pose_encoding(affine_inverse(w2c_in)[None].double(), k_in[None], (H, W))
enc_in64 = torch.cat(
    [
        affine_inverse(w2c_in)[:, :3, 3],
        mat_to_quat(affine_inverse(w2c_in)[:, :3, :3]),
        (2 * torch.atan((H / 2) / k_in[:, 1, 1]))[:, None],
        (2 * torch.atan((W / 2) / k_in[:, 0, 0]))[:, None],
    ],
    -1,
)
assert torch.allclose(enc_in[0].double(), enc_in64, atol=1e-6)
save(
    "pose_encoding.safetensors",
    {
        "hw": torch.tensor([H, W], dtype=torch.int64),
        "enc": enc,
        "dec_w2c": w2c_dec[0, :, :3, :],
        "dec_k": k_dec[0].double(),
        "w2c": w2c_in,
        "k": k_in,
        "enc_of_w2c": enc_in64,
        "enc_of_w2c_f32": enc_in[0],
    },
)

# 3. normalize_extrinsics (odd count, even count -> torch's lower median, tiny baseline -> 0.1 clamp).
norm = {}
for name, ext in {
    "odd": random_w2c(5),
    "even": random_w2c(6),
    "tiny": random_w2c(4, scale=0.01),
}.items():
    norm[f"{name}.in"] = ext
    norm[f"{name}.out"] = DepthAnything3._normalize_extrinsics(None, ext[None].clone())[0]
save("normalize_extrinsics.safetensors", norm)

# 4. Umeyama alignment (pred = ref, input = est) and the API post-processing.
def sim3_of(rot, t, s, w2c):
    c2w = affine_inverse(torch.as_tensor(w2c)).numpy()
    out = c2w.copy()
    out[:, :3, :3] = rot @ c2w[:, :3, :3]
    out[:, :3, 3] = s * (rot @ c2w[:, :3, 3].T).T + t
    return affine_inverse(torch.from_numpy(out)).numpy()


ume = {}
for name, n, n_out in (("small", 6, 0), ("ransac", 12, 3), ("ransac_clean", 14, 0)):
    inp = random_w2c(n).numpy()
    rot = random_rotations(1)[0].numpy()
    pred = sim3_of(rot, rng.normal(size=3), 0.37, inp)
    pred[:, :3, 3] += rng.normal(size=(n, 3)) * 0.01  # noise
    for i in range(n_out):
        pred[i * 2 + 1, :3, 3] += rng.normal(size=3) * 3.0  # outliers
    pred34 = pred[:, :3, :].astype(np.float32)
    r, t, s, aligned = align_poses_umeyama(pred34, inp, ransac=n >= 10, return_aligned=True, random_state=42)
    depth = rng.uniform(0.5, 5.0, size=(n, 3, 4)).astype(np.float32)
    out = {}
    for keep_scale in (True, False):
        p = Prediction(depth=depth.copy(), is_metric=0, extrinsics=pred34.copy(), intrinsics=None)
        k = torch.from_numpy(np.tile(np.eye(3), (n, 1, 1)) * 300.0)
        p = DepthAnything3._align_to_input_extrinsics_intrinsics(None, torch.from_numpy(inp), k, p, keep_scale)
        out[keep_scale] = p
    ume.update(
        {
            f"{name}.pred": pred34,
            f"{name}.input": inp,
            f"{name}.r": r,
            f"{name}.t": t,
            f"{name}.s": np.array([s]),
            f"{name}.aligned": aligned,
            f"{name}.depth": depth,
            f"{name}.api_scaled.depth": out[True].depth,
            f"{name}.api_scaled.extrinsics": out[True].extrinsics,
            f"{name}.api_mapped.depth": out[False].depth,
            f"{name}.api_mapped.extrinsics": out[False].extrinsics,
        }
    )
# numpy's default_rng stream, as the pose RANSAC draws it.
g = np.random.default_rng(42)
ume["rng42.raw"] = g.bit_generator.random_raw(6).astype(np.uint64).view(np.int64)
for n in (10, 12, 25, 997, 12000):
    g = np.random.default_rng(42)
    size = max(3, (n + 1) // 2) if n < 1000 else 600
    ume[f"rng42.choice{n}"] = np.stack([g.choice(np.arange(n), size=size, replace=False) for _ in range(4)])
save("umeyama.safetensors", ume)

# 5. SH rotation: e3nn in float64 (tight) and the reference rotate_sh (float32 path).
torch.set_default_dtype(torch.float64)
sh_rot = random_rotations(12)
sh_rot[0] = torch.eye(3)
perm = torch.tensor([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
r_perm = project_to_so3_strict(torch.linalg.inv(perm) @ sh_rot @ perm)
a, b, c = matrix_to_angles(r_perm)
sh = {"rot": sh_rot, "alpha": a, "beta": b, "gamma": c}
for l in range(3):
    sh[f"D{l}"] = wigner_D(l, a, -b, c)
torch.set_default_dtype(torch.float32)
coeffs = torch.randn(12, 3, 9)
sh["coeffs"] = coeffs.double()
sh["rotated_f32"] = rotate_sh(coeffs, sh_rot.float()[:, None]).double()
save("sh_rotation.safetensors", sh)

# 6. Depth -> world points (glb exporter), 2 views of 5x7.
n, h, w = 2, 5, 7
depth = rng.uniform(0.5, 4.0, size=(n, h, w)).astype(np.float32)
kk = np.tile(np.array([[60.0, 0, 3.2], [0, 55.0, 2.4], [0, 0, 1]]), (n, 1, 1)).astype(np.float32)
ext = random_w2c(n).numpy()[:, :3, :].astype(np.float32)
pts, _ = _depths_to_world_points_with_colors(depth, kk, ext, np.zeros((n, h, w, 3), np.uint8), None, 0.0)
save("world_points.safetensors", {"depth": depth, "k": kk, "w2c": ext, "points": pts.reshape(n, h, w, 3)})

# 7. Ray -> pose with more than 8000 inliers (the 95 % / randperm(keep_len)[:8000] refit path),
# 2 views of 96x96 cells. Only the first 8 entries of each hypothesis randperm are kept (that is
# all the solver reads); the subsample permutations are stored whole.
from addict import Dict  # noqa: E402
from depth_anything_3.model.da3 import DepthAnything3Net  # noqa: E402
from depth_anything_3.utils.ray_utils import get_extrinsic_from_camray  # noqa: E402

torch.manual_seed(1234)
h, w = 96, 96
rays, confs = [], []
for view, (quat, centre, focal) in enumerate(
    [([0.05, -0.1, 0.02, 0.99], [0.2, -0.1, 0.4], [1.3, 1.7]), ([-0.15, 0.2, 0.1, 0.95], [-1.0, 0.5, 0.3], [2.2, 2.0])]
):
    r = quat_to_mat(torch.tensor(quat, dtype=torch.float64))
    ys, xs = torch.meshgrid(
        -1 + (2 * torch.arange(h, dtype=torch.float64) + 1) / h,
        -1 + (2 * torch.arange(w, dtype=torch.float64) + 1) / w,
        indexing="ij",
    )
    d = torch.stack([xs / focal[0], ys / focal[1], torch.ones_like(xs)], -1) @ r.T * 0.8
    o = torch.tensor(centre, dtype=torch.float64).expand(h, w, 3)
    ray = torch.cat([d, o], -1)
    bad = torch.rand(h, w) < 0.03
    ray[..., :2][bad] += torch.randn(int(bad.sum()), 2, dtype=torch.float64) * 0.6
    rays.append(ray)
    confs.append(1.0 + torch.rand(h, w, dtype=torch.float64) * 2.0)
ray = torch.stack(rays)[None].float()
conf = torch.stack(confs)[None].float()
calls = []
original_randperm = torch.randperm


def recording_randperm(*args, **kwargs):
    out = original_randperm(*args, **kwargs)
    calls.append(out)
    return out


state = torch.get_rng_state()
torch.randperm = recording_randperm
try:
    c2w, focal, pp = get_extrinsic_from_camray(ray.clone(), conf.clone(), h, w)
finally:
    torch.randperm = original_randperm
assert len(calls) == 102, f"expected 100 hypothesis + 2 subsample draws, got {len(calls)}"
IMG_H, IMG_W = 168, 168
torch.set_rng_state(state)
stored = DepthAnything3Net._process_ray_pose_estimation(None, Dict(ray=ray.clone(), ray_conf=conf.clone()), IMG_H, IMG_W)
save(
    "raypose_large.safetensors",
    {
        "ray": ray,
        "ray_conf": conf,
        "image_hw": torch.tensor([IMG_H, IMG_W], dtype=torch.int64),
        "sample_idx": torch.stack([c[:8] for c in calls[:100]]).int(),
        "n_sample": torch.tensor([len(calls[0])], dtype=torch.int64),
        "subsample0": calls[100].int(),
        "subsample1": calls[101].int(),
        "solver.c2w": c2w,
        "solver.focal": focal,
        "solver.pp": pp,
        "extrinsics": stored.extrinsics,
        "intrinsics": stored.intrinsics,
    },
)

# 8. torch's unstable CPU argsort (descending) on tie-heavy keys: the port reproduces its order.
torch.manual_seed(99)
sort_fx = {}
for name, n, levels in (("a", 6000, 5), ("b", 700, 2), ("c", 40, 3), ("d", 3000, 2000)):
    keys = (torch.rand(n) * levels).floor() / levels
    keys[:: 97] = 0.0
    sort_fx[f"{name}.keys"] = keys
    sort_fx[f"{name}.argsort"] = torch.argsort(keys, descending=True).int()
save("torch_sort.safetensors", sort_fx)
