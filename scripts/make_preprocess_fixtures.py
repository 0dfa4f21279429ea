#!/usr/bin/env python3
"""Reference fixtures for src/preprocess (tests/preprocess.rs).

Run with the reference venv outside the repo (depth-anything-3 0.1.1, opencv-python 4.11.0.86, Pillow 13, torch,
scikit-image 0.26.0):  python scripts/make_preprocess_fixtures.py

Writes fixtures/preprocess/:
  inputs/     real photo crops from scikit-image's data folder and generated odd formats (16-bit, gray, RGBA, ...)
  load/       PIL's Image.open(p).convert("RGB") of every input, as RGB8 PNG
  kernels/    cv2.resize(INTER_CUBIC / INTER_AREA) of photo crops for many size pairs, as RGB8 PNG
  pipeline/   the reference InputProcessor on those inputs: processed uint8 views (PNG), output intrinsics,
              and for the small cases the normalised float32 tensor (safetensors)
  manifest.json
Everything is a plain uint8 array stored losslessly (PNG) or a float32 tensor (safetensors).
"""
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import skimage
from reference_env import require_pinned_torch

require_pinned_torch()  # before the first torch import: names the pin instead of an import error

import torch
from PIL import Image
from safetensors.numpy import save_file

from depth_anything_3.utils.io.input_processor import InputProcessor

ROOT = Path(__file__).resolve().parent.parent / "fixtures" / "preprocess"
SK_DATA = Path(skimage.__file__).parent / "data"


def save_png_rgb(path: Path, arr: np.ndarray):
    """Lossless RGB8 PNG, written to a temporary name and renamed."""
    assert arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3, arr.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    Image.fromarray(arr, "RGB").save(tmp, optimize=True)
    os.replace(tmp, path)


