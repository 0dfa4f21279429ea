#!/usr/bin/env python3
"""Make the Depth Anything 3 parity fixtures (fixtures/da3/) from the reference package.

Run with the reference venv outside the repo (depth-anything-3 0.1.1, torch CPU, e3nn, evo, scikit-image 0.26.0):

    python scripts/make_da3_fixtures.py            # writes fixtures/da3/

Tiny models of every structural variant are built through the package's own preset/registry system
(da3_tiny_presets.py), given seeded random weights, run in pure fp32 by calling the network's forward
directly, and saved with `save_pretrained` (HF layout). The tensors seen on the way are written to
trace.safetensors (key names: fixtures/da3/README.md). Deterministic: two runs give identical files.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile

import numpy as np
from reference_env import require_pinned_torch

require_pinned_torch()  # before the first torch import: names the pin instead of an import error

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import da3_tiny_presets as presets  # noqa: E402
from da3_fixture_readme import write_readme  # noqa: E402
from da3_trace import Tracer, put, record_randperm  # noqa: E402

presets.install_sized_dinov2()

import cv2  # noqa: E402
import skimage  # noqa: E402
from addict import Dict  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

from depth_anything_3.api import DepthAnything3  # noqa: E402
from depth_anything_3.model.da3 import DepthAnything3Net  # noqa: E402
from depth_anything_3.utils.alignment import apply_metric_scaling  # noqa: E402
from depth_anything_3.utils.export.glb import _depths_to_world_points_with_colors  # noqa: E402
from depth_anything_3.utils.io.input_processor import InputProcessor  # noqa: E402
from depth_anything_3.utils.pose_align import align_poses_umeyama  # noqa: E402
from depth_anything_3.utils.ray_utils import get_extrinsic_from_camray  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHOTO_DIR = os.path.join(os.path.dirname(skimage.__file__), "data")

# Crops (x, y, w, h) of the Middlebury motorcycle pair (741x500), all 5:4 so that process_res=70 gives 70x56.
CROPS = [
    ("motorcycle_left.png", (60, 40, 350, 280)),
    ("motorcycle_right.png", (300, 150, 400, 320)),
    ("motorcycle_left.png", (330, 200, 300, 240)),
    ("motorcycle_right.png", (20, 10, 450, 360)),
]


# ------------------------------------------------------------------------------------------------------------
# Inputs
# ------------------------------------------------------------------------------------------------------------

def photo_views(indices, process_res: int) -> torch.Tensor:
    """Crops of the photos through the reference InputProcessor (upper_bound_resize) -> [1, S, 3, H, W]."""
    crops = []
    for i in indices:
        name, (x, y, w, h) = CROPS[i]
        bgr = cv2.imread(os.path.join(PHOTO_DIR, name), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(os.path.join(PHOTO_DIR, name))
        crops.append(np.ascontiguousarray(bgr[y:y + h, x:x + w, ::-1]))
    imgs, _, _ = InputProcessor()(crops, None, None, process_res, "upper_bound_resize", sequential=True,
                                  print_progress=False)
    return imgs[None].float()


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rig_c2w(n: int, spread: float = 1.0) -> np.ndarray:
    """A plausible rig: cameras on a gentle arc, slightly rotated towards the scene, [n, 4, 4] c2w (float64)."""
    out = np.tile(np.eye(4), (n, 1, 1))
    for s in range(n):
        a = (s - (n - 1) / 2) * 0.12 * spread
        out[s, :3, :3] = rot("y", -a) @ rot("x", 0.04 * (-1) ** s) @ rot("z", 0.02 * s)
        out[s, :3, 3] = [0.35 * (s - (n - 1) / 2) * spread, 0.04 * s, 0.06 * s]
    return out


def ndc_pixel_centres(h: int, w: int):
    """The solver's source points: x_j = -1 + (2j+1)/w, y_i = -1 + (2i+1)/h (float64 [h, w] each)."""
    xs = -1 + (2 * np.arange(w) + 1) / w
    ys = -1 + (2 * np.arange(h) + 1) / h
    return np.meshgrid(xs, ys, indexing="xy")


