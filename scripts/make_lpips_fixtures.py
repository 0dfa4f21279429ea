#!/usr/bin/env python3
"""LPIPS parity fixture: distances and input gradients from the official `lpips` package.

    python scripts/make_lpips_fixtures.py [--weights DIR] [--out fixtures/lpips/pairs.safetensors]

Needs torch, lpips==0.1.4, numpy, Pillow and safetensors (a venv outside the repo; Debian's CPU
python3-torch 1.13.1 works). DIR holds alex.safetensors / vgg.safetensors from
scripts/fetch_lpips_weights.sh (default: the same lookup as nodrift3r: $NODRIFT3R_LPIPS_DIR, else
$XDG_CACHE_HOME/nodrift3r/lpips, else ~/.cache/nodrift3r/lpips).

The oracle is `lpips.LPIPS(net=..., pretrained=True, pnet_rand=True)`: its v0.1 linear heads come from
the package itself; the random trunk is then overwritten with the converted torchvision backbone, so
nothing is downloaded. It runs in float64 (`model.double()`), on crops of the Middlebury Motorcycle
pair in fixtures/motorcycle (values in [0,1], `normalize=True`). For every batch and net it records
the distances [N] and d(sum of the distances)/d(img0) (each distance depends on its own pair only, so
this is the per-pair gradient). Images are stored as u8 (exact), gradients and distances as f64.
"""
import argparse
import json
import os

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file
from safetensors.torch import load_file

import lpips

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def default_weights_dir():
    d = os.environ.get("NODRIFT3R_LPIPS_DIR")
    if d:
        return d
    x = os.environ.get("XDG_CACHE_HOME", "")
    base = x if x.startswith("/") else os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "nodrift3r", "lpips")


def load_rgb(name):
    return np.asarray(Image.open(os.path.join(REPO, "fixtures", "motorcycle", name)).convert("RGB"))  # [H, W, 3] u8


def crop(img, y, x, h, w):
    return img[y:y + h, x:x + w].transpose(2, 0, 1).copy()  # [3, h, w]


def mild_distortion(chw_u8, seed=0):
    """A small blur + gain + noise, re-quantised to u8: LPIPS of a near-copy (the loss's regime late in training)."""
    rng = np.random.default_rng(seed)
    x = chw_u8.astype(np.float64)
    k = np.array([0.25, 0.5, 0.25])
    pad = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
    x = sum(k[i] * pad[:, i:i + x.shape[1], 1:-1] for i in range(3))
    pad = np.pad(x, ((0, 0), (0, 0), (1, 1)), mode="edge")
    x = sum(k[i] * pad[:, :, i:i + x.shape[2]] for i in range(3))
    x = 1.04 * x - 3.0 + rng.normal(0.0, 2.0, x.shape)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def make_model(net, weights_dir, dtype):
    model = lpips.LPIPS(net=net, pretrained=True, pnet_rand=True, verbose=False)
    sd = load_file(os.path.join(weights_dir, f"{net}.safetensors"))
    # the heads in the converted file must be the package's own v0.1 heads, bit for bit
    for j in range(5):
        ours, theirs = sd[f"lin{j}.model.1.weight"], model.state_dict()[f"lin{j}.model.1.weight"]
        assert torch.equal(ours, theirs), f"{net} lin{j} differs from lpips==0.1.4's head"
    trunk = {k[len("net."):]: v for k, v in sd.items() if k.startswith("net.")}
    model.net.load_state_dict(trunk, strict=True)
    model.eval()
    return model.to(dtype)


def run(model, img0_u8, img1_u8, dtype):
    a = torch.from_numpy(img0_u8).to(dtype) / 255.0
    b = torch.from_numpy(img1_u8).to(dtype) / 255.0
    a.requires_grad_(True)
    d = model(a, b, normalize=True).reshape(-1)  # [N]
    d.sum().backward()
    return d.detach().numpy(), a.grad.numpy()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=default_weights_dir())
    ap.add_argument("--out", default=os.path.join(REPO, "fixtures", "lpips", "pairs.safetensors"))
    args = ap.parse_args()
    torch.set_num_threads(max(1, os.cpu_count() or 1))

    left, right = load_rgb("left.png"), load_rgb("right.png")  # 370x250
    batches = {
        # name: (img0 [N,3,H,W], img1, description)
        "sq": (
            np.stack([crop(left, 90, 150, 64, 64), crop(left, 150, 60, 64, 64)]),
            np.stack([crop(right, 90, 150, 64, 64), mild_distortion(crop(left, 150, 60, 64, 64))]),
            "64x64: [left vs right at (y=90, x=150); left at (150, 60) vs its mild distortion]",
        ),
        "rect": (
            crop(left, 40, 220, 48, 80)[None], crop(right, 40, 220, 48, 80)[None],
            "48x80 (H x W): left vs right at (y=40, x=220)",
        ),
        "odd": (
            crop(right, 170, 250, 50, 78)[None], crop(left, 170, 250, 50, 78)[None],
            "50x78: right vs left at (y=170, x=250) (odd pooled sizes; W != H mod 4)",
        ),
    }
    tensors, meta = {}, {}
    for name, (i0, i1, desc) in batches.items():
        tensors[f"{name}.img0"] = i0
        tensors[f"{name}.img1"] = i1
        meta[name] = desc
    for net in ["alex", "vgg"]:
        m64 = make_model(net, args.weights, torch.float64)
        m32 = make_model(net, args.weights, torch.float32)
        for name, (i0, i1, _) in batches.items():
            d, g = run(m64, i0, i1, torch.float64)
            d32, g32 = run(m32, i0, i1, torch.float32)
            tensors[f"{net}.{name}.dist"] = d.astype(np.float64)
            tensors[f"{net}.{name}.grad"] = g.astype(np.float64)
            tensors[f"{net}.{name}.dist_f32"] = d32.astype(np.float64)
            gerr = np.abs(g32 - g).max() / np.abs(g).max()
            print(f"{net} {name}: dist {d.tolist()}  (torch f32: rel {np.abs(d32 - d).max() / np.abs(d).max():.2e}, "
                  f"grad {gerr:.2e})  |grad|max {np.abs(g).max():.3e}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, args.out, metadata={
        "made_by": "scripts/make_lpips_fixtures.py",
        "oracle": f"lpips=={lpips.__version__ if hasattr(lpips, '__version__') else '0.1.4'} torch=={torch.__version__} float64",
        "batches": json.dumps(meta),
    })
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes)")


if __name__ == "__main__":
    main()
