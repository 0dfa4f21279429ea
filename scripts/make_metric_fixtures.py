#!/usr/bin/env python3
"""Parity fixtures for the evaluation metrics (src/eval, checked by tests/metrics.rs).

    python scripts/make_metric_fixtures.py [--only images|poses] [--weights DIR] [--out fixtures/metrics]

Needs numpy<2, scipy, scikit-image (0.22 was used), Pillow, torch, lpips==0.1.4 and safetensors, in a venv
outside the repo (e.g. `python3 -m venv --system-site-packages VENV` over Debian's python3-torch / numpy /
scipy, then `VENV/bin/pip install "numpy<2" scikit-image==0.22.0 lpips==0.1.4 tqdm safetensors`).
`--only poses` needs numpy and safetensors only. DIR holds alex.safetensors / vgg.safetensors from
scripts/fetch_lpips_weights.sh (default: the lookup nodrift3r uses).

Images (`images/`): crops of the real photos in fixtures/examples (Middlebury Motorcycle) of several sizes,
square, non-square, odd, plus noisy and blurred copies, stored as PNG pairs `gt/<case>.png` and
`pred/<case>.png` and read back before measuring, so the oracle sees exactly the pixels the Rust side
loads (u8 / 255 in float64). `small/` holds pairs too small for LPIPS (SSIM's 11x11 minimum).
The oracle values in `image_metrics.json`:
  - PSNR: skimage.metrics.peak_signal_noise_ratio(gt, pred, data_range=1.0)
  - SSIM: skimage.metrics.structural_similarity(gt, pred, win_size=11, gaussian_weights=True,
    channel_axis=-1, data_range=1.0)  (sigma 1.5, truncate 3.5, reflect borders, sample covariance)
  - LPIPS: lpips.LPIPS(net=..., pretrained=True, pnet_rand=True) with the converted torchvision backbone
    loaded into its trunk (strict; the v0.1 heads are the package's own and are asserted equal), called
    as model(gt, pred, normalize=True) on [0,1] images; in float64 (`lpips_*`) and float32 (`lpips_*_f32`).

Poses (`poses.safetensors`, float64 w2c [N,4,4], OpenCV axes): seeded camera paths, predictions made by
perturbing them and moving them into another similarity frame. The expected values follow the codebases'
formulas (see shared/design/RENDERING_AND_FORMATS.md section 8):
  - `da3`: DA3 bench `compute_pose` (depth_anything_3/bench/utils.py): both sets aligned to their first
    camera, all pairs i<j (torch.combinations order), relative pose T_j @ inv(T_i), rotation error from
    pytorch3d-style quaternions arccos(1 - 2 clamp(1 - (q.q')^2, 1e-15)), translation angle
    acos(sqrt(1 - clamp(1 - (t^.t^')^2, 1e-15))) folded with min(e, |180 - e|), AUC by calculate_auc_np;
  - `vggt`: the same, but with the relative pose inv(T_i) @ T_j (vggt evaluation/test_co3d.py);
  - `fv`: YoNoSplat pose_evaluator "Method 1" + NoPoSplat compute_pose_error: pairs (0, i), c2w poses
    relative to view 0 (w2c_0 @ inv(w2c_i)), acos((tr(R^T R_gt) - 1) / 2) and the angle between the
    relative translations folded with min(e, 180 - e), per-view max, the scene mean, and pose_auc
    (trapezoid) over the per-view errors at 5/10/20;
  - accuracies over the `da3` pairs: RRA/RTA@{5,15,30} = fraction with error < tau (PoseDiffusion/VGGT
    style), RPA@{5,15,30} = fraction with max(rot, trans) <= tau (E-RayZer style);
  - ATE: evo-style Umeyama Sim(3) of the predicted camera centres onto the true ones, RMSE of the aligned
    centres (NaN where the alignment is degenerate).
Matrix products, traces, norms and dot products are written out as plain float loops in a fixed order (the
Rust side uses the same order), so even the ill-conditioned arccos near zero error matches bit for bit;
the transcendental functions, histogram, sort, searchsorted and trapz are numpy's.
"""
import argparse
import json
import math
import os

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------------------------------------------------
# images


