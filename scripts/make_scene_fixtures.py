#!/usr/bin/env python3
"""Tiny posed scenes in every format the dataset readers take (tests/data_formats.rs), with the values the
readers must return in expected.json.

COLMAP scenes are written by pycolmap and their expected cameras come from pycolmap reading them back
(`cam_from_world().matrix()`, `calibration_matrix()`); the other formats' expected values are derived here with
numpy, independently of the Rust code. Images are small random PNGs written with zlib (no imaging library).

Usage (python: a venv outside the repo, e.g.
  python3 -m venv /tmp/venv-colmap && /tmp/venv-colmap/bin/pip install pycolmap==4.2.1 'numpy<2'):
  /tmp/venv-colmap/bin/python scripts/make_scene_fixtures.py [out_dir]
"""
import json
import os
import re
import shutil
import struct
import sys
import zlib

import numpy as np
import pycolmap

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "scenes")
rng = np.random.default_rng(0)
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips the camera's y and z axes (on either side: it is its own inverse)


def natural_key(s):
    """The Rust readers' order: digit runs by value."""
    return [(int(t), t) if t.isdigit() else (float("inf"), t) for t in re.split(r"(\d+)", s) if t]


def write_png(path, width, height):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pixels = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    raw = b"".join(b"\x00" + pixels[y].tobytes() for y in range(height))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def random_rotation():
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def random_pose():
    m = np.eye(4)
    m[:3, :3] = random_rotation()
    m[:3, 3] = rng.normal(size=3)
    return m


def pinhole(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def frame(name, image, width, height, k, w2c):
    return {"name": name, "image": image, "width": width, "height": height,
            "k": np.asarray(k).tolist(), "w2c": np.asarray(w2c).tolist()}


def colmap_scene(root, binary, cameras, images):
    """cameras: [(id, model, w, h, params)]; images: [(id, name, camera_id, n_points2D)] (poses random)."""
    rec = pycolmap.Reconstruction()
    for cid, model, w, h, params in cameras:
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=cid, model=model, width=w, height=h, params=params))
    for iid, name, cid, npts in images:
        pts = pycolmap.Point2DList([pycolmap.Point2D(rng.uniform(0, 20, 2)) for _ in range(npts)])
        img = pycolmap.Image(image_id=iid, name=name, camera_id=cid, points2D=pts)
        q = rng.normal(size=4)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(q / np.linalg.norm(q)), rng.normal(size=3)))
        cam = rec.cameras[cid]
        write_png(os.path.join(root, "images", name), cam.width, cam.height)
    model = os.path.join(root, "sparse", "0")
    os.makedirs(model)
    (rec.write_binary if binary else rec.write_text)(model)
    back = pycolmap.Reconstruction(model)  # the expected values come from what pycolmap reads back
    frames = []
    for img in sorted(back.images.values(), key=lambda i: natural_key(i.name)):
        w2c = np.eye(4)
        w2c[:3] = img.cam_from_world().matrix()
        cam = back.cameras[img.camera_id]
        frames.append(frame(os.path.splitext(img.name)[0], "images/" + img.name, cam.width, cam.height,
                            cam.calibration_matrix(), w2c))
    return frames


