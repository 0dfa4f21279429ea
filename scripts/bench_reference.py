"""Time the reference DA3 package on the shapes `nodrift3r bench` uses (random weights, fp32, CPU).

    python scripts/bench_reference.py --preset da3-large --views 6,12,24 --res 224 --threads 2

Prints one line per view count: total, backbone, head (DualDPT) and camera decoder times (best of --repeats),
and the process's peak RSS. Run it next to `nodrift3r bench` on the same machine with the same threads.
`python` is the reference venv outside the repo (depth-anything-3 0.1.1, torch CPU).
"""

import argparse
import resource
import time

from reference_env import require_pinned_torch

require_pinned_torch()  # before the first torch import: names the pin instead of an import error

import torch

from depth_anything_3.api import DepthAnything3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="da3-large")
    ap.add_argument("--views", default="6,12,24")
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = DepthAnything3(model_name=args.preset).model.eval().float()
    side = args.res // 14 * 14
    for s in [int(v) for v in args.views.split(",")]:
        x = torch.randn(1, s, 3, side, side)
        best = None
        for _ in range(args.repeats):
            with torch.no_grad():
                t0 = time.perf_counter()
                feats, _ = net.backbone(x, cam_token=None, export_feat_layers=[], ref_view_strategy="saddle_balanced")
                t1 = time.perf_counter()
                out = net._process_depth_head(feats, side, side)
                t2 = time.perf_counter()
                out = net._process_camera_estimation(feats, side, side, out)
                t3 = time.perf_counter()
            run = (t3 - t0, t1 - t0, t2 - t1, t3 - t2)
            if best is None or run[0] < best[0]:
                best = run
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"reference {args.preset} {s} views x {side}x{side}: total {best[0]:.2f}s "
              f"(backbone {best[1]:.2f}s, head {best[2]:.2f}s, pose {best[3]:.2f}s), peak RSS {peak:.2f} GiB (process max)")


if __name__ == "__main__":
    main()
