"""Bundle-adjust an exported COLMAP model with pycolmap and report what its multi-view tracks give BA.

    python scripts/colmap_tracks_ba.py MODEL_DIR REPORT.json   # python: the venv of scripts/fetch_readback_tools.sh

MODEL_DIR is a `sparse/0` folder (binary or text). The report holds
- the tracks: point count, track-length histogram and mean (pycolmap's own `compute_mean_track_length`), and the
  consistency of both sides (every track element names a 2D point that names the point back, and the images hold
  exactly the tracks' observations);
- `as_exported`: pycolmap's own projection error over every observation (max, px), then `pycolmap.bundle_adjustment`
  (poses and points refined, intrinsics held) with the mean reprojection error before and after and how far the
  poses moved;
- `perturbed`: the model with every pose but the first two frames' turned by 1 deg and shifted by 5 % of the
  camera spread, and every point moved by 2 % of it, then BA with the first two frames held (which fixes the
  gauge): termination, mean reprojection error before/after, and how close the poses come back to the exported ones.
  Only tracks that join views can pull a moved camera back: with one observation per point, each point would just
  follow its own camera.
Tests/exports_scene.rs runs this on a synthetic scene with exact cameras and depth.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pycolmap


def ba_options():
    o = pycolmap.BundleAdjustmentOptions()
    o.refine_focal_length = False
    o.refine_principal_point = False
    o.refine_extra_params = False
    o.print_summary = False
    return o


def mean_error(rec):
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def poses(rec):
    return {iid: im.cam_from_world() for iid, im in rec.images.items()}


def pose_distance(a, b):
    """Largest rotation angle (deg) and camera-centre distance between two pose sets with the same image ids."""
    rot, centre = 0.0, 0.0
    for iid, pa in a.items():
        pb = b[iid]
        r = np.asarray(pa.rotation.matrix()) @ np.asarray(pb.rotation.matrix()).T
        rot = max(rot, float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))))
        ca, cb = pa.inverse().translation, pb.inverse().translation
        centre = max(centre, float(np.linalg.norm(np.asarray(ca) - np.asarray(cb))))
    return {"max_rotation_deg": rot, "max_centre_distance": centre}


def tracks(rec):
    lengths, worst, listed = [], 0.0, 0
    for pid, p in rec.points3D.items():
        elems = [(e.image_id, e.point2D_idx) for e in p.track.elements]
        assert len({i for i, _ in elems}) == len(elems), f"point {pid} is observed twice by one image"
        for iid, idx in elems:
            im = rec.images[iid]
            p2d = im.points2D[idx]
            assert p2d.point3D_id == pid, f"point {pid}: image {iid} 2D point {idx} names point {p2d.point3D_id}"
            uv = im.camera.img_from_cam(im.cam_from_world() * p.xyz)
            worst = max(worst, float(np.abs(uv - p2d.xy).max()))
        lengths.append(len(elems))
    for iid, im in rec.images.items():
        for idx, p2d in enumerate(im.points2D):
            if p2d.has_point3D():
                listed += 1
                track = rec.points3D[p2d.point3D_id].track.elements
                assert any(e.image_id == iid and e.point2D_idx == idx for e in track), f"image {iid} 2D point {idx}"
    lengths = np.array(lengths)
    assert listed == lengths.sum(), f"images hold {listed} observations, tracks {lengths.sum()}"
    return {
        "points": int(len(lengths)),
        "observations": int(lengths.sum()),
        "min_track_length": int(lengths.min()),
        "max_track_length": int(lengths.max()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "track_length_histogram": {int(k): int(v) for k, v in zip(*np.unique(lengths, return_counts=True))},
        "max_reprojection_px": worst,
    }


def as_exported(model: Path):
    rec = pycolmap.Reconstruction(str(model))
    before, start = mean_error(rec), poses(rec)
    pycolmap.bundle_adjustment(rec, ba_options())
    return {"mean_reprojection_px_before": before, "mean_reprojection_px_after": mean_error(rec),
            "pose_change": pose_distance(poses(rec), start)}


def perturbed(model: Path):
    rec = pycolmap.Reconstruction(str(model))
    truth = poses(rec)
    centres = np.array([np.asarray(p.inverse().translation) for p in truth.values()])
    spread = float(np.linalg.norm(centres.max(0) - centres.min(0)))
    rng = np.random.default_rng(0)
    frames = sorted(rec.frames)
    held = frames[:2]
    for fid in frames[2:]:
        f = rec.frames[fid]
        axis = rng.normal(size=3)
        turn = pycolmap.Rotation3d(np.radians(1.0) * axis / np.linalg.norm(axis))
        shift = rng.normal(size=3)
        f.rig_from_world = pycolmap.Rigid3d(turn, 0.05 * spread * shift / np.linalg.norm(shift)) * f.rig_from_world
    for pid in rec.point3D_ids():
        rec.points3D[pid].xyz = rec.points3D[pid].xyz + rng.normal(scale=0.02 * spread / np.sqrt(3), size=3)
    moved = pose_distance(poses(rec), truth)
    before = mean_error(rec)
    config = pycolmap.BundleAdjustmentConfig()
    for iid, im in rec.images.items():
        config.add_image(iid)
        config.set_constant_cam_intrinsics(im.camera_id)
    for fid in held:
        config.set_constant_rig_from_world_pose(fid)
    options = ba_options()
    options.ceres.solver_options.max_num_iterations = 200
    summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    return {
        "camera_spread": spread,
        "held_frames": [int(f) for f in held],
        "pose_offset_before": moved,
        "termination": summary.termination_type.name,
        "usable": bool(summary.is_solution_usable()),
        "mean_reprojection_px_before": before,
        "mean_reprojection_px_after": mean_error(rec),
        "pose_offset_after": pose_distance(poses(rec), truth),
    }


def main(model: Path, report: Path):
    rec = pycolmap.Reconstruction(str(model))
    out = {"pycolmap": pycolmap.__version__, "tracks": tracks(rec), "as_exported": as_exported(model),
           "perturbed": perturbed(model)}
    report.write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