def nerfstudio_scene(root, per_frame, downscale=1):
    """4 frames listed out of order; intrinsics shared, or per frame over shared defaults; with downscale > 1 the
    json describes images/ at full size while the files are images_<downscale>/ (DL3DV)."""
    W, H = 32 * downscale, 24 * downscale
    meta = {"camera_model": "OPENCV", "fl_x": 30.0 * downscale, "fl_y": 31.0 * downscale,
            "cx": 16.5 * downscale, "cy": 11.5 * downscale, "w": W, "h": H, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    expected, records = [], []
    for i in [3, 1, 4, 2]:
        name = f"frame_{i:05d}"
        c2w_gl = random_pose()
        rec = {"file_path": f"images/{name}.png", "transform_matrix": c2w_gl.tolist()}
        fx, fy, cx, cy = meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]
        if per_frame and i != 4:  # frame 4 keeps the top-level values
            fx, fy, cx, cy = 25.0 + i, 26.0 + i, 15.0 + 0.25 * i, 12.0 - 0.25 * i
            rec.update({"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy})
        records.append(rec)
        folder = "images" if downscale == 1 else f"images_{downscale}"
        write_png(os.path.join(root, folder, name + ".png"), 32, 24)
        s = 1.0 / downscale
        w2c = np.linalg.inv(c2w_gl @ GL_TO_CV)
        expected.append((name, frame(name, f"{folder}/{name}.png", 32, 24, pinhole(fx * s, fy * s, cx * s, cy * s), w2c)))
    with open(os.path.join(root, "transforms.json"), "w") as f:
        json.dump({**meta, "frames": records}, f, indent=1)
    return [e for _, e in sorted(expected, key=lambda e: natural_key(e[0]))]


def re10k_scene(txt):
    """3 frames, listed out of order; normalised intrinsics, 3x4 w2c rows."""
    folder = txt[: -len(".txt")]
    lines, expected = ["https://www.youtube.com/watch?v=fixture"], []
    for stamp in [66733000, 33367000, 100100000]:
        fx, fy, cx, cy = 0.9, 1.2, 0.5, 0.48
        w2c = random_pose()
        lines.append(" ".join(str(v) for v in [stamp, fx, fy, cx, cy, 0, 0, *w2c[:3].reshape(-1)]))
        write_png(os.path.join(folder, f"{stamp}.png"), 32, 18)
        expected.append((stamp, frame(str(stamp), f"{os.path.basename(folder)}/{stamp}.png", 32, 18,
                                      pinhole(fx * 32, fy * 18, cx * 32, cy * 18), w2c)))
    with open(txt, "w") as f:
        f.write("\n".join(lines) + "\n")
    return [e for _, e in sorted(expected, key=lambda e: e[0])]


def cameras_json_scene(root):
    """3 cameras in file order, images in images/ (and one next to the json)."""
    cams, expected = [], []
    for i, name in enumerate(["view_b", "view_a", "view_c"]):
        w2c = random_pose()
        cams.append({"name": name, "width": 32, "height": 24, "fx": 28.0 + i, "fy": 29.0 + i, "cx": 16.0, "cy": 12.0,
                     "w2c": w2c.tolist()})
        image = f"{name}.png" if i == 2 else f"images/{name}.png"
        write_png(os.path.join(root, image), 32, 24)
        expected.append(frame(name, image, 32, 24, pinhole(28.0 + i, 29.0 + i, 16.0, 12.0), w2c))
    with open(os.path.join(root, "cameras.json"), "w") as f:
        json.dump({"cameras": cams}, f, indent=1)
    return expected


def main():
    if os.path.isdir(OUT):
        shutil.rmtree(OUT)
    os.makedirs(OUT)
    cameras = [(1, "PINHOLE", 32, 24, [30.0, 31.5, 16.25, 11.75]), (2, "SIMPLE_PINHOLE", 24, 16, [20.0, 12.5, 7.5])]
    # ids in another order than the names, names needing natural order, one image without 2D points
    images = [(1, "frame_10.png", 1, 3), (2, "frame_2.png", 2, 0), (3, "frame_1.png", 1, 2), (4, "frame_3.png", 2, 1)]
    expected = {
        "colmap_text": colmap_scene(os.path.join(OUT, "colmap_text"), False, cameras, images),
        "colmap_bin": colmap_scene(os.path.join(OUT, "colmap_bin"), True, cameras, images),
        "nerfstudio_shared": nerfstudio_scene(os.path.join(OUT, "nerfstudio_shared"), per_frame=False),
        "nerfstudio_per_frame": nerfstudio_scene(os.path.join(OUT, "nerfstudio_per_frame"), per_frame=True),
        "nerfstudio_dl3dv": nerfstudio_scene(os.path.join(OUT, "nerfstudio_dl3dv"), per_frame=False, downscale=4),
        "re10k_scene": re10k_scene(os.path.join(OUT, "re10k_scene.txt")),
        "cameras_json": cameras_json_scene(os.path.join(OUT, "cameras_json")),
    }
    # not a good scene: a distorted camera (binary, so the model is named from its id)
    colmap_scene(os.path.join(OUT, "bad", "colmap_opencv"), True,
                 [(1, "OPENCV", 32, 24, [30.0, 30.0, 16.0, 12.0, 0.1, 0.01, 0.0, 0.0])], [(1, "a.png", 1, 0)])
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
    total = sum(os.path.getsize(os.path.join(d, n)) for d, _, ns in os.walk(OUT) for n in ns)
    print(f"wrote {OUT}: {', '.join(expected)} (+ bad/colmap_opencv), {total} bytes")


main()