def camera_rays(c2w: np.ndarray, f_ndc, pp_ndc, h: int, w: int) -> np.ndarray:
    """Ray map (spec c.1): dir = R_c2w K^-1 [x, y, 1] at NDC pixel centres, origin = camera centre. [h, w, 6]."""
    x, y = ndc_pixel_centres(h, w)
    cam = np.stack([(x - pp_ndc[0]) / f_ndc[0], (y - pp_ndc[1]) / f_ndc[1], np.ones_like(x)], -1)
    dirs = cam @ c2w[:3, :3].T
    origin = np.broadcast_to(c2w[:3, 3], dirs.shape)
    return np.concatenate([dirs, origin], -1)


# ------------------------------------------------------------------------------------------------------------
# Model building and weight calibration
# ------------------------------------------------------------------------------------------------------------

def build(name: str, cfg: dict, tmp: str, seed: int) -> DepthAnything3:
    presets.register(name, cfg, tmp)
    torch.manual_seed(seed)
    wrapper = DepthAnything3(model_name=name)
    gen = torch.Generator().manual_seed(seed)
    presets.reinit_weights(wrapper, gen)
    for net in nets_of(wrapper.model):
        if hasattr(net.head.scratch, "output_conv2_aux"):
            design_ray_branch(net, gen)
        if net.cam_dec is not None:
            # fov = relu(linear): keep it well inside (0, pi) so the focal lengths are sane.
            with torch.no_grad():
                net.cam_dec.fc_fov[0].weight.mul_(0.2)
                net.cam_dec.fc_fov[0].bias.copy_(torch.tensor([1.0, 1.1]))
    wrapper.eval()
    return wrapper


def nets_of(model):
    return [model.da3, model.da3_metric] if hasattr(model, "da3_metric") else [model]


def final_convs(net):
    """The last 1x1 convs of every output branch: (module, kind)."""
    sc = net.head.scratch
    out = [(sc.output_conv2[-1], "main")]
    if hasattr(sc, "output_conv2_aux"):
        out.append((sc.output_conv2_aux[-1][-1], "ray"))
    if hasattr(sc, "sky_output_conv2"):
        out.append((sc.sky_output_conv2[-1], "sky"))
    if net.gs_head is not None:
        out.append((net.gs_head.scratch.output_conv2[-1], "gs"))
    return out


RAY_TARGET_C2W = np.eye(4)
RAY_TARGET_C2W[:3, :3] = rot("y", 0.1) @ rot("x", 0.05)
RAY_TARGET_C2W[:3, 3] = [0.1, -0.05, 0.02]
RAY_TARGET_F_NDC = (1.7, 2.1)


