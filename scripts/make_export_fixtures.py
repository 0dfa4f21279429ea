"""Record what the DA3 reference exporters write for a small prediction, for tests/exports_reference.rs.

    python scripts/make_export_fixtures.py [OUT_DIR]   # python: a venv outside the repo with depth-anything-3

Writes OUT_DIR/prediction.safetensors (the input: depth, conf, image, extrinsics, intrinsics, Gaussians) and
OUT_DIR/reference.safetensors (what the reference wrote), default fixtures/exports/. The prediction is seeded
synthetic data shaped like a real one (2 views of 36x48, SH degree 1) with the cases a filter can get wrong: ties
in confidence at the adaptive threshold and in depth at the 0.9 quantile, and pixels with depth <= 0.

- `points`: `depth_anything_3.utils.export.glb.export_to_glb` (the exporter our `points` export follows) writes
  scene.glb; its vertices and colours are read back with trimesh. The GLB is the world points moved by the
  exporter's alignment A (first camera in glTF axes, centred on the points' median); A is recomputed with the
  exporter's own function and recorded, as is the threshold from its `get_conf_thresh`. Its random subsample only
  runs above num_max_points, which this prediction stays under, so the output is deterministic.
- `gs_ply`: `depth_anything_3.utils.export.gs.export_to_gs_ply` writes gs_ply/0000.ply; its properties are read
  back with plyfile. `gs_kept` is the flat (view, row, column) index of every written Gaussian, found by matching
  the written means to the input means (all distinct). `gs_depth_quantile` is the per-view torch.quantile(0.9)
  that save_gaussian_ply computes (the same call, recorded for the test's message).
"""

import sys
import tempfile
from pathlib import Path

import numpy as np
from reference_env import require_pinned_torch

require_pinned_torch()  # before the first torch import: names the pin instead of an import error

import torch
import trimesh
from plyfile import PlyData
from safetensors.numpy import save_file

from depth_anything_3.specs import Gaussians, Prediction
from depth_anything_3.utils.export.glb import (
    _compute_alignment_transform_first_cam_glTF_center_by_points,
    _depths_to_world_points_with_colors,
    export_to_glb,
    get_conf_thresh,
)
from depth_anything_3.utils.export.gs import export_to_gs_ply

N, H, W, D_SH = 2, 36, 48, 4


def rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def prediction(rng):
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    depth = np.stack([2.0 + 0.02 * rows + 0.01 * cols * (v + 1) + 0.05 * rng.random((H, W)) for v in range(N)])
    depth[0, :6, :] = 3.0  # a run of equal depths around the 0.9 quantile of view 0
    depth[1, 5, 3:9] = [0.0, -1.0, 0.0, -0.5, 0.0, -2.0]  # not in front of the camera: no points
    depth = depth.astype(np.float32)
    # confidence on a 0.05 grid, so many pixels tie with the adaptive threshold (a percentile of these values)
    conf = (1.0 + 0.05 * rng.integers(0, 40, size=(N, H, W))).astype(np.float32)
    image = rng.integers(0, 256, size=(N, H, W, 3), dtype=np.uint8)
    ext = np.tile(np.eye(4), (N, 1, 1))
    for v in range(1, N):
        ext[v, :3, :3] = rotation(rng)
        ext[v, :3, 3] = rng.normal(size=3) * 0.3
    intr = np.array([[[50.0 + 3 * v, 0, W / 2], [0, 51.0 + 3 * v, H / 2], [0, 0, 1]] for v in range(N)])
    g = N * H * W
    quats = rng.normal(size=(g, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    gaussians = {
        "means": rng.normal(size=(1, g, 3)),
        "scales": np.exp(rng.normal(size=(1, g, 3)) * 0.3 - 3.0),
        "rotations": quats[None],
        "harmonics": rng.normal(size=(1, g, 3, D_SH)) * 0.3,
        "opacities": 1.0 / (1.0 + np.exp(-rng.normal(size=(1, g)))),
    }
    pred = {
        "depth": depth,
        "conf": conf,
        "image": image,
        "extrinsics": ext.astype(np.float32),
        "intrinsics": intr.astype(np.float32),
    }
    pred.update({f"gs_{k}": v.astype(np.float32) for k, v in gaussians.items()})
    return pred


def reference_prediction(p):
    gs = Gaussians(**{k: torch.from_numpy(p[f"gs_{k}"].copy()) for k in ["means", "scales", "rotations", "harmonics", "opacities"]})
    return Prediction(
        depth=p["depth"].copy(),
        is_metric=0,
        conf=p["conf"].copy(),
        extrinsics=p["extrinsics"].copy(),
        intrinsics=p["intrinsics"].copy(),
        processed_images=p["image"].copy(),
        gaussians=gs,
    )


def record_points(p, tmp):
    ref = reference_prediction(p)
    thr = get_conf_thresh(ref, None, 1.05, 40.0, 90.0)
    world, _ = _depths_to_world_points_with_colors(ref.depth, ref.intrinsics, ref.extrinsics, ref.processed_images, ref.conf, thr)
    align = _compute_alignment_transform_first_cam_glTF_center_by_points(ref.extrinsics[0], world)
    export_to_glb(reference_prediction(p), str(tmp), num_max_points=1_000_000, show_cameras=False, export_depth_vis=False)
    cloud = trimesh.load(tmp / "scene.glb", force="scene").geometry
    (pc,) = cloud.values()
    assert len(pc.vertices) == len(world), "the GLB should hold every kept point (no subsample at this size)"
    return {
        "points_conf_threshold": np.array([thr], dtype=np.float64),
        "points_alignment": align.astype(np.float64),
        "points_glb_xyz": np.asarray(pc.vertices, dtype=np.float32),
        "points_glb_rgb": np.asarray(pc.colors, dtype=np.uint8)[:, :3].copy(),
    }


def record_gs(p, tmp):
    export_to_gs_ply(reference_prediction(p), str(tmp))
    v = PlyData.read(tmp / "gs_ply" / "0000.ply")["vertex"]
    names = [q.name for q in v.properties]
    table = np.stack([np.asarray(v[n], dtype=np.float32) for n in names], axis=1)
    means = p["gs_means"][0]
    order = np.lexsort(means.T[::-1])
    written = table[:, :3]
    pos = np.searchsorted(means[order, 0], written[:, 0])
    kept = order[np.clip(pos, 0, len(order) - 1)]
    assert np.array_equal(means[kept], written), "every written mean should be one input mean"
    depth = torch.from_numpy(p["depth"]).unsqueeze(-1)
    quant = torch.quantile(depth.view(depth.shape[0], -1), q=0.9, dim=1)  # save_gaussian_ply's call
    print("gs_ply properties:", " ".join(names))
    return {
        "gs_ply_table": table,
        "gs_kept": kept.astype(np.int64),
        "gs_depth_quantile": quant.numpy().astype(np.float32),
    }


def main(out):
    rng = np.random.default_rng(20261215)
    p = prediction(rng)
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "glb").mkdir()
        (Path(d) / "gs").mkdir()
        ref = record_points(p, Path(d) / "glb")
        ref.update(record_gs(p, Path(d) / "gs"))
    out.mkdir(parents=True, exist_ok=True)
    save_file(p, str(out / "prediction.safetensors"))
    save_file(ref, str(out / "reference.safetensors"))
    print(f"{len(ref['points_glb_xyz'])} points (threshold {ref['points_conf_threshold'][0]}), "
          f"{len(ref['gs_kept'])} Gaussians of {N * H * W} pixels -> {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent.parent / "fixtures" / "exports")
