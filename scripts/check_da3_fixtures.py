#!/usr/bin/env python3
"""Independent NumPy checks of fixtures/da3: do the recorded tensors mean what their key names say?

Recomputes, from model.safetensors and other trace keys, with plain NumPy (no reference code):
token assembly, patch embedding, block 0 (attention + MLP / SwiGLU), the cat-token features and the view
reordering, the selector choice, the camera decoder and pose decoding, world points, the Gaussian means /
opacities, and the nested metric combination. Prints the max abs error of each and fails above tolerance.

    python scripts/check_da3_fixtures.py   # python: the reference venv outside the repo
"""

from __future__ import annotations

import os
import sys

import numpy as np
from safetensors.numpy import load_file

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "fixtures", "da3")
FAILURES = []


def check(name, got, want, tol=2e-5):
    err = float(np.max(np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))))
    scale = max(1.0, float(np.max(np.abs(want))))
    ok = err <= tol * scale
    print(f"{'ok  ' if ok else 'FAIL'} {name}: max abs err {err:.3g}")
    if not ok:
        FAILURES.append(name)


def ln(x, w, b, eps):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * w + b


def gelu(x):
    from math import erf
    return 0.5 * x * (1 + np.vectorize(erf)(x / np.sqrt(2)))


def silu(x):
    return x / (1 + np.exp(-x))


def load(variant):
    d = os.path.join(ROOT, variant)
    w = {k: v.astype(np.float64) for k, v in load_file(os.path.join(d, "model.safetensors")).items()}
    t = {k: (v.astype(np.float64) if v.dtype.kind == "f" else v) for k, v in
         load_file(os.path.join(d, "trace.safetensors")).items()}
    return w, t