def design_ray_branch(net, gen: torch.Generator):
    """Make the DualDPT ray branch position-aware, so its ray map is a well-conditioned camera.

    With random weights the UV embedding drowns in the fused features and the predicted rays barely depend on
    the pixel, which makes the ray->pose homography ill-conditioned (and parity meaningless). So: shrink the
    fused aux features, route sin(u), sin(v) of the UV embedding through +/- channel pairs of the 3x3 conv
    (ReLU of a +/- pair keeps them linear), and keep the other channels at +/-1 so the LayerNorm scale stays
    nearly constant. The last 1x1 conv is then fitted to a known camera by calibrate().
    """
    sc = net.head.scratch
    with torch.no_grad():
        last = sc.output_conv1_aux[-1][-1]
        last.weight.mul_(0.002)
        last.bias.mul_(0.002)
        conv = sc.output_conv2_aux[-1][0]
        c_in, c_out = conv.in_channels, conv.out_channels
        conv.weight.copy_(0.02 / (9 * c_in) ** 0.5 * torch.randn(conv.weight.shape, generator=gen))
        # position_grid_to_embed's channel layout: [sin(u w_k), cos(u w_k), sin(v w_k), cos(v w_k)], c_in/4 each.
        routed = [0, 1, c_in // 2, c_in // 2 + 1]  # sin(u w_0), sin(u w_1), sin(v w_0), sin(v w_1)
        for k, ch in enumerate(routed):
            conv.weight[2 * k, ch, 1, 1] += 10.0
            conv.weight[2 * k + 1, ch, 1, 1] -= 10.0
        bias = torch.ones(c_out)
        bias[1::2] = -1.0
        bias[:2 * len(routed)] = 0.0
        conv.bias.copy_(bias + 0.02 * torch.randn(c_out, generator=gen))


def calibrate(net, x: torch.Tensor, fit_rays: bool):
    """Set the last 1x1 convs so the outputs have sensible ranges (random weights give arbitrary logits).

    Main/sky/GS/conf logits are affinely normalised per channel. The ray channels are fitted by least squares
    to the ray map of a known camera (RAY_TARGET_*), see design_ray_branch.
    """
    feats = {}
    handles = [m.register_forward_pre_hook(lambda m, inp: feats.__setitem__(m, inp[0].detach().clone()))
               for m, _ in final_convs(net)]
    with torch.no_grad():
        net(x, export_feat_layers=[], infer_gs=net.gs_head is not None)
    for h in handles:
        h.remove()
    with torch.no_grad():
        for conv, kind in final_convs(net):
            f = feats[conv].permute(0, 2, 3, 1).reshape(-1, conv.in_channels).double()
            wt = conv.weight[:, :, 0, 0].double()
            b = conv.bias.double()
            out = f @ wt.T + b
            mean, std = out.mean(0), out.std(0).clamp_min(1e-6)
            n = conv.out_channels
            t_mean, t_std = torch.zeros(n, dtype=torch.float64), torch.full((n,), 0.5, dtype=torch.float64)
            if kind == "main":
                t_mean[0] = 0.3  # log depth
            elif kind == "sky":
                t_mean[0], t_std[0] = 0.2, 0.4  # sky = relu(.), thresholds 0.3 / 0.5
            elif kind == "gs":
                t_std[36], t_std[37] = 0.05, 1.0  # depth offset small; opacity logit spread
            new_w = wt * (t_std / std)[:, None]
            new_b = (b - mean) * t_std / std + t_mean
            if kind == "ray" and fit_rays:
                S, _, h, w = feats[conv].shape
                target = camera_rays(RAY_TARGET_C2W, RAY_TARGET_F_NDC, (0.0, 0.0), h, w)
                target = torch.from_numpy(np.broadcast_to(target, (S, h, w, 6)).reshape(-1, 6).copy())
                design = torch.cat([f, torch.ones(len(f), 1, dtype=torch.float64)], 1)
                ridge = 1e-3 * torch.eye(design.shape[1], dtype=torch.float64)
                sol = torch.linalg.solve(design.T @ design + ridge, design.T @ target)
                new_w[:6], new_b[:6] = sol[:-1].T, sol[-1]
            conv.weight.copy_(new_w.float()[:, :, None, None])
            conv.bias.copy_(new_b.float())


def shift_sky_threshold_margin(net, x):
    """Nudge the sky bias so no pixel sits near the 0.3 sky threshold (a hard decision in the reference)."""
    conv = net.head.scratch.sky_output_conv2[-1]
    best = None
    for delta in np.linspace(-0.05, 0.05, 41):
        with torch.no_grad():
            conv.bias.add_(float(delta))
            sky = net(x, export_feat_layers=[]).sky
            conv.bias.sub_(float(delta))
        margin = float((sky - 0.3).abs().min())
        frac = float((sky >= 0.3).float().mean())
        if 0.15 < frac < 0.6 and (best is None or margin > best[0]):
            best = (margin, float(delta), frac)
    if best is None:
        raise RuntimeError("no sky bias gives a usable sky fraction")
    with torch.no_grad():
        conv.bias.add_(best[1])
    return best


def balance_scores(cls: torch.Tensor) -> torch.Tensor:
    """saddle_balanced scores (lower = chosen), recomputed to measure how clear the choice is."""
    c = cls[0] / cls[0].norm(dim=-1, keepdim=True)
    S = c.shape[0]
    sim = (c @ c.T - torch.eye(S)).sum(-1) / (S - 1)
    nrm = cls[0].norm(dim=-1)
    var = c.var(dim=-1)

    def mm(v):
        return (v - v.min()) / (v.max() - v.min() + 1e-8)
    return (mm(sim) - 0.5).abs() + (mm(nrm) - 0.5).abs() + (mm(var) - 0.5).abs()


def save_model(wrapper: DepthAnything3, model_name: str, cfg: dict, out_dir: str, f16: bool):
    """save_pretrained (HF layout), then write the config.json form with the explicit preset."""
    os.makedirs(out_dir, exist_ok=True)
    params = list(wrapper.parameters())
    if f16:
        with torch.no_grad():
            for p in params:
                p.data = p.data.half()
    wrapper.save_pretrained(out_dir)
    canonicalize_safetensors(os.path.join(out_dir, "model.safetensors"))
    card = os.path.join(out_dir, "README.md")  # the mixin's generated model card: not part of the fixture
    if os.path.exists(card):
        os.remove(card)
    if f16:
        with torch.no_grad():
            for p in params:
                p.data = p.data.float()
    with open(os.path.join(out_dir, "config.json.tmp"), "w") as fh:
        json.dump({"model_name": model_name, "config": cfg}, fh, indent=2)
        fh.write("\n")
    os.replace(os.path.join(out_dir, "config.json.tmp"), os.path.join(out_dir, "config.json"))


def canonicalize_safetensors(path: str):
    """Sort the header's `__metadata__` entries (safetensors writes them in hash-map order, which varies from
    run to run) so the file is byte-identical between runs. Tensor entries and data are untouched."""
    with open(path, "rb") as fh:
        n = int.from_bytes(fh.read(8), "little")
        header = json.loads(fh.read(n))
        data = fh.read()
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # the format pads the header with spaces to a multiple of 8
    with open(path + ".tmp", "wb") as fh:
        fh.write(len(raw).to_bytes(8, "little") + raw + data)
    os.replace(path + ".tmp", path)


def check_reload(model_name: str, out_dir: str, wrapper: DepthAnything3):
    """The saved files load back through from_pretrained with bit-identical parameters."""
    reloaded = DepthAnything3.from_pretrained(out_dir)
    a = {k: v.float() for k, v in wrapper.state_dict().items()}
    b = {k: v.float() for k, v in reloaded.state_dict().items()}
    assert a.keys() == b.keys()
    for k in a:
        if not torch.equal(a[k], b[k]):
            raise AssertionError(f"{model_name}: {k} differs after reload")


def key_shape_of(key: str) -> str:
    """A key with block indices and FFN flavour folded, to compare a tiny model's keys with a real preset's."""
    key = re.sub(r"\.(blocks|trunk)\.\d+\.", r".\1.N.", key)
    return re.sub(r"\.mlp\.(fc1|fc2|w12|w3)\.", ".mlp.FFN.", key)


def check_keys_like_real(model_dir: str, real: str, drop_prefixes=()):
    """The saved tiny file has exactly the key structure of the real preset (aliases dropped, as on the hub)."""
    listing = os.path.join(REPO, "fixtures", "da3_keys", f"keys_{real}.txt")
    if not os.path.exists(listing):
        print(f"note: {listing} missing, key check skipped")
        return
    real_keys = [line.split("\t")[0] for line in open(listing) if line.strip()]
    # safetensors stores the LN shared by the 4 aux output heads once, under output_conv2_aux.0.2.
    real_keys = [k for k in real_keys if not re.search(r"output_conv2_aux\.[123]\.2\.", k)]
    real_keys = [k for k in real_keys if not any(k.startswith(p) for p in drop_prefixes)]
    tiny_keys = load_file(os.path.join(model_dir, "model.safetensors")).keys()
    a, b = {key_shape_of(k) for k in tiny_keys}, {key_shape_of(k) for k in real_keys}
    if a != b:
        raise AssertionError(f"{model_dir} vs {real}: only tiny {sorted(a - b)[:5]}, only real {sorted(b - a)[:5]}")


def save_trace(rec: dict, path: str):
    tensors = {k: (v if v.dtype in (torch.int64, torch.uint8) else v.float()).contiguous() for k, v in rec.items()}
    for k, v in tensors.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise ValueError(f"{path}: {k} is not finite")
    save_file(tensors, path + ".tmp", metadata={"generator": "scripts/make_da3_fixtures.py"})
    os.replace(path + ".tmp", path)


def record_outputs(rec: dict, out, prefix: str = ""):
    for k in ("depth", "depth_conf", "extrinsics", "intrinsics"):
        if k in out:
            put(rec, prefix + k, out[k])


def record_gaussians(rec: dict, g, prefix: str):
    for k in ("means", "scales", "rotations", "harmonics", "opacities"):
        put(rec, f"{prefix}gs.{k}", getattr(g, k))


def world_points(out) -> torch.Tensor:
    depth = out.depth[0].numpy()
    S, H, W = depth.shape
    pts, _ = _depths_to_world_points_with_colors(
        depth, out.intrinsics[0].numpy(), out.extrinsics[0].numpy(), np.zeros((S, H, W, 3), np.uint8), None, 0.0)
    if pts.shape[0] != S * H * W:
        raise RuntimeError("exporter dropped points (non-positive depth?)")
    return torch.from_numpy(pts.reshape(S, H, W, 3))


# ------------------------------------------------------------------------------------------------------------
# Variants
# ------------------------------------------------------------------------------------------------------------

def make_anyview(tmp, out_root, seed, log):
    name = "da3-tiny-anyview"
    cfg = presets.anyview_preset()
    x = photo_views([0, 1, 2, 3], 70)
    S = x.shape[1]
    for attempt in range(50):
        wrapper = build(name, cfg, tmp, seed + attempt)
        net = wrapper.model
        calibrate(net, x, True)
        presets.round_params_to_f16(wrapper)
        rec = {}
        with torch.no_grad(), Tracer(net, rec, blocks=False, feats=False, head=False, raw=False):
            net(x, export_feat_layers=[])
        scores = balance_scores(rec["bb.cls_for_select"])
        order = torch.argsort(scores)
        gap = float(scores[order[1]] - scores[order[0]])
        if int(order[0]) != 0 and gap > 0.1:
            break
    else:
        raise RuntimeError("no seed gives a non-zero reference view")
    log[name] = {"seed": seed + attempt, "ref_view": int(order[0]), "balance_scores": scores.tolist(),
                 "balance_gap": gap}

    rec = {}
    put(rec, "input.images", x)
    with torch.no_grad():
        with Tracer(net, rec):
            out = net(x, export_feat_layers=[])
        record_outputs(rec, out)
        put(rec, "world_points", world_points(out))

        # Ray -> pose path (use_ray_pose=True), with the RANSAC index table recorded.
        with record_randperm(rec, "raypose."):
            rp = net(x, export_feat_layers=[], use_ray_pose=True)
        put(rec, "raypose.extrinsics", rp.extrinsics)
        put(rec, "raypose.intrinsics", rp.intrinsics)

        # Camera-conditioned run: the API's extrinsics normalisation, the net in fp32, the API's alignment.
        c2w_in = rig_c2w(S, spread=1.3)
        world = np.eye(4)
        world[:3, :3] = rot("y", 0.3) @ rot("x", -0.2)
        world[:3, 3] = [1.0, -0.5, 2.0]
        c2w_in = world @ c2w_in
        c2w_in[:, :3, 3] *= 2.5
        ext_in = torch.from_numpy(np.linalg.inv(c2w_in)).float()
        K_in = torch.tensor([[[58.0 + s, 0, 35.5 - 0.5 * s], [0, 57.0 + s, 27.5 + 0.3 * s], [0, 0, 1]]
                             for s in range(S)])
        ext_norm = wrapper._normalize_extrinsics(ext_in[None].clone())
        put(rec, "cond.extrinsics_in", ext_in)
        put(rec, "cond.intrinsics_in", K_in)
        put(rec, "cond.extrinsics_norm", ext_norm)
        with Tracer(net, rec, "cond.", blocks=False, feats=False, head=False, raw=False):
            cond = net(x, ext_norm, K_in[None], export_feat_layers=[])
        record_outputs(rec, cond, "cond.")
        pred = wrapper._convert_to_prediction(cond)
        _, _, scale = align_poses_umeyama(pred.extrinsics, ext_in.numpy())
        pred = wrapper._align_to_input_extrinsics_intrinsics(ext_in, K_in, pred, True)
        put(rec, "cond.align_scale", torch.tensor([scale], dtype=torch.float32))
        put(rec, "cond.aligned_extrinsics", torch.from_numpy(np.asarray(pred.extrinsics)))
        put(rec, "cond.aligned_intrinsics", torch.from_numpy(np.asarray(pred.intrinsics)))
        put(rec, "cond.aligned_depth", torch.from_numpy(np.asarray(pred.depth)))

        # Gaussian branch on a smaller input (full size would not fit the fixture budget).
        xg = photo_views([0, 2], 42)
        put(rec, "gs_small.input.images", xg)
        with Tracer(net, rec, "gs_small.", blocks=False, head=False, raw=False):
            og = net(xg, export_feat_layers=[], infer_gs=True)
        record_outputs(rec, og, "gs_small.")
        record_gaussians(rec, og.gaussians, "gs_small.")
    d = os.path.join(out_root, "anyview")
    save_model(wrapper, name, cfg, d, f16=True)
    check_reload(name, d, wrapper)
    check_keys_like_real(d, "da3-giant")
    save_trace(rec, os.path.join(d, "trace.safetensors"))
    log[name]["depth_range"] = [float(out.depth.min()), float(out.depth.max())]
    log[name]["refview"] = {k: int(v) for k, v in rec.items() if k.startswith("refview.")}


def make_swiglu(tmp, out_root, seed, log):
    name = "da3-tiny-swiglu"
    cfg = presets.anyview_preset(D=64, heads=1, depth=4, ffn="swiglufused", out_layers=(0, 1, 2, 3), gs=False,
                                 features=16, out_channels=(8, 16, 32, 32))
    x = photo_views([0, 1, 2, 3], 70)
    wrapper = build(name, cfg, tmp, seed)
    net = wrapper.model
    calibrate(net, x, True)
    rec = {}
    put(rec, "input.images", x)
    with torch.no_grad():
        with Tracer(net, rec):
            out = net(x, export_feat_layers=[])
        record_outputs(rec, out)
    d = os.path.join(out_root, "swiglu")
    save_model(wrapper, name, cfg, d, f16=False)
    check_reload(name, d, wrapper)
    check_keys_like_real(d, "da3-giant", ("model.gs_head.",))
    save_trace(rec, os.path.join(d, "trace.safetensors"))
    log[name] = {"seed": seed, "ref_view": int(rec["bb.ref_view"][0]),
                 "depth_range": [float(out.depth.min()), float(out.depth.max())]}


def make_metric(tmp, out_root, seed, log):
    name = "da3-tiny-metric"
    cfg = presets.metric_preset(features=16, out_channels=(8, 16, 32, 32))
    x = photo_views([1, 3], 70)
    wrapper = build(name, cfg, tmp, seed)
    net = wrapper.model
    calibrate(net, x, False)
    margin, delta, frac = shift_sky_threshold_margin(net, x)
    rec = {}
    put(rec, "input.images", x)
    with torch.no_grad():
        with Tracer(net, rec):
            out = net(x, export_feat_layers=[])
        record_outputs(rec, out)
    d = os.path.join(out_root, "metric")
    save_model(wrapper, name, cfg, d, f16=False)
    check_reload(name, d, wrapper)
    check_keys_like_real(d, "da3metric-large")
    save_trace(rec, os.path.join(d, "trace.safetensors"))
    log[name] = {"seed": seed, "sky_margin": margin, "sky_fraction": frac,
                 "depth_range": [float(out.depth.min()), float(out.depth.max())]}


def make_nested(tmp, out_root, seed, log):
    name = "da3-tiny-nested"
    # The real nested preset's any-view part is da3-giant, so: SwiGLU (name vitg); GS branch left out here.
    anyview = presets.anyview_preset(D=64, heads=1, depth=4, ffn="swiglufused", out_layers=(0, 1, 2, 3),
                                     gs=False, features=16, out_channels=(8, 16, 32, 32))
    metric = presets.metric_preset(features=16, out_channels=(8, 16, 32, 32))
    cfg = presets.nested_preset(anyview, metric)
    x = photo_views([3, 0, 1], 70)
    wrapper = build(name, cfg, tmp, seed)
    model = wrapper.model
    calibrate(model.da3, x, True)
    calibrate(model.da3_metric, x, False)
    margin, delta, frac = shift_sky_threshold_margin(model.da3_metric, x)
    rec = {}
    put(rec, "input.images", x)
    with torch.no_grad():
        with Tracer(model.da3, rec, "anyview.", blocks=False, head=False, raw=False), \
                Tracer(model.da3_metric, rec, "metric.", blocks=False, head=False):
            h1 = model.da3.register_forward_hook(lambda _m, _i, o: record_outputs(rec, o, "anyview."))
            h2 = model.da3_metric.register_forward_hook(lambda _m, _i, o: put(rec, "metric.depth", o.depth))
            out = model(x, export_feat_layers=[])
            h1.remove()
            h2.remove()
        put(rec, "metric.depth_scaled", apply_metric_scaling(rec["metric.depth"], rec["anyview.intrinsics"]))
        record_outputs(rec, out)
        put(rec, "scale_factor", torch.tensor([out.scale_factor], dtype=torch.float32))
    d = os.path.join(out_root, "nested")
    save_model(wrapper, name, cfg, d, f16=False)
    check_reload(name, d, wrapper)
    check_keys_like_real(d, "da3nested-giant-large", ("model.da3.gs_head.",))
    save_trace(rec, os.path.join(d, "trace.safetensors"))
    log[name] = {"seed": seed, "sky_margin": margin, "sky_fraction": frac, "scale_factor": out.scale_factor,
                 "ref_view": int(rec["anyview.bb.ref_view"][0])}


def make_raypose_synthetic(out_root, seed, log):
    """A ray map of 3 known cameras through the reference solver (get_extrinsic_from_camray)."""
    h, w = 64, 80
    H, W = h // 8 * 14, w // 8 * 14
    rng = np.random.default_rng(seed)
    c2w = rig_c2w(3, spread=1.5)
    c2w[1, :3, :3] = rot("y", 0.25) @ rot("x", -0.1) @ c2w[1, :3, :3]
    f_ndc = np.array([[1.6, 2.0], [1.3, 1.6], [2.0, 2.4]])
    pp_ndc = np.array([[0.0, 0.0], [0.0, 0.0], [0.03, -0.02]])  # view 2: off-centre (solver is approximate)
    rays = np.stack([camera_rays(c2w[s], f_ndc[s], pp_ndc[s], h, w) for s in range(3)])
    # A few gross outliers so RANSAC hypotheses differ.
    outliers = rng.random((3, h, w)) < 0.04
    n_out = int(outliers.sum())
    jump = rng.normal(0, 1, (n_out, 2))
    jump *= (1.0 + rng.random((n_out, 1))) / np.linalg.norm(jump, axis=1, keepdims=True)  # |jump| in [1, 2]
    rays[..., 0:2][outliers] += jump * rays[..., 2:3][outliers]
    u, v = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h), indexing="xy")
    conf = np.stack([1.5 + np.sin(3 * u + s) * np.cos(2 * v) + 0.3 * rng.random((h, w)) for s in range(3)])
    ray = torch.from_numpy(rays[None]).float()
    ray_conf = torch.from_numpy(conf[None]).float()

    rec = {}
    put(rec, "ray", ray)
    put(rec, "ray_conf", ray_conf)
    put(rec, "outlier_mask", torch.from_numpy(outliers[None].astype(np.uint8)))
    put(rec, "image_hw", torch.tensor([H, W], dtype=torch.int64))
    put(rec, "gt.c2w", torch.from_numpy(c2w).float())
    put(rec, "gt.extrinsics", torch.from_numpy(np.linalg.inv(c2w)[:, :3]).float())
    put(rec, "gt.focal_ndc", torch.from_numpy(f_ndc).float())
    put(rec, "gt.pp_ndc", torch.from_numpy(pp_ndc).float())
    K = np.zeros((3, 3, 3))
    K[:, 0, 0], K[:, 1, 1] = f_ndc[:, 0] * W / 2, f_ndc[:, 1] * H / 2
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (pp_ndc[:, 0] + 1) * W / 2, (pp_ndc[:, 1] + 1) * H / 2, 1
    put(rec, "gt.intrinsics", torch.from_numpy(K).float())

    state = torch.get_rng_state()
    with record_randperm(rec, ""):
        c2w_pred, focal, pp = get_extrinsic_from_camray(ray.clone(), ray_conf.clone(), h, w)
    put(rec, "solver.c2w", c2w_pred)
    put(rec, "solver.R", c2w_pred[..., :3, :3])
    put(rec, "solver.t", c2w_pred[..., :3, 3])
    put(rec, "solver.focal", focal)
    put(rec, "solver.pp", pp)
    # What the network stores (same random table: same RNG state).
    torch.set_rng_state(state)
    stored = DepthAnything3Net._process_ray_pose_estimation(
        None, Dict(ray=ray.clone(), ray_conf=ray_conf.clone()), H, W)
    put(rec, "extrinsics", stored.extrinsics)
    put(rec, "intrinsics", stored.intrinsics)
    save_trace(rec, os.path.join(out_root, "raypose_synthetic.safetensors"))
    err_R = (c2w_pred[0, :2, :3, :3] - torch.from_numpy(c2w[:2, :3, :3]).float()).abs().max()
    err_f = (focal[0, :2] - torch.from_numpy(f_ndc[:2]).float()).abs().max()
    log["raypose_synthetic"] = {"max_abs_err_R_centred_views": float(err_R),
                                "max_abs_err_focal_centred_views": float(err_f),
                                "outliers": int(outliers.sum())}


