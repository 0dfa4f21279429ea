#!/usr/bin/env python3
"""Times the pieces of one DA3 backbone block in torch, the shapes `nodrift3r bench --ops` times.

Run it with the reference venv's python (a venv outside the repo with torch), same threads as ours:
    python scripts/bench_ops_reference.py --views 12 --threads 2
ViT-L sizes by default (--dim 1024 --heads 16); the block is the DINOv2 pre-norm block with QK-norm, no RoPE.
"""
import argparse
import time

import torch
import torch.nn.functional as F


def best_of(repeats, f):
    f()
    best = float("inf")
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", default="12")
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--dim", type=int, default=1024)
    ap.add_argument("--heads", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    d, nh = args.dim, args.heads
    hd, hidden = d // nh, 4 * d
    tokens = 1 + (args.res // 14) ** 2
    w = {k: torch.randn(*s) * 0.02 for k, s in dict(qkv=(3 * d, d), proj=(d, d), fc1=(hidden, d), fc2=(d, hidden)).items()}
    bias = {k: torch.zeros(v.shape[0]) for k, v in w.items()}
    ones, zeros, gamma = torch.ones(d), torch.zeros(d), torch.ones(d)
    qk_w, qk_b = torch.ones(hd), torch.zeros(hd)

    def block(x):
        b, n, c = x.shape
        y = F.layer_norm(x, (d,), ones, zeros, 1e-6)
        q, k, v = F.linear(y, w["qkv"], bias["qkv"]).reshape(b, n, 3, nh, hd).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = F.layer_norm(q, (hd,), qk_w, qk_b, 1e-5), F.layer_norm(k, (hd,), qk_w, qk_b, 1e-5)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, c)
        x = x + F.linear(a, w["proj"], bias["proj"]) * gamma
        y = F.layer_norm(x, (d,), ones, zeros, 1e-6)
        return x + F.linear(F.gelu(F.linear(y, w["fc1"], bias["fc1"])), w["fc2"], bias["fc2"]) * gamma

    with torch.no_grad():
        for views in [int(v) for v in args.views.split(",")]:
            x = torch.randn(views, tokens, d)
            h = torch.randn(views, tokens, hidden)
            q = torch.randn(views, nh, tokens, hd)
            qj = q.reshape(1, nh, views * tokens, hd)
            rows = [
                ("block per view", lambda: block(x)),
                ("block across views", lambda: block(x.reshape(1, views * tokens, d))),
                ("qkv", lambda: F.linear(x, w["qkv"], bias["qkv"])),
                ("proj", lambda: F.linear(x, w["proj"], bias["proj"])),
                ("fc1", lambda: F.linear(x, w["fc1"], bias["fc1"])),
                ("fc2", lambda: F.linear(h, w["fc2"], bias["fc2"])),
                ("gelu", lambda: F.gelu(h)),
                ("layernorm", lambda: F.layer_norm(x, (d,), ones, zeros, 1e-6)),
                ("attention per view", lambda: F.scaled_dot_product_attention(q, q, q)),
                ("attention across views", lambda: F.scaled_dot_product_attention(qj, qj, qj)),
            ]
            for name, f in rows:
                print(f"reference ops, {views} views: {name:24} {best_of(args.repeats, f) * 1e3:9.2f} ms")


if __name__ == "__main__":
    main()