def block0(w, p, x, heads):
    """Block 0 is local, before rope/qknorm start: x [n, D] of one view."""
    D = x.shape[-1]
    h = ln(x, w[p + "norm1.weight"], w[p + "norm1.bias"], 1e-6)
    qkv = h @ w[p + "attn.qkv.weight"].T + w[p + "attn.qkv.bias"]
    q, k, v = qkv.reshape(len(x), 3, heads, D // heads).transpose(1, 2, 0, 3)
    a = q @ k.transpose(0, 2, 1) / np.sqrt(D // heads)
    a = np.exp(a - a.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    o = (a @ v).transpose(1, 0, 2).reshape(len(x), D)
    o = o @ w[p + "attn.proj.weight"].T + w[p + "attn.proj.bias"]
    x = x + w[p + "ls1.gamma"] * o
    h = ln(x, w[p + "norm2.weight"], w[p + "norm2.bias"], 1e-6)
    if p + "mlp.w12.weight" in w:
        x12 = h @ w[p + "mlp.w12.weight"].T + w[p + "mlp.w12.bias"]
        x1, x2 = np.split(x12, 2, axis=-1)
        f = (silu(x1) * x2) @ w[p + "mlp.w3.weight"].T + w[p + "mlp.w3.bias"]
    else:
        f = gelu(h @ w[p + "mlp.fc1.weight"].T + w[p + "mlp.fc1.bias"]) @ w[p + "mlp.fc2.weight"].T
        f = f + w[p + "mlp.fc2.bias"]
    return x + w[p + "ls2.gamma"] * f


def restore(x, b):
    """Reordered views [b, 0..b-1, b+1..] back to the original order."""
    S = x.shape[1]
    order = [b] + [s for s in range(S) if s != b]
    out = np.empty_like(x)
    for pos, s in enumerate(order):
        out[:, s] = x[:, pos]
    return out


def saddle_balanced(cls):
    c = cls / np.linalg.norm(cls, axis=-1, keepdims=True)
    S = len(c)
    sim = (c @ c.T - np.eye(S)).sum(-1) / (S - 1)
    nrm = np.linalg.norm(cls, axis=-1)
    var = c.var(-1, ddof=1)
    mm = [(m - m.min()) / (m.max() - m.min() + 1e-8) for m in (sim, nrm, var)]
    return int(np.argmin(sum(np.abs(m - 0.5) for m in mm)))


def quat_to_mat(q):
    x, y, z, r = q
    two_s = 2.0 / (q * q).sum()
    return np.array([
        [1 - two_s * (y * y + z * z), two_s * (x * y - z * r), two_s * (x * z + y * r)],
        [two_s * (x * y + z * r), 1 - two_s * (x * x + z * z), two_s * (y * z - x * r)],
        [two_s * (x * z - y * r), two_s * (y * z + x * r), 1 - two_s * (x * x + y * y)]])


def check_backbone(variant, w, t, heads, cat_token):
    p = "model.backbone.pretrained."
    x = t["input.images"][0]
    S, _, H, W = x.shape
    ph, pw = H // 14, W // 14
    D = w[p + "cls_token"].shape[-1]
    patches = x.reshape(S, 3, ph, 14, pw, 14).transpose(0, 2, 4, 1, 3, 5).reshape(S, ph * pw, -1)
    pe = patches @ w[p + "patch_embed.proj.weight"].reshape(D, -1).T + w[p + "patch_embed.proj.bias"]
    check(f"{variant} bb.patch_embed", t["bb.patch_embed"], pe)
    tok = np.concatenate([np.broadcast_to(w[p + "cls_token"][0], (S, 1, D)), t["bb.patch_embed"]], 1)
    check(f"{variant} bb.tokens", t["bb.tokens"][0], tok + t["bb.pos_embed"])
    b0 = np.stack([block0(w, p + "blocks.0.", t["bb.tokens"][0, s], heads) for s in range(S)])
    check(f"{variant} bb.block0 (attention + FFN)", t["bb.block0"][0], b0, 5e-5)
    if "bb.cls_for_select" in t:
        check(f"{variant} bb.cls_for_select = block0 cls", t["bb.cls_for_select"][0], t["bb.block0"][0, :, 0])
        b = saddle_balanced(t["bb.cls_for_select"][0])
        assert b == int(t["bb.ref_view"][0]) == int(t["refview.saddle_balanced"][0]), (b, t["bb.ref_view"])
        print(f"ok   {variant} saddle_balanced recomputed -> view {b}")
    else:
        b = 0
    # Features handed to the heads, from the recorded block outputs (reordered views restored).
    import json
    cfg = json.load(open(os.path.join(ROOT, variant, "config.json")))["config"]["net"]
    alt = cfg["alt_start"]
    local = None
    feats = []
    for i in range(cfg["depth"]):
        xi = t[f"bb.block{i}"]
        xi = restore(xi, b) if (alt != -1 and i >= alt - 1 and b) else xi
        is_global = alt != -1 and i >= alt and i % 2 == 1
        if not is_global:
            local = xi
        if i in cfg["out_layers"]:
            feats.append((local, xi))
    for j, (loc, glob) in enumerate(feats):
        normed = ln(glob, w[p + "norm.weight"], w[p + "norm.bias"], 1e-5)
        want = np.concatenate([loc, normed], -1) if cat_token else normed
        check(f"{variant} bb.feat{j}", t[f"bb.feat{j}"], want[:, :, 1:])
        cam = np.concatenate([loc, glob], -1) if cat_token else glob
        check(f"{variant} bb.camtok{j}", t[f"bb.camtok{j}"], cam[:, :, 0])


def check_cameras(variant, w, t, prefix="", pre="model."):
    S = t[prefix + "pose_enc"].shape[1]
    H, W = t[prefix + "depth"].shape[-2:]
    x = t[prefix + "bb.camtok3"][0]
    relu = lambda v: np.maximum(v, 0)  # noqa: E731
    c = pre + "cam_dec."
    h = relu(x @ w[c + "backbone.0.weight"].T + w[c + "backbone.0.bias"])
    h = relu(h @ w[c + "backbone.2.weight"].T + w[c + "backbone.2.bias"])
    enc = np.concatenate([h @ w[c + "fc_t.weight"].T + w[c + "fc_t.bias"],
                          h @ w[c + "fc_qvec.weight"].T + w[c + "fc_qvec.bias"],
                          relu(h @ w[c + "fc_fov.0.weight"].T + w[c + "fc_fov.0.bias"])], -1)
    check(f"{variant} {prefix}pose_enc", t[prefix + "pose_enc"][0], enc)
    for s in range(S):
        e = t[prefix + "pose_enc"][0, s]
        R = quat_to_mat(e[3:7])
        w2c = np.concatenate([R.T, -R.T @ e[:3, None]], 1)
        K = np.array([[W / 2 / np.tan(e[8] / 2), 0, W / 2], [0, H / 2 / np.tan(e[7] / 2), H / 2], [0, 0, 1]])
        check(f"{variant} {prefix}extrinsics[{s}] from pose_enc", t[prefix + "extrinsics"][0, s], w2c)
        check(f"{variant} {prefix}intrinsics[{s}] from pose_enc", t[prefix + "intrinsics"][0, s], K, 1e-5)


def check_world_points(t):
    depth, K, E = t["depth"][0], t["intrinsics"][0], t["extrinsics"][0]
    S, H, W = depth.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H), indexing="xy")
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)
    for s in range(S):
        cam = pix @ np.linalg.inv(K[s]).T * depth[s][..., None]
        R, tr = E[s][:, :3], E[s][:, 3]
        world = (cam - tr) @ R  # inv(w2c) applied: R^T (X - t)
        check(f"anyview world_points[{s}]", t["world_points"][s], world, 1e-5)