def write_real_presets(out_root):
    """The real presets in the same config.json form, so a loader test can parse every one of them."""
    d = os.path.join(out_root, "presets")
    os.makedirs(d, exist_ok=True)
    from depth_anything_3.registry import MODEL_REGISTRY
    for name in sorted(MODEL_REGISTRY):
        if name.startswith("da3-tiny"):
            continue
        path = os.path.join(d, f"{name}.json")
        with open(path + ".tmp", "w") as fh:
            json.dump({"model_name": name, "config": presets.real_preset(name)}, fh, indent=2)
            fh.write("\n")
        os.replace(path + ".tmp", path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO, "fixtures", "da3"))
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.use_deterministic_algorithms(True)
    os.makedirs(args.out, exist_ok=True)
    log = {}
    write_real_presets(args.out)  # before the tiny presets are registered
    with tempfile.TemporaryDirectory() as tmp:
        make_anyview(tmp, args.out, args.seed, log)
        make_swiglu(tmp, args.out, args.seed + 100, log)
        make_metric(tmp, args.out, args.seed + 200, log)
        make_nested(tmp, args.out, args.seed + 300, log)
    make_raypose_synthetic(args.out, args.seed + 400, log)
    with open(os.path.join(args.out, "make_log.json.tmp"), "w") as fh:
        json.dump(log, fh, indent=2)
        fh.write("\n")
    os.replace(os.path.join(args.out, "make_log.json.tmp"), os.path.join(args.out, "make_log.json"))
    write_readme(args.out, log)
    print(json.dumps(log, indent=2))


if __name__ == "__main__":
    main()