def default_weights_dir():
    d = os.environ.get("NODRIFT3R_LPIPS_DIR")
    if d:
        return d
    x = os.environ.get("XDG_CACHE_HOME", "")
    base = x if x.startswith("/") else os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "nodrift3r", "lpips")


def load_example(name):
    from PIL import Image

    return np.asarray(Image.open(os.path.join(REPO, "fixtures", "examples", name)).convert("RGB"))  # [250, 370, 3]


def noisy(img, sigma, seed):
    rng = np.random.default_rng(seed)
    x = img.astype(np.float64) + rng.normal(0.0, sigma, img.shape)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def blurred(img, sigma):
    from scipy.ndimage import gaussian_filter

    x = gaussian_filter(img.astype(np.float64), sigma=(sigma, sigma, 0), mode="nearest")
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def image_cases():
    v0, v1, v2 = (load_example(f"view_{i}.jpg") for i in range(3))
    c = lambda img, y, x, h, w: np.ascontiguousarray(img[y:y + h, x:x + w])
    cases = [
        # (folder, name, gt, pred, description)
        ("images", "rect_96x128", c(v0, 40, 60, 96, 128), c(v1, 40, 60, 96, 128),
         "96x128 (H x W): view_0 vs view_1 (the stereo partner) at (y=40, x=60)"),
        ("images", "odd_75x113", c(v1, 101, 201, 75, 113), c(v2, 101, 201, 75, 113),
         "75x113: view_1 vs view_2 (a zoomed crop of the left view) at (y=101, x=201)"),
        ("images", "noisy_64x64", c(v2, 30, 150, 64, 64), noisy(c(v2, 30, 150, 64, 64), 8.0, 1),
         "64x64: view_2 at (y=30, x=150) vs itself plus Gaussian noise (sigma 8/255, re-quantised)"),
        ("images", "blur_81x57", c(v0, 150, 290, 81, 57), blurred(c(v0, 150, 290, 81, 57), 1.2),
         "81x57: view_0 at (y=150, x=290) vs a Gaussian blur of itself (sigma 1.2 px, re-quantised)"),
        ("images", "tall_120x33", c(v1, 70, 3, 120, 33), c(v0, 70, 3, 120, 33),
         "120x33: view_1 vs view_0 at (y=70, x=3); near AlexNet-LPIPS's 31 px minimum"),
        ("small", "min_11x11", c(v0, 200, 100, 11, 11), noisy(c(v0, 200, 100, 11, 11), 12.0, 2),
         "11x11 (SSIM's smallest size for an 11 window): view_0 at (y=200, x=100) vs a noisy copy"),
        ("small", "thin_11x19", c(v2, 5, 300, 11, 19), c(v1, 5, 300, 11, 19),
         "11x19: view_2 vs view_1 at (y=5, x=300)"),
    ]
    return cases


def lpips_model(net, weights_dir, dtype):
    import lpips
    import torch
    from safetensors.torch import load_file

    model = lpips.LPIPS(net=net, pretrained=True, pnet_rand=True, verbose=False)
    sd = load_file(os.path.join(weights_dir, f"{net}.safetensors"))
    for j in range(5):
        ours, theirs = sd[f"lin{j}.model.1.weight"], model.state_dict()[f"lin{j}.model.1.weight"]
        assert torch.equal(ours, theirs), f"{net} lin{j} differs from lpips==0.1.4's head"
    trunk = {k[len("net."):]: v for k, v in sd.items() if k.startswith("net.")}
    model.net.load_state_dict(trunk, strict=True)
    model.eval()
    return model.to(dtype)


