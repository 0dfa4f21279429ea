"""Read `nodrift3r reconstruct --export colmap,transforms` output back with third-party tools; dump what they see.

    python scripts/readback_scene_exports.py OUT REPORT.json   # python: the venv of scripts/fetch_readback_tools.sh

COLMAP: pycolmap reads OUT/colmap/sparse/0 (cameras, poses, points, tracks); every track element must point at a 2D
point that points back (one per image), and pycolmap's own projection of each point into every image that observes
it gives the recorded pixel (`colmap_max_reprojection_px`). nerfstudio: plain json reads
OUT/transforms/transforms.json and plyfile the cloud its `ply_file_path` names; each COLMAP observation projected with
the transforms camera of its image, by nerfstudio's OpenGL convention (camera looks down -z, y up), lands on the same
pixel (`transforms_max_reprojection_px`).
Tests/exports_scene.rs runs this and compares the report with the project's own outputs.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pycolmap
from plyfile import PlyData


def read_colmap(root: Path):
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    cameras = {
        cid: {"model": c.model.name, "width": c.width, "height": c.height, "params": [float(v) for v in c.params]}
        for cid, c in rec.cameras.items()
    }
    images, poses = [], {}
    for iid, im in sorted(rec.images.items()):
        pose = im.cam_from_world()
        poses[iid] = (pose, rec.cameras[im.camera_id])
        images.append(
            {
                "id": iid,
                "name": im.name,
                "camera_id": im.camera_id,
                "cam_from_world": np.asarray(pose.matrix()).tolist(),
                "num_points2D": len(im.points2D),
            }
        )
    points, worst, observations = [], 0.0, []
    for pid, p in sorted(rec.points3D.items()):
        track = [(e.image_id, e.point2D_idx) for e in p.track.elements]
        assert track and len({iid for iid, _ in track}) == len(track), f"point {pid}: track {track}"
        for iid, idx in track:
            p2d = rec.images[iid].points2D[idx]
            assert p2d.point3D_id == pid, f"point {pid}: image {iid} 2D point {idx} names point {p2d.point3D_id}"
            pose, cam = poses[iid]
            uv = cam.img_from_cam(pose * p.xyz)
            worst = max(worst, float(np.abs(uv - p2d.xy).max()))
            observations.append((rec.images[iid].name, p.xyz, p2d.xy))
        points.append({"xyz": [float(v) for v in p.xyz], "rgb": [int(v) for v in p.color], "track_length": len(track)})
    return {"cameras": cameras, "images": images, "points": points, "colmap_max_reprojection_px": worst}, observations


def read_transforms(root: Path, observations):
    meta = json.loads((root / "transforms.json").read_text())
    frames, by_name = [], {}
    for f in meta["frames"]:
        c2w_gl = np.array(f["transform_matrix"], dtype=np.float64)
        w2c_cv = np.linalg.inv(c2w_gl @ np.diag([1.0, -1.0, -1.0, 1.0]))
        assert (root / f["file_path"]).is_file(), f["file_path"]
        frames.append({k: f[k] for k in ["file_path", "fl_x", "fl_y", "cx", "cy", "w", "h"]} | {"w2c": w2c_cv.tolist()})
        by_name[Path(f["file_path"]).name] = (f, np.linalg.inv(c2w_gl))
    worst = 0.0
    for name, xyz, pixel in observations:
        f, w2c_gl = by_name[name]
        x, y, z = (w2c_gl @ np.append(xyz, 1.0))[:3]
        assert z < 0, "an OpenGL camera sees points at negative z"
        uv = np.array([f["cx"] + f["fl_x"] * x / -z, f["cy"] - f["fl_y"] * y / -z])
        worst = max(worst, float(np.abs(uv - pixel).max()))
    ply = PlyData.read(root / meta["ply_file_path"])["vertex"]
    cloud = {
        "properties": [p.name for p in ply.properties],
        "xyz": np.stack([ply[k] for k in "xyz"], 1).astype(np.float64).tolist(),
        "rgb": np.stack([ply[k] for k in ["red", "green", "blue"]], 1).astype(int).tolist(),
    }
    return {"camera_model": meta.get("camera_model"), "ply_file_path": meta["ply_file_path"], "frames": frames,
            "cloud": cloud, "transforms_max_reprojection_px": worst}


def main(out: Path, report: Path):
    colmap, observations = read_colmap(out / "colmap")
    transforms = read_transforms(out / "transforms", observations)
    report.write_text(json.dumps({"pycolmap": pycolmap.__version__, "colmap": colmap, "transforms": transforms}))
    print(f"{out}: {len(colmap['images'])} images, {len(colmap['points'])} points read back")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