def write_atomic(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def photo(name: str) -> np.ndarray:
    img = np.asarray(Image.open(SK_DATA / name).convert("RGB"))
    return img


def make_inputs() -> dict:
    """Photo crops (real content, kept small) and generated special formats. Returns name -> relative path."""
    d = ROOT / "inputs"
    d.mkdir(parents=True, exist_ok=True)
    crops = {
        # name: (source file, x0, y0, w, h); odd sizes on purpose
        "moto": ("motorcycle_left.png", 170, 115, 401, 269),
        "astronaut": ("astronaut.png", 120, 40, 257, 193),
        "chelsea": ("chelsea.png", 40, 60, 223, 167),
        "coffee": ("coffee.png", 150, 110, 250, 166),
    }
    out = {}
    for name, (src, x0, y0, w, h) in crops.items():
        img = photo(src)[y0:y0 + h, x0:x0 + w]
        assert img.shape == (h, w, 3), (name, img.shape)
        save_png_rgb(d / f"{name}.png", np.ascontiguousarray(img))
        out[name] = f"inputs/{name}.png"

    base = np.asarray(Image.open(d / "chelsea.png"))[:64, :96].astype(np.uint16)
    gray8 = np.asarray(Image.fromarray(base.astype(np.uint8), "RGB").convert("L"))

    def save_pil(name, im):
        tmp = d / f"{name}.tmp.png"
        im.save(tmp)
        os.replace(tmp, d / f"{name}.png")
        out[name] = f"inputs/{name}.png"

    # 16-bit grayscale spanning 0..~1020: PIL ("I;16") clips it to 255 on convert("RGB").
    save_pil("gray16", Image.fromarray((gray8.astype(np.uint16) * 4 + 3)))
    # 16-bit RGB: PIL keeps the high byte. Written with cv2 (PIL cannot write 16-bit RGB), BGR order.
    rgb16 = (base * 257 + np.arange(96, dtype=np.uint16)[None, :, None] * 3).astype(np.uint16)
    tmp = d / "rgb16.tmp.png"
    assert cv2.imwrite(str(tmp), rgb16[..., ::-1])
    os.replace(tmp, d / "rgb16.png")
    out["rgb16"] = "inputs/rgb16.png"
    save_pil("gray", Image.fromarray(gray8, "L"))
    alpha = (np.arange(96)[None, :] * 2 + np.arange(64)[:, None]).astype(np.uint8)
    save_pil("rgba", Image.fromarray(np.dstack([base.astype(np.uint8), alpha]), "RGBA"))
    save_pil("gray_alpha", Image.fromarray(np.dstack([gray8, alpha]), "LA"))
    save_pil("palette", Image.fromarray(base.astype(np.uint8), "RGB").quantize(colors=64))
    # A baseline JPEG (4:2:0) to measure how far the Rust decoder is from libjpeg-turbo.
    tmp = d / "photo.tmp.jpg"
    Image.open(d / "coffee.png").save(tmp, quality=90)
    os.replace(tmp, d / "photo.jpg")
    out["photo_jpeg"] = "inputs/photo.jpg"
    # More JPEG flavours: 4:4:4, 4:2:2 at odd sizes, progressive, grayscale, and an EXIF orientation tag
    # (which the reference ignores: no exif_transpose).
    moto_full = Image.open(d / "moto.png")

    class _Crop:  # crop by (x0, y0, w, h)
        @staticmethod
        def crop(box):
            x0, y0, w, h = box
            return moto_full.crop((x0, y0, x0 + w, y0 + h))

    moto = _Crop()
    variants = {
        "jpeg_444": (moto.crop((0, 0, 121, 91)), dict(quality=85, subsampling=0)),
        "jpeg_422": (moto.crop((100, 50, 117, 83)), dict(quality=75, subsampling=1)),
        "jpeg_progressive": (moto.crop((200, 100, 131, 97)), dict(quality=80, progressive=True)),
        "jpeg_gray": (moto.crop((50, 150, 99, 71)).convert("L"), dict(quality=90)),
    }
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    variants["jpeg_exif_rotated"] = (moto.crop((10, 10, 90, 60)), dict(quality=90, exif=exif))
    # A 300x3 strip and a 28x28 square: at process_res 28 they become 28x1 and 28x28, so the batch crop
    # offset (28-1)/2 = 13.5 rounds to 14 in torchvision but K shifts by 27//2 = 13.
    save_png_rgb(d / "strip.png", np.ascontiguousarray(np.asarray(moto_full)[100:103, 50:350]))
    out["strip"] = "inputs/strip.png"
    save_png_rgb(d / "square.png", np.ascontiguousarray(np.asarray(moto_full)[150:178, 200:228]))
    out["square"] = "inputs/square.png"
    for name, (im, kw) in variants.items():
        tmp = d / f"{name}.tmp.jpg"
        im.save(tmp, **kw)
        os.replace(tmp, d / f"{name}.jpg")
        out[name] = f"inputs/{name}.jpg"
    return out


def make_load_refs(inputs: dict) -> list:
    cases = []
    for name, rel in inputs.items():
        img = Image.open(ROOT / rel)
        if img.mode == "RGB" and img.format == "PNG":
            continue  # identity conversion; the pipeline cases cover these files
        ref = np.asarray(img.convert("RGB"))
        out = f"load/{name}.png"
        save_png_rgb(ROOT / out, np.ascontiguousarray(ref))
        cases.append({"input": rel, "pil_mode": img.mode, "rgb": out})
    return cases


def make_kernel_refs(inputs: dict) -> list:
    """cv2.resize on photo crops. (input, crop x0,y0,w,h, dst w,h, interp)."""
    specs = [
        # INTER_CUBIC: IPP path (both source sides >= 4)
        ("moto", (0, 0, 100, 75), (173, 131), "cubic"),    # fractional up
        ("moto", (50, 40, 64, 48), (128, 96), "cubic"),    # 2x up
        ("moto", (120, 60, 33, 25), (99, 75), "cubic"),    # 3x up
        ("moto", (10, 10, 200, 150), (131, 97), "cubic"),  # fractional down
        ("moto", (10, 10, 200, 150), (100, 75), "cubic"),  # 2x down
        ("moto", (30, 20, 121, 91), (160, 70), "cubic"),   # up in x, down in y
        ("astronaut", (0, 0, 97, 63), (141, 98), "cubic"),
        ("astronaut", (60, 50, 140, 112), (140, 126), "cubic"),  # one side equal, other up
        ("chelsea", (0, 0, 223, 167), (224, 168), "cubic"),     # +1 px, border heavy
        ("chelsea", (20, 30, 101, 73), (98, 70), "cubic"),
        ("coffee", (0, 0, 250, 166), (252, 168), "cubic"),
        ("coffee", (100, 50, 37, 29), (140, 98), "cubic"),
        ("coffee", (5, 5, 4, 4), (9, 9), "cubic"),          # smallest IPP source
        ("astronaut", (40, 40, 30, 30), (1, 1), "cubic"),
        # INTER_CUBIC: OpenCV fixed-point fallback (a source side < 4)
        ("moto", (200, 100, 3, 3), (9, 9), "cubic"),
        ("moto", (210, 110, 2, 5), (7, 11), "cubic"),
        ("moto", (220, 120, 1, 1), (3, 3), "cubic"),
        ("chelsea", (100, 100, 3, 10), (9, 20), "cubic"),
        ("chelsea", (110, 90, 10, 3), (21, 8), "cubic"),
        ("coffee", (60, 60, 3, 40), (11, 56), "cubic"),
        # INTER_AREA
        ("moto", (10, 10, 200, 150), (131, 97), "area"),   # fractional down
        ("moto", (10, 10, 200, 150), (100, 75), "area"),   # 2x2 integer
        ("moto", (0, 0, 198, 150), (66, 50), "area"),      # 3x3 integer
        ("moto", (0, 0, 200, 150), (100, 50), "area"),     # 2x3 integer
        ("moto", (0, 0, 150, 120), (150, 60), "area"),     # 1x2 integer
        ("astronaut", (0, 0, 257, 193), (98, 70), "area"),
        ("astronaut", (0, 0, 140, 105), (140, 98), "area"),  # one side equal
        ("chelsea", (0, 0, 223, 167), (111, 83), "area"),
        ("chelsea", (3, 3, 97, 61), (14, 14), "area"),
        ("coffee", (0, 0, 250, 166), (1, 1), "area"),
        ("coffee", (0, 0, 64, 48), (100, 70), "area"),     # enlarging: bilinear fallback
        ("coffee", (10, 10, 90, 60), (120, 42), "area"),   # up in x, down in y
        ("coffee", (0, 0, 3, 2), (5, 4), "area"),
    ]
    cases = []
    for i, (name, (x0, y0, w, h), (dw, dh), interp) in enumerate(specs):
        src = np.asarray(Image.open(ROOT / inputs[name]).convert("RGB"))[y0:y0 + h, x0:x0 + w]
        assert src.shape == (h, w, 3)
        flag = cv2.INTER_CUBIC if interp == "cubic" else cv2.INTER_AREA
        ref = cv2.resize(np.ascontiguousarray(src), (dw, dh), interpolation=flag)
        out = f"kernels/k{i:02d}_{interp}.png"
        save_png_rgb(ROOT / out, ref)
        cases.append({"input": inputs[name], "crop": [x0, y0, w, h], "dst": [dw, dh], "interp": interp, "out": out})
    return cases


def content_hash(arr: np.ndarray) -> str:
    """sum_i (v_i + 1) * splitmix64(i) mod 2^64 over the row-major bytes (tests/preprocess.rs mirrors it)."""
    v = arr.reshape(-1).astype(np.uint64)
    with np.errstate(over="ignore"):
        z = (np.arange(v.size, dtype=np.uint64) + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
        h = np.sum((v + np.uint64(1)) * z, dtype=np.uint64)
    return f"{int(h):016x}"


def make_kernel_sweep(inputs: dict) -> list:
    """Many more size pairs on the whole photo crops, recorded as content hashes to keep the fixtures small."""
    rng = np.random.default_rng(2024)
    cases = []
    for name in ("moto", "astronaut", "chelsea", "coffee"):
        src = np.asarray(Image.open(ROOT / inputs[name]).convert("RGB"))
        h, w = src.shape[:2]
        for _ in range(40):
            dw = int(rng.integers(1, 2 * w + 1))
            dh = int(rng.integers(1, 2 * h + 1))
            for interp, flag in (("cubic", cv2.INTER_CUBIC), ("area", cv2.INTER_AREA)):
                ref = cv2.resize(src, (dw, dh), interpolation=flag)
                cases.append({"input": inputs[name], "dst": [dw, dh], "interp": interp, "hash": content_hash(ref)})
    return cases


def synthetic_k(path: Path, i: int) -> np.ndarray:
    w, h = Image.open(path).size
    return np.array([[1.15 * w + i, 0.0, w / 2 + 3.3], [0.0, 1.05 * w - i, h / 2 - 2.7], [0.0, 0.0, 1.0]], np.float64)


def run_reference(paths, ks, process_res, method, uint8: bool):
    proc = InputProcessor()
    if uint8:
        # The reference path itself, with only the final ToTensor+Normalize swapped for a uint8 CHW tensor.
        proc._normalize_image = lambda img: torch.from_numpy(np.array(img)).permute(2, 0, 1).contiguous()
    x, _, k_out = proc([str(p) for p in paths], None, ks, process_res, method, sequential=True)
    assert x.ndim == 4, x.shape  # [N, 3, H, W]; the API adds the batch axis before the network
    return x.unsqueeze(0), k_out


def make_pipeline_refs(inputs: dict) -> list:
    specs = []
    for res in (98, 140):
        for m in ("upper_bound_resize", "upper_bound_crop", "lower_bound_resize", "lower_bound_crop"):
            specs.append((["moto"], res, m, True, res == 98))
    specs += [
        (["moto"], 280, "upper_bound_resize", True, False),
        (["moto"], 280, "lower_bound_crop", True, False),
        (["astronaut"], 140, "upper_bound_crop", True, False),
        (["astronaut"], 140, "lower_bound_resize", True, False),
        (["chelsea"], 140, "upper_bound_resize", True, False),
        (["chelsea"], 140, "lower_bound_crop", True, False),
        (["coffee"], 364, "upper_bound_resize", True, False),  # bicubic enlargement, then area
        (["coffee"], 224, "lower_bound_crop", True, False),    # bicubic enlargement, then crop
        (["coffee"], 166, "lower_bound_resize", True, False),  # bound side already equal: no first resize
        (["moto", "astronaut", "chelsea"], 140, "upper_bound_resize", True, False),  # mixed sizes
        (["moto", "coffee"], 98, "lower_bound_crop", False, False),                 # mixed, no K
        (["gray", "rgba", "rgb16"], 98, "upper_bound_resize", True, False),          # odd formats
        (["photo_jpeg"], 140, "lower_bound_resize", True, False),                    # JPEG input
        (["strip", "square"], 28, "upper_bound_resize", True, True),                 # odd batch-crop offset
    ]
    cases = []
    for ci, (names, res, method, with_k, store_tensor) in enumerate(specs):
        paths = [ROOT / inputs[n] for n in names]
        ks = np.stack([synthetic_k(p, i) for i, p in enumerate(paths)]) if with_k else None
        x_u8, k_out = run_reference(paths, ks, res, method, uint8=True)
        x_f32, k_out2 = run_reference(paths, ks, res, method, uint8=False)
        assert x_u8.dtype == torch.uint8 and x_f32.dtype == torch.float32
        # Self-check: the reference's normalisation of the uint8 views is the float output.
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1)
        assert torch.equal((x_u8.float().div(255) - mean) / std, x_f32), "normalisation order assumption broken"
        views = []
        for v in range(x_u8.shape[1]):
            out = f"pipeline/p{ci:02d}_v{v}.png"
            save_png_rgb(ROOT / out, x_u8[0, v].permute(1, 2, 0).numpy())
            views.append(out)
        case = {
            "inputs": [inputs[n] for n in names],
            "process_res": res,
            "method": method,
            "shape": list(x_u8.shape),
            "views": views,
        }
        if with_k:
            case["intrinsics_in"] = ks.tolist()
            case["intrinsics_out_f32"] = k_out.double().tolist()
            assert torch.equal(k_out, k_out2)
        if store_tensor:
            rel = f"pipeline/p{ci:02d}_tensor.safetensors"
            tmp = ROOT / (rel + ".tmp")
            save_file({"x": x_f32.numpy()}, str(tmp))
            os.replace(tmp, ROOT / rel)
            case["tensor"] = rel
        cases.append(case)
    return cases


def make_pipeline_hashed(inputs: dict) -> list:
    """The default process_res 504 (and 518) on the photo crops, all methods, views recorded as content hashes."""
    cases = []
    for names in (["moto"], ["astronaut"], ["chelsea", "coffee"]):
        for res in (504, 518):
            for method in ("upper_bound_resize", "upper_bound_crop", "lower_bound_resize", "lower_bound_crop"):
                paths = [ROOT / inputs[n] for n in names]
                ks = np.stack([synthetic_k(p, i) for i, p in enumerate(paths)])
                x_u8, k_out = run_reference(paths, ks, res, method, uint8=True)
                cases.append({
                    "inputs": [inputs[n] for n in names],
                    "process_res": res,
                    "method": method,
                    "shape": list(x_u8.shape),
                    "view_hashes": [content_hash(x_u8[0, v].permute(1, 2, 0).contiguous().numpy()) for v in range(x_u8.shape[1])],
                    "intrinsics_in": ks.tolist(),
                    "intrinsics_out_f32": k_out.double().tolist(),
                })
    return cases


def main():
    ROOT.mkdir(parents=True, exist_ok=True)
    inputs = make_inputs()
    manifest = {
        "generator": "scripts/make_preprocess_fixtures.py",
        "versions": {
            "opencv": cv2.__version__,
            "ipp": cv2.ipp.getIppVersion(),
            "pillow": Image.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
            "scikit-image": skimage.__version__,
            "python": sys.version.split()[0],
        },
        "load": make_load_refs(inputs),
        "kernels": make_kernel_refs(inputs),
        "kernel_sweep": make_kernel_sweep(inputs),
        "pipeline": make_pipeline_refs(inputs),
        "pipeline_hashed": make_pipeline_hashed(inputs),
    }
    write_atomic(ROOT / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
    total = sum(p.stat().st_size for p in ROOT.rglob("*") if p.is_file())
    print(f"wrote {ROOT} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
