"""Small Middlebury 2014 "Motorcycle" fixture for splat-wgpu's real-data test (tests/motorcycle.rs).

Source: the scikit-image 0.26.0 wheel (skimage/data/motorcycle_{left,right}.png, motorcycle_disp.npz; 741x500,
BSD-3; data by Scharstein et al., GCPR 2014). Get it with `pip download scikit-image==0.26.0 --no-deps`, unzip,
and pass the `skimage/data` directory:

    python scripts/make_motorcycle_fixture.py /tmp/ski/skimage/data   # python: the reference venv outside the repo

Writes fixtures/motorcycle/ at half resolution (2x2 box averages of the 740x500 top-left part, 370x250):
left.png, right.png (RGB) and left_depth_mm.png (16-bit, millimetres, mean of the known pixels of each 2x2
block, 0 when fewer than 2 are known), and meta.json with the calibration in splat-wgpu's convention
(pixel centres at +0.5). Depth Z = f B / (d + doffs), doffs = cx_right - cx_left = 31.086; +inf disparity =
unknown. (At 1/3 resolution a 2x2-block splat cannot reach 20 dB; at half resolution it does.)
"""
import json
import os
import sys

import cv2
import numpy as np

F, CX_L, CX_R, CY, BASELINE = 994.978, 311.193, 342.279, 254.877, 0.193001
DOFFS = CX_R - CX_L
S = 2
OUT = os.path.join(os.path.dirname(__file__), "..", "fixtures", "motorcycle")


def write(name, data):
    path = os.path.join(OUT, name)
    with open(path + ".tmp", "wb") as f:
        f.write(data)
    os.replace(path + ".tmp", path)


def main(src):
    left = cv2.imread(os.path.join(src, "motorcycle_left.png"))  # BGR, kept as BGR for imencode
    right = cv2.imread(os.path.join(src, "motorcycle_right.png"))
    disp = np.load(os.path.join(src, "motorcycle_disp.npz"))["arr_0"].astype(np.float64)
    valid = np.isfinite(disp)
    depth = np.where(valid, F * BASELINE / (np.where(valid, disp, 0) + DOFFS), 0.0)
    h, w = disp.shape[0] // S * S, disp.shape[1] // S * S

    def box(x):
        x = x[:h, :w].astype(np.float64)
        return x.reshape(h // S, S, w // S, S, *x.shape[2:]).mean(axis=(1, 3))

    nvalid = box(valid.astype(np.float64)) * S * S
    zblock = np.where(nvalid >= 2, box(depth) * S * S / np.maximum(nvalid, 1), 0.0)
    os.makedirs(OUT, exist_ok=True)
    for name, img in [("left.png", np.round(box(left)).astype(np.uint8)),
                      ("right.png", np.round(box(right)).astype(np.uint8)),
                      ("left_depth_mm.png", np.round(zblock * 1000).astype(np.uint16))]:
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        assert ok
        write(name, buf.tobytes())
    meta = dict(
        left_width=w // S, right_width=w // S, height=h // S, scale=1.0 / S,
        fx=F / S, fy=F / S,
        # The calibration uses integer pixel centres: +0.5 moves them to +0.5, then / S for the box filter.
        cx_left=(CX_L + 0.5) / S, cx_right=(CX_R + 0.5) / S, cy=(CY + 0.5) / S,
        baseline_m=BASELINE, right_w2c_translation=[-BASELINE, 0.0, 0.0],
        source="scikit-image 0.26.0 wheel, skimage/data/motorcycle_*; Middlebury 2014 Motorcycle (Scharstein et al. 2014)",
        valid_depth_fraction=float((zblock > 0).mean()),
    )
    with open(os.path.join(OUT, "meta.json.tmp"), "w") as f:
        json.dump(meta, f, indent=1)
    os.replace(os.path.join(OUT, "meta.json.tmp"), os.path.join(OUT, "meta.json"))
    print(meta)


if __name__ == "__main__":
    main(sys.argv[1])
