"""Read a `nodrift3r reconstruct` output folder back with third-party tools (numpy, plyfile) and check it.

    python scripts/check_exports.py out/example   # python: the reference venv outside the repo

Checks: results.npz loads with numpy and has the documented keys, dtypes and shapes; cameras.json has one
camera per view whose w2c matches the npz extrinsics; points.ply and gaussians.ply (when present) load with
plyfile with the expected properties (the INRIA 3DGS layout for the Gaussians).
"""

import json
import sys
from pathlib import Path

import numpy as np
from plyfile import PlyData


def main(out: Path) -> None:
    npz = np.load(out / "results.npz")
    n, h, w = npz["depth"].shape
    expect = {"depth": ((n, h, w), np.float32), "conf": ((n, h, w), np.float32), "image": ((n, h, w, 3), np.uint8)}
    if "extrinsics" in npz:
        expect.update(extrinsics=((n, 3, 4), np.float32), intrinsics=((n, 3, 3), np.float32))
    if "gaussians_means" in npz:  # every Gaussian, unpruned
        g = n * h * w
        d_sh = npz["gaussians_harmonics"].shape[-1]
        expect.update({f"gaussians_{k}": (s, np.float32) for k, s in
                       [("means", (g, 3)), ("scales", (g, 3)), ("rotations", (g, 4)), ("harmonics", (g, 3, d_sh)), ("opacities", (g,))]})
    for key, (shape, dtype) in expect.items():
        assert npz[key].shape == shape and npz[key].dtype == dtype, (key, npz[key].shape, npz[key].dtype)
    assert np.isfinite(npz["depth"]).all() and (npz["depth"] > 0).all()
    if (out / "cameras.json").exists():
        cams = json.loads((out / "cameras.json").read_text())["cameras"]
        assert len(cams) == n
        for c, e in zip(cams, npz["extrinsics"]):
            assert np.allclose(np.array(c["w2c"])[:3], e, atol=1e-5), c["name"]
            assert (c["width"], c["height"]) == (w, h)
    if (out / "points.ply").exists():
        v = PlyData.read(out / "points.ply")["vertex"]
        assert [p.name for p in v.properties] == ["x", "y", "z", "red", "green", "blue"]
        assert 0 < v.count <= n * h * w
    if (out / "gaussians.ply").exists():
        v = PlyData.read(out / "gaussians.ply")["vertex"]
        names = [p.name for p in v.properties]
        for p in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]:
            assert p in names, p
        q = np.stack([v[f"rot_{i}"] for i in range(4)], 1)
        assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-4)
    print(f"{out}: {n} views at {w}x{h}: all exports read back")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