def make_images(out, weights_dir):
    import skimage
    import torch
    from PIL import Image
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    models = {(net, dt): lpips_model(net, weights_dir, dt)
              for net in ["vgg", "alex"] for dt in [torch.float64, torch.float32]}
    results = {}
    for folder, name, gt, pred, desc in image_cases():
        for side, img in [("gt", gt), ("pred", pred)]:
            d = os.path.join(out, folder, side)
            os.makedirs(d, exist_ok=True)
            Image.fromarray(img).save(os.path.join(d, f"{name}.png"), optimize=True)
        # read back: measure exactly what was written
        g8 = np.asarray(Image.open(os.path.join(out, folder, "gt", f"{name}.png")).convert("RGB"))
        p8 = np.asarray(Image.open(os.path.join(out, folder, "pred", f"{name}.png")).convert("RGB"))
        assert np.array_equal(g8, gt) and np.array_equal(p8, pred)
        g, p = g8.astype(np.float64) / 255.0, p8.astype(np.float64) / 255.0
        r = {
            "folder": folder,
            "height": int(g.shape[0]),
            "width": int(g.shape[1]),
            "description": desc,
            "psnr": float(peak_signal_noise_ratio(g, p, data_range=1.0)),
            "ssim": float(structural_similarity(g, p, win_size=11, gaussian_weights=True, channel_axis=-1,
                                                data_range=1.0)),
        }
        if folder == "images":
            for (net, dt), m in models.items():
                a = torch.from_numpy(g8.transpose(2, 0, 1).copy())[None].to(dt) / 255.0
                b = torch.from_numpy(p8.transpose(2, 0, 1).copy())[None].to(dt) / 255.0
                with torch.no_grad():
                    d = float(m(a, b, normalize=True).reshape(-1)[0])
                r[f"lpips_{net}" + ("_f32" if dt == torch.float32 else "")] = d
        results[name] = r
        print(name, {k: v for k, v in r.items() if k != "description"})
    meta = {
        "made_by": "scripts/make_metric_fixtures.py",
        "oracle": f"scikit-image=={skimage.__version__} numpy=={np.__version__} torch=={torch.__version__} "
                  f"lpips==0.1.4",
        "cases": results,
    }
    with open(os.path.join(out, "image_metrics.json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")


# ---------------------------------------------------------------------------------------------------------
# poses: plain-float helpers in a fixed order (mirrored by src/eval/pose_metrics.rs)


def top34(m):
    """4x4 with the bottom row forced to (0, 0, 0, 1), as nested lists of Python floats."""
    m = [[float(m[r][c]) for c in range(4)] for r in range(3)]
    return m + [[0.0, 0.0, 0.0, 1.0]]


def mul4(a, b):
    out = []
    for r in range(4):
        row = []
        for c in range(4):
            s = 0.0
            for k in range(4):
                s += a[r][k] * b[k][c]
            row.append(s)
        out.append(row)
    return out


def inv_se3(m):
    """closed_form_inverse_se3: [R^T | -(R^T t)], bottom row (0, 0, 0, 1)."""
    out = [[m[c][r] for c in range(3)] + [0.0] for r in range(3)] + [[0.0, 0.0, 0.0, 1.0]]
    for r in range(3):
        s = 0.0
        for k in range(3):
            s += m[k][r] * m[k][3]
        out[r][3] = -s
    return out


def dot3(a, b):
    s = 0.0
    for k in range(3):
        s += a[k] * b[k]
    return s


def norm3(a):
    return math.sqrt(dot3(a, a))


def mat_to_quat(m):
    """pytorch3d / DA3 mat_to_quat, (x, y, z, w) with w >= 0 (as src/geometry/rotation.rs)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (m[0][:3], m[1][:3], m[2][:3])
    sp = lambda v: math.sqrt(v) if v > 0.0 else 0.0
    q_abs = [sp(1.0 + m00 + m11 + m22), sp(1.0 + m00 - m11 - m22), sp(1.0 - m00 + m11 - m22),
             sp(1.0 - m00 - m11 + m22)]
    rijk = [
        [q_abs[0] * q_abs[0], m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, q_abs[1] * q_abs[1], m10 + m01, m02 + m20],
        [m02 - m20, m10 + m01, q_abs[2] * q_abs[2], m12 + m21],
        [m10 - m01, m20 + m02, m21 + m12, q_abs[3] * q_abs[3]],
    ]
    best = 0
    for c in range(1, 4):
        if q_abs[c] > q_abs[best]:
            best = c
    den = 2.0 * max(q_abs[best], 0.1)
    r, i, j, k = (v / den for v in rijk[best])
    q = [i, j, k, r]
    return [-v for v in q] if q[3] < 0.0 else q


def rotation_angle_deg(r_gt, r_pred, eps=1e-15):
    qp, qg = mat_to_quat(r_pred), mat_to_quat(r_gt)
    d = 0.0
    for k in range(4):
        d += qp[k] * qg[k]
    loss = max(1.0 - d * d, eps)
    return float(np.arccos(1.0 - 2.0 * loss)) * 180.0 / math.pi


def translation_angle_deg(t_gt, t, eps=1e-15, default_err=1e6):
    nt, ng = norm3(t), norm3(t_gt)
    a = [v / (nt + eps) for v in t]
    b = [v / (ng + eps) for v in t_gt]
    d = dot3(a, b)
    loss = max(1.0 - d * d, eps)
    err = float(np.arccos(np.sqrt(1.0 - loss)))
    if not math.isfinite(err):
        err = default_err
    deg = err * 180.0 / math.pi
    return min(deg, abs(180.0 - deg))


def all_pair_errors(pred, gt, convention):
    def align(poses):
        first_inv = inv_se3(poses[0])
        return [mul4(p, first_inv) for p in poses]

    pred, gt = align(pred), align(gt)
    n = len(pred)
    rot, trans = [], []
    for i in range(n):
        for j in range(i + 1, n):
            if convention == "da3":
                rg, rp = mul4(gt[j], inv_se3(gt[i])), mul4(pred[j], inv_se3(pred[i]))
            else:
                rg, rp = mul4(inv_se3(gt[i]), gt[j]), mul4(inv_se3(pred[i]), pred[j])
            rot.append(rotation_angle_deg(rg, rp))
            trans.append(translation_angle_deg([rg[r][3] for r in range(3)], [rp[r][3] for r in range(3)]))
    return np.array(rot), np.array(trans)


def calculate_auc_np(r_error, t_error, max_threshold):
    max_errors = np.max(np.concatenate((r_error[:, None], t_error[:, None]), axis=1), axis=1)
    histogram, _ = np.histogram(max_errors, bins=np.arange(max_threshold + 1))
    return float(np.mean(np.cumsum(histogram.astype(float) / float(len(max_errors)))))


RAD2DEG = 180.0 / math.pi


def first_view_errors(pred, gt):
    rel = lambda poses: [mul4(poses[0], inv_se3(p)) for p in poses]
    pred, gt = rel(pred), rel(gt)
    e_t, e_r = [], []
    for i in range(1, len(pred)):
        t, tg = [pred[i][r][3] for r in range(3)], [gt[i][r][3] for r in range(3)]
        n = norm3(t) * norm3(tg)
        if n == 0.0:
            et = 90.0  # no direction (coincident centres): the Rust side's documented choice
        else:
            c = min(max(dot3(t, tg) / n, -1.0), 1.0)
            et = float(np.arccos(c)) * RAD2DEG
            et = min(et, 180.0 - et)
        tr = 0.0
        for a in range(3):
            s = 0.0
            for k in range(3):
                s += pred[i][k][a] * gt[i][k][a]
            tr += s
        c = min(max((tr - 1.0) / 2.0, -1.0), 1.0)
        er = abs(float(np.arccos(c))) * RAD2DEG
        e_t.append(et)
        e_r.append(er)
    return np.array(e_r), np.array(e_t)


def pose_auc(errors, thresholds):
    """NoPoSplat / YoNoSplat misc/cam_utils.py pose_auc."""
    sort_idx = np.argsort(errors)
    errors = np.array(errors.copy())[sort_idx]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last_index = np.searchsorted(errors, t)
        r = np.r_[recall[:last_index], recall[last_index - 1]]
        e = np.r_[errors[:last_index], t]
        aucs.append(float(np.trapz(r, x=e) / t))
    return aucs


def umeyama_ate(pred, gt):
    """evo umeyama_alignment(x = predicted centres, y = true centres, with_scale=True), then the RMSE."""
    centre = lambda m: -np.array(m)[:3, :3].T @ np.array(m)[:3, 3]
    x = np.stack([centre(m) for m in pred]).T  # [3, n]
    y = np.stack([centre(m) for m in gt]).T
    n = x.shape[1]
    mx, my = x.mean(axis=1), y.mean(axis=1)
    sigma_x = 1.0 / n * (np.linalg.norm(x - mx[:, None]) ** 2)
    cov = 1.0 / n * (y - my[:, None]).dot((x - mx[:, None]).T)
    u, d, v = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        return float("nan"), float("nan")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:
        s[2, 2] = -1
    r = u.dot(s).dot(v)
    c = 1 / sigma_x * np.trace(np.diag(d).dot(s))
    t = my - np.multiply(c, r.dot(mx))
    aligned = c * r @ x + t[:, None]
    return float(np.sqrt(np.mean(np.sum((aligned - y) ** 2, axis=0)))), float(c)


# trajectories


def rot_exp(w):
    th = np.linalg.norm(w)
    if th < 1e-300:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def look_at_w2c(centre, target, roll=0.0):
    z = target - centre
    z = z / np.linalg.norm(z)
    up = np.array([0.0, -1.0, 0.0])  # OpenCV: y down, so "up" is -y
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c2w_r = np.stack([x, y, z], axis=1) @ rot_exp(np.array([0.0, 0.0, roll]))
    w2c = np.eye(4)
    w2c[:3, :3] = c2w_r.T
    w2c[:3, 3] = -c2w_r.T @ centre
    return w2c


def w2c_from(r_c2w, centre):
    w2c = np.eye(4)
    w2c[:3, :3] = r_c2w.T
    w2c[:3, 3] = -r_c2w.T @ centre
    return w2c


def perturb(w2c, rng, rot_sigma_deg, trans_sigma):
    r_c2w = w2c[:3, :3].T
    centre = -r_c2w @ w2c[:3, 3]
    r_c2w = rot_exp(rng.normal(0.0, math.radians(rot_sigma_deg), 3)) @ r_c2w
    return w2c_from(r_c2w, centre + rng.normal(0.0, trans_sigma, 3))


def similarity(w2c, q, u, s):
    """The same camera in the world frame X' = s Q X + u."""
    r_c2w = w2c[:3, :3].T
    centre = -r_c2w @ w2c[:3, 3]
    return w2c_from(q @ r_c2w, s * (q @ centre) + u)


def random_rotation(rng):
    """Uniform random rotation: a normalised Gaussian quaternion (w, x, y, z)."""
    w, x, y, z = rng.normal(size=4) / 1.0
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def path(n, rng, kind):
    out = []
    for i in range(n):
        s = i / max(n - 1, 1)
        if kind == "walk":
            c = np.array([1.5 * math.sin(2.0 * s), 0.2 * math.sin(5.0 * s), 3.0 * s])
            target = c + np.array([0.4 * math.cos(3.0 * s), 0.1, 2.0])
        else:  # orbit around the origin
            a = 2 * math.pi * 0.8 * s
            c = np.array([3.0 * math.sin(a), -0.5 + 0.3 * math.sin(3 * a), -3.0 * math.cos(a)])
            target = np.array([0.0, 0.2, 0.0])
        out.append(look_at_w2c(c, target, roll=0.05 * math.sin(7.0 * s) + 0.01 * rng.normal()))
    return out


def pose_cases():
    rng = np.random.default_rng(20260315)
    cases = []

    def case(name, gt, pred, desc):
        cases.append((name, [np.asarray(m) for m in gt], [np.asarray(m) for m in pred], desc))

    gt = path(8, rng, "walk")
    q, u = random_rotation(rng), rng.normal(size=3) * 4.0
    case("walk_small", gt, [similarity(perturb(m, rng, 1.0, 0.03), q, u, 2.5) for m in gt],
         "8 views along a walk; rotation noise 1 deg, centre noise 0.03; pred in a Sim(3) frame (scale 2.5)")
    gt = path(12, rng, "walk")
    q, u = random_rotation(rng), rng.normal(size=3)
    pred = [perturb(m, rng, 2.5, 0.04) for m in gt]
    pred[7] = perturb(gt[7], rng, 40.0, 0.5)
    case("walk_outlier", gt, [similarity(m, q, u, 0.37) for m in pred],
         "12 views; rotation noise 2.5 deg, centre noise 0.04, view 7 an outlier (40 deg); Sim(3) scale 0.37")
    gt = path(6, rng, "walk")
    q, u = random_rotation(rng), rng.normal(size=3) * 10.0
    case("exact_sim", gt, [similarity(m, q, u, 1.7) for m in gt],
         "6 views; the prediction is the truth in another Sim(3) frame (scale 1.7): errors at their floors")
    gt = path(10, rng, "orbit")
    q, u = random_rotation(rng), rng.normal(size=3)
    pred = [perturb(m, rng, 3.0, 0.1) for m in gt]
    r_flip = pred[4][:3, :3].T @ rot_exp(np.array([0.0, math.pi * 0.999, 0.0]))
    pred[4] = w2c_from(r_flip, -pred[4][:3, :3].T @ pred[4][:3, 3])
    case("orbit_flip", gt, [similarity(m, q, u, 4.2) for m in pred],
         "10 views orbiting the origin; rotation noise 3 deg, centre noise 0.1, view 4 turned ~180 deg about "
         "its y axis; Sim(3) scale 4.2")
    gt = path(2, rng, "walk")
    case("two_views", gt, [similarity(perturb(m, rng, 4.0, 0.2), np.eye(3), np.zeros(3), 1.0) for m in gt],
         "2 views (one pair); ATE undefined (rank-1 centre covariance)")
    return cases


def make_poses(out):
    from safetensors.numpy import save_file

    tensors, meta = {}, {}
    for name, gt, pred, desc in pose_cases():
        g, p = [top34(m) for m in gt], [top34(m) for m in pred]
        tensors[f"{name}.gt"] = np.array(g)
        tensors[f"{name}.pred"] = np.array(p)
        for conv in ["da3", "vggt"]:
            r, t = all_pair_errors(p, g, conv)
            tensors[f"{name}.{conv}.rot"] = r
            tensors[f"{name}.{conv}.trans"] = t
            tensors[f"{name}.{conv}.auc"] = np.array([calculate_auc_np(r, t, k) for k in [3, 5, 10, 20, 30]])
        r, t = tensors[f"{name}.da3.rot"], tensors[f"{name}.da3.trans"]
        mx = np.maximum(r, t)
        taus = [5, 15, 30]
        tensors[f"{name}.rra"] = np.array([np.mean(r < k) for k in taus], dtype=np.float64)
        tensors[f"{name}.rta"] = np.array([np.mean(t < k) for k in taus], dtype=np.float64)
        tensors[f"{name}.rpa"] = np.array([np.mean(mx <= k) for k in taus], dtype=np.float64)
        fr, ft = first_view_errors(p, g)
        fm = np.maximum(ft, fr)
        tensors[f"{name}.fv.rot"] = fr
        tensors[f"{name}.fv.trans"] = ft
        tensors[f"{name}.fv.mean"] = np.array([np.mean(fm), np.mean(fr), np.mean(ft)])
        tensors[f"{name}.fv.auc"] = np.array(pose_auc(fm, [5, 10, 20]))
        ate, scale = umeyama_ate(p, g)
        tensors[f"{name}.ate"] = np.array([ate, scale])
        meta[name] = desc
        print(name, "da3 auc", tensors[f"{name}.da3.auc"].round(4).tolist(), "fv auc",
              tensors[f"{name}.fv.auc"].round(4).tolist(), "fv mean", round(float(np.mean(fm)), 4), "ate", ate)
    path_out = os.path.join(out, "poses.safetensors")
    save_file({k: np.ascontiguousarray(v, dtype=np.float64) for k, v in tensors.items()}, path_out + ".tmp",
              metadata={"made_by": "scripts/make_metric_fixtures.py", "numpy": np.__version__,
                        "cases": json.dumps(meta)})
    os.replace(path_out + ".tmp", path_out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", choices=["images", "poses"])
    ap.add_argument("--weights", default=default_weights_dir())
    ap.add_argument("--out", default=os.path.join(REPO, "fixtures", "metrics"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    if args.only in (None, "poses"):
        make_poses(args.out)
    if args.only in (None, "images"):
        make_images(args.out, args.weights)


if __name__ == "__main__":
    main()