def check_gaussians(t):
    p = "gs_small."
    raw, depth = t[p + "gs.raw"][0], t[p + "depth"][0]
    S, H, W, _ = raw.shape
    means = t[p + "gs.means"][0].reshape(S, H, W, 3)
    for s in range(S):
        E = np.vstack([t[p + "extrinsics"][0, s], [0, 0, 0, 1]])
        c2w = np.linalg.inv(E)
        Kn = t[p + "intrinsics"][0, s].copy()
        Kn[0] /= W
        Kn[1] /= H
        r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
        x = (c + 0.5) / W + raw[s, ..., 0] / W
        y = (r + 0.5) / H + raw[s, ..., 1] / H
        d = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(Kn).T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        want = c2w[:3, 3] + (d @ c2w[:3, :3].T) * (depth[s] + raw[s, ..., 36])[..., None]
        check(f"anyview gs_small.gs.means view {s} (unit dir x z-depth)", means[s], want, 1e-5)
    check("anyview gs_small.gs.opacities = raw_conf", t[p + "gs.opacities"][0], t[p + "gs.raw_conf"][0].reshape(-1))


def check_conditioning(t):
    E = t["cond.extrinsics_in"]
    norm = E @ np.linalg.inv(E[0])
    c2w = np.linalg.inv(norm)
    # torch.median of an even count returns the lower middle value, not the mean of the two.
    dists = np.sort(np.linalg.norm(c2w[:, :3, 3], axis=-1))
    med = max(float(dists[(len(dists) - 1) // 2]), 0.1)
    norm[:, :3, 3] /= med
    check("anyview cond.extrinsics_norm (E E0^-1, t / lower-median centre distance)", t["cond.extrinsics_norm"][0],
          norm, 1e-5)
    check("anyview cond.aligned_extrinsics = input", t["cond.aligned_extrinsics"], E[:, :3])
    check("anyview cond.aligned_intrinsics = input", t["cond.aligned_intrinsics"], t["cond.intrinsics_in"])
    check("anyview cond.aligned_depth = depth / s", t["cond.aligned_depth"],
          t["cond.depth"][0] / t["cond.align_scale"][0])


def check_nested(t):
    K = t["anyview.intrinsics"][0]
    f = (K[:, 0, 0] + K[:, 1, 1]) / 2
    check("nested metric.depth_scaled", t["metric.depth_scaled"][0], t["metric.depth"][0] * f[:, None, None] / 300)
    s = float(t["scale_factor"][0])
    ns = t["metric.sky"] < 0.3
    check("nested depth (non-sky) = anyview.depth * s", t["depth"][ns], t["anyview.depth"][ns] * s)
    check("nested extrinsics t = anyview t * s", t["extrinsics"][..., 3], t["anyview.extrinsics"][..., 3] * s)
    sky_val = np.unique(t["depth"][~ns])
    assert len(sky_val) == 1 and (t["depth_conf"][~ns] == 1).all(), sky_val
    print(f"ok   nested sky pixels: {int((~ns).sum())} set to {sky_val[0]:.5g}, conf 1")


def main():
    w, t = load("anyview")
    check_backbone("anyview", w, t, heads=2, cat_token=True)
    check_cameras("anyview", w, t)
    check_cameras("anyview", w, t, prefix="gs_small.")
    check_world_points(t)
    check_gaussians(t)
    check_conditioning(t)
    w, t = load("swiglu")
    check_backbone("swiglu", w, t, heads=1, cat_token=True)
    check_cameras("swiglu", w, t)
    w, t = load("metric")
    check_backbone("metric", w, t, heads=1, cat_token=False)
    ns = t["sky"] < 0.3
    check("metric depth (non-sky) = depth_before_sky_fill", t["depth"][ns], t["depth_before_sky_fill"][ns])
    w, t = load("nested")
    check_cameras("nested", w, t, prefix="anyview.", pre="model.da3.")
    check_nested(t)
    if FAILURES:
        print("FAILED:", FAILURES)
        sys.exit(1)
    print("all checks passed")


if __name__ == "__main__":
    main()
