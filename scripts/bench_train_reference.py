"""Time, in PyTorch, the RGC training step that `nodrift3r bench --train` times (random weights, fp32, CPU).

    python scripts/bench_train_reference.py --preset da3-large --views 6,12 --res 224 --threads 2
    nodrift3r bench --train --preset da3-large --views 6,12 --res 224 --threads 2      # the Rust side

`python` is the reference venv outside the repo (depth-anything-3 0.1.1, torch 2.15.0 run on the CPU). Run both on
the same machine with the same threads. One line per view count on stdout, in the layout of `format_train_row`
(src/bench.rs): total, the forward stages (backbone, head, pose, gaussian head, render, losses), backward (split into
the time inside checkpointed pieces per stage -- backbone blocks, head views -- and the rest), RSS once
the forward and its graph are built, and the peak RSS of that view count (VmHWM, reset per view count as ours does)
with the process maximum (ru_maxrss) beside it. Best of --repeats by total.

What is built (src/bench.rs `run_train_step`, src/model/rgc.rs, src/train/objective.rs mirrored):
  - the package's own network of --preset (`DepthAnything3(model_name=...).model`: DinoV2 backbone, DualDPT head,
    camera decoder; the camera encoder is built but unused, as in ours), every parameter drawn as our
    `RandomWeights::new(0, 0.02)` draws it: N(0, 0.02^2) (Irwin-Hall of 4 uniforms), 1 + that for LayerScale
    `gamma` and rank-1 `*norm*.weight`;
  - a fresh Gaussian head: the package's `depth_anything_3.model.gsdpt.GSDPT` (a `DPT` without token norm, with
    UV embedding and the image merger) with the main head's sizes, read off the built DualDPT (da3-large: dim_in
    2048, features 256, out_channels [256, 512, 1024, 1024]; da3-small: 768, 64, [48, 96, 192, 384]) and
    output_dim 11 = `fresh_head_output_dim(RgcConfig{sh_degree 0, colour_residual true, skip_channels 0})`
    (scale 3 + quaternion 4 + SH 3 + opacity logit 1); the package's GaussianAdapter is not used (ours has none);
  - RGC Gaussians in torch as `rgc_gaussians` builds them: the ray map upsampled with the extrapolating half-pixel
    matrices, centres o + D d, scales exp(clamp(f_s, +-20)) D (pixel footprint), rotation normalize(f_q + [1,0,0,0]),
    SH degree 0 with the input pixel's colour as DC base (ImageNet statistics undone), opacity sigmoid(f_a);
  - cameras from the camera decoder's pose encoding (the package's `pose_encoding_to_extri_intri`, inverted to
    w2c; differentiable, intrinsics constants of the step as in ours), reference view "first" (ours: First);
  - the context views rendered by gsplat's rules in torch (splat-wgpu's defaults: eps2d 0.3, near 0.01, 3.33-sigma
    opacity-aware extent, Jacobian clamp 0.3, alpha in [1/255, 0.999], stop at T <= 1e-4, black background, 16x16
    tiles, tile lists trimmed by splat-wgpu's `tile_hit`): the projection is vectorised torch (autograd), the
    compositor runs padded chunks of tiles through tile_blend.py's rules (shared with bench_gsplat_rules.py, which
    needs gsplat itself; the reference venv has none) as an autograd Function whose backward recomputes each chunk
    (our CPU rasterizer keeps its forward state instead). gsplat has no CPU rasterizer, so this stage times a torch
    emulation of the rules, not a production CPU renderer;
  - loss L_rgb on the context views: MSE + 0.05 LPIPS-VGG (our `LossWeights::default()`); L_cam and L_ray are off
    as in ours (no ground-truth poses or rays). LPIPS: the official v0.1 VGG16 + linear heads, loaded from
    vgg.safetensors in our LPIPS folder ($NODRIFT3R_LPIPS_DIR, else $XDG_CACHE_HOME/nodrift3r/lpips, else
    ~/.cache/nodrift3r/lpips; scripts/fetch_lpips_weights.sh), frozen; if the file is absent, random weights of
    the same architecture (the timing is what matters) -- but then ours drops the term, so compare with
    `--lpips none` (ours: NODRIFT3R_LPIPS_DIR=/nonexistent, which makes it skip LPIPS);
  - activation checkpointing as ours: every backbone block (torch.utils.checkpoint, non-reentrant), and each view
    of each DPT head (ours checkpoints the heads per view when training; --no-head-checkpoint turns that off);
  - the backward over every parameter (loss.backward()).

Without LPIPS on both sides:
    python scripts/bench_train_reference.py --lpips none ...
    NODRIFT3R_LPIPS_DIR=/nonexistent nodrift3r bench --train ...
`bench --train` runs each view count once (it ignores --repeats), so keep --repeats 1 for a like-for-like figure.
`bench --train` cannot leave the rendering out, hence the torch renderer here.

Not matched: the reference DualDPT also runs the three unused aux levels' output_conv1_aux (ours skips them: they
do not reach the outputs); random values differ from ours, so the rendered geometry (how many Gaussians land on
screen, list lengths) is alike only in distribution: the render line on stderr gives the tile intersections. With
random weights the predicted cameras are degenerate (fov = relu(~0), so a focal length up to (W/2)/1e-6, and
centres ~0.05 from the camera, many behind it): typically nothing lands on screen, the render stage is then nearly
free and the loss has a zero gradient -- the backward still runs through the whole graph, as candle's does.
"""

import argparse
import math
import os
import resource
import sys
import time

from reference_env import require_pinned_torch

require_pinned_torch()  # before the first torch import: names the pin instead of an import error

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from depth_anything_3.api import DepthAnything3
from depth_anything_3.model.gsdpt import GSDPT
from depth_anything_3.model.utils.transform import pose_encoding_to_extri_intri

from tile_blend import ALPHA_MIN, TILE, blend, pixel_centres

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SH_C0 = 0.28209479177387814
MAX_LOG_SCALE = 20.0
LOSS_MSE, LOSS_LPIPS = 1.0, 0.05
# splat-wgpu RenderOptions::default() (tile size and alpha rules: tile_blend.py)
EPS2D, NEAR, FAR = 0.3, 0.01, 1e10
EXTENT_SIGMA, JACOBIAN_CLAMP = 3.33, 0.3
# compositor chunks: at most this many elements in one [tiles, 256 pixels, list] tensor
CHUNK_ELEMS = 1 << 22
GIB = float(1 << 30)


# ---------------------------------------------------------------------------------------------------------------
# model


def random_init_(module, std=0.02, seed=0):
    """Our RandomWeights: N(0, std^2) by Irwin-Hall (4 uniforms), 1 + that for gammas and rank-1 norm weights."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            z = torch.rand((p.numel(), 4), generator=g).sum(1) - 2.0
            v = (z * (std * 1.732)).reshape(p.shape)
            unit = name.endswith("gamma") or (p.dim() == 1 and "norm" in name and name.endswith("weight"))
            p.copy_(v + 1.0 if unit else v)


# Backward time per stage, measured as ours measures it (src/model/checkpoint.rs `backward_stage_times`): the time
# inside checkpointed pieces (a backbone block, one view of a head), from the moment the gradient of a piece's
# outputs arrives to the moment the gradients of its inputs are complete; everything between pieces is "rest".
# Tensor hooks record those two moments: `enter` on each output of a piece, `leave` on each of its inputs.
BACKWARD_EVENTS = []


def mark(t, stage, kind):
    if torch.is_grad_enabled() and t.requires_grad:
        t.register_hook(lambda grad: BACKWARD_EVENTS.append((time.perf_counter(), stage, kind)))
    return t


def backward_stage_times(start, end):
    """[(stage, seconds)] in the order stages were first reached, then "rest": each gap between two events goes to
    the stage whose piece the later event leaves, every other gap to the rest."""
    events = sorted(BACKWARD_EVENTS)
    times, order = {}, []
    clock = start
    for t, stage, kind in events:
        if kind == "leave":
            if stage not in times:
                times[stage] = 0.0
                order.append(stage)
            times[stage] += t - clock
        clock = t
    inside = sum(times.values())
    return [(name, times[name]) for name in order] + [("rest", (end - start) - inside)]


class CheckpointedBlock(torch.nn.Module):
    """A backbone block whose activations are recomputed in the backward (ours: `run_block`)."""

    def __init__(self, blk):
        super().__init__()
        self.blk = blk

    def forward(self, x, pos=None, attn_mask=None):
        if not torch.is_grad_enabled():
            return self.blk(x, pos=pos, attn_mask=attn_mask)
        # a view of its own for the input: x is also the previous block's output, whose `enter` hook must come after
        y = checkpoint(self.blk, mark(x.view_as(x), "backbone", "leave"), pos, attn_mask, use_reentrant=False)
        return mark(y, "backbone", "enter")


def head_sizes(head):
    """(dim_in, features, out_channels) of a built DPT/DualDPT."""
    return (head.projects[0].in_channels, head.scratch.layer1_rn.out_channels,
            [p.out_channels for p in head.projects])


def build(preset):
    net = DepthAnything3(model_name=preset).model.float()
    if not hasattr(net, "backbone") or not hasattr(net, "head"):
        raise SystemExit(f"{preset}: nested models cannot be trained as RGC models")
    dim_in, features, out_channels = head_sizes(net.head)
    gs_head = GSDPT(dim_in=dim_in, output_dim=3 + 4 + 3 + 1, features=features, out_channels=out_channels)
    net.gs_head, net.gs_adapter = None, None  # da3-giant's own head is replaced by the fresh one, as in ours
    random_init_(net, seed=0)
    random_init_(gs_head, seed=1)
    vit = net.backbone.pretrained
    for i in range(len(vit.blocks)):
        vit.blocks[i] = CheckpointedBlock(vit.blocks[i])
    net.train(), gs_head.train()
    return net, gs_head, (dim_in, features, out_channels)


def run_head(stage, head, feats, h, w, per_view_checkpoint, images=None):
    """A DPT head's `_forward_impl` over the views: one checkpointed view at a time (ours: `run_chunked` when
    training), or all views at once. Returns the output dict's values, concatenated over the views."""
    n = feats[0].shape[0]

    def piece(*ins):
        kw = {"images": ins[4]} if images is not None else {}
        return tuple(head._forward_impl(list(ins[:4]), h, w, 0, **kw).values())

    if not per_view_checkpoint:
        return piece(*feats, *([images] if images is not None else []))
    outs = []
    for v in range(n):
        ins = [mark(f[v:v + 1], stage, "leave") for f in feats] + ([images[v:v + 1]] if images is not None else [])
        outs.append(tuple(mark(o, stage, "enter") for o in checkpoint(piece, *ins, use_reentrant=False)))
    return tuple(torch.cat(parts, 0) for parts in zip(*outs))


# ---------------------------------------------------------------------------------------------------------------
# RGC lifting (src/model/lifting.rs, src/model/rgc.rs)


def linear_resize_matrix(n_in, n_out):
    m = torch.zeros(n_out, n_in)
    for o in range(n_out):
        src = (o + 0.5) * n_in / n_out - 0.5
        i0 = min(max(math.floor(src), 0), n_in - 2)
        frac = src - i0
        m[o, i0], m[o, i0 + 1] = 1.0 - frac, frac
    return m


def upsample_rays(ray, height, width):
    v, h, w, c = ray.shape
    if (h, w) == (height, width):
        return ray
    rows = linear_resize_matrix(h, height) @ ray.reshape(v, h, w * c)
    cols = linear_resize_matrix(w, width) @ rows.reshape(v * height, w, c)
    return cols.reshape(v, height, width, c)


def pixel_footprint(dense):
    _, h, w, _ = dense.shape
    d = dense[..., :3]
    norm = lambda t: ((t * t).sum(-1) + 1e-16).sqrt()  # noqa: E731
    across = norm(d[:, :, w - 1] - d[:, :, 0]).mean(1) / (w - 1)
    down = norm(d[:, h - 1] - d[:, 0]).mean(1) / (h - 1)
    return 0.5 * (across + down)


def rgc_gaussians(raw_gs, raw_conf, ray, depth, images):
    """Fresh-head RGC Gaussians (sh_degree 0, colour residual): means, wxyz quats, scales, opacities [N], SH DC [N, 3]."""
    v, h, w = depth.shape
    dense = upsample_rays(ray, h, w)
    means = (dense[..., 3:] + dense[..., :3] * depth[..., None]).reshape(-1, 3)
    foot = pixel_footprint(dense).reshape(v, 1, 1, 1)
    scales = torch.exp(raw_gs[..., 0:3].clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE)) * depth[..., None] * foot
    q = raw_gs[..., 3:7] + torch.tensor([1.0, 0.0, 0.0, 0.0])
    rot = q / ((q * q).sum(-1, keepdim=True).sqrt() + 1e-8)
    mean = torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    rgb = (images * std + mean).permute(0, 2, 3, 1)
    sh = raw_gs[..., 7:10] + (rgb - 0.5) / SH_C0
    return means, rot.reshape(-1, 4), scales.reshape(-1, 3), raw_conf.reshape(-1), sh.reshape(-1, 3)


# ---------------------------------------------------------------------------------------------------------------
# rendering by gsplat's rules (splat-wgpu's defaults)


def quat_to_rotmat(q):
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def _project_kept(pc, q, s, o, sh, rw, k, width, height):
    """The EWA projection (splat-wgpu cpu/project.rs) of Gaussians already in front of the camera: xy, conic,
    colour, depth and, without a graph, radius-based culling and tile rects."""
    fx, fy, cx, cy = k
    z = pc[:, 2]
    qn = q / (q * q).sum(1, keepdim=True).sqrt()
    m = quat_to_rotmat(qn) * s[:, None, :]
    covc = rw @ (m @ m.transpose(1, 2)) @ rw.T
    rz = 1.0 / z
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim = ((width - cx) / fx + JACOBIAN_CLAMP * tan_x, cx / fx + JACOBIAN_CLAMP * tan_x,
           (height - cy) / fy + JACOBIAN_CLAMP * tan_y, cy / fy + JACOBIAN_CLAMP * tan_y)
    uxc = (pc[:, 0] * rz).clamp(-lim[1], lim[0])
    uyc = (pc[:, 1] * rz).clamp(-lim[3], lim[2])
    zero = torch.zeros_like(rz)
    jac = torch.stack([fx * rz, zero, -fx * uxc * rz, zero, fy * rz, -fy * uyc * rz], -1).reshape(-1, 2, 3)
    cov2 = jac @ covc @ jac.transpose(1, 2)
    a, b, c = cov2[:, 0, 0] + EPS2D, cov2[:, 0, 1], cov2[:, 1, 1] + EPS2D
    det = a * c - b * b
    conic = torch.stack([c / det, -b / det, a / det], -1)
    xy = torch.stack([fx * pc[:, 0] * rz + cx, fy * pc[:, 1] * rz + cy], -1)
    color = torch.clamp_min(SH_C0 * sh + 0.5, 0.0)
    with torch.no_grad():
        good = (det > 0) & torch.isfinite(xy).all(1) & torch.isfinite(conic).all(1) & torch.isfinite(color).all(1)
        extent = torch.clamp_max(torch.sqrt(2.0 * torch.log(o / ALPHA_MIN)), EXTENT_SIGMA)
        ra = torch.where(good, a, torch.ones_like(a))
        rc = torch.where(good, c, torch.ones_like(c))
        radius = torch.stack([torch.ceil(extent * ra.sqrt()), torch.ceil(extent * rc.sqrt())], -1)
        tx, ty = math.ceil(width / TILE), math.ceil(height / TILE)
        rect = torch.stack([
            torch.floor(xy[:, 0] / TILE - radius[:, 0] / TILE).clamp(0, tx),
            torch.ceil(xy[:, 0] / TILE + radius[:, 0] / TILE).clamp(0, tx),
            torch.floor(xy[:, 1] / TILE - radius[:, 1] / TILE).clamp(0, ty),
            torch.ceil(xy[:, 1] / TILE + radius[:, 1] / TILE).clamp(0, ty),
        ], -1)
        rect = torch.nan_to_num(rect).long()
        good &= (xy[:, 0] + radius[:, 0] > 0) & (xy[:, 0] - radius[:, 0] < width)
        good &= (xy[:, 1] + radius[:, 1] > 0) & (xy[:, 1] - radius[:, 1] < height)
        good &= (rect[:, 1] > rect[:, 0]) & (rect[:, 3] > rect[:, 2])
    return xy, conic, color, z, good, rect


def project(means, quats, scales, opac, sh, w2c, k, width, height):
    """Projects every Gaussian into one camera with splat-wgpu's culling. Returns the kept Gaussians' xy [n, 2],
    conic [n, 3], opacity [n], colour [n, 3], depth [n] (autograd) and tile rects [n, 4]. Which Gaussians are kept
    is decided in a pass without a graph, and only those are projected with one, so the culled ones (whose
    projection may overflow) put no NaN into the backward."""
    rw, t = w2c[:, :3], w2c[:, 3]
    with torch.no_grad():
        pc = means @ rw.T + t
        z = pc[:, 2]
        keep = (torch.isfinite(means).all(1) & torch.isfinite(quats).all(1) & torch.isfinite(scales).all(1)
                & torch.isfinite(opac) & (z >= NEAR) & (z <= FAR) & ((quats * quats).sum(1) > 1e-12)
                & (opac >= ALPHA_MIN))
        i1 = keep.nonzero().squeeze(1)
        good = _project_kept(pc[i1], quats[i1], scales[i1], opac[i1], sh[i1], rw, k, width, height)[4]
        idx = i1[good]
    pc = means[idx] @ rw.T + t
    xy, conic, color, z, _, rect = _project_kept(pc, quats[idx], scales[idx], opac[idx], sh[idx], rw, k, width, height)
    return xy, conic, opac[idx], color, z, rect


@torch.no_grad()
def bin_tiles(xy, conic, opac, depth, rect, tw, th):
    """splat-wgpu's `bin`: Gaussians in depth order (ties by index), each tile of its rect that `tile_hit` keeps.
    Returns the Gaussian ids of all tile lists back to back, and each tile's count."""
    n = len(depth)
    order = torch.sort(depth, stable=True).indices
    rank = torch.empty(n, dtype=torch.long)
    rank[order] = torch.arange(n)
    keys = []
    for g0 in range(0, n, 1 << 16):  # Gaussian chunks bound the pair arrays
        g = torch.arange(g0, min(n, g0 + (1 << 16)))
        r = rect[g]
        ew, eh = r[:, 1] - r[:, 0], r[:, 3] - r[:, 2]
        cnt = ew * eh
        gid = torch.repeat_interleave(g, cnt)
        local = torch.arange(len(gid)) - torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
        rg = rect[gid]
        ewg = rg[:, 1] - rg[:, 0]
        tx_, ty_ = rg[:, 0] + local % ewg, rg[:, 2] + local // ewg
        hit = tile_hit(xy[gid], conic[gid], opac[gid], tx_, ty_)
        keys.append((ty_ * tw + tx_)[hit] * n + rank[gid[hit]])
    key = torch.sort(torch.cat(keys)).values if keys else torch.zeros(0, dtype=torch.long)
    flat = order[key % max(n, 1)]
    return flat, torch.bincount(key // max(n, 1), minlength=tw * th)


def tile_hit(xy, conic, opac, tx, ty):
    """Whether a pixel centre of tile (tx, ty) can reach alpha >= alpha_min (splat-wgpu cpu/raster.rs)."""
    x0, y0 = tx.float() * TILE + 0.5, ty.float() * TILE + 0.5
    x1, y1 = x0 + TILE - 1, y0 + TILE - 1
    mx, my = xy[:, 0], xy[:, 1]
    a, b, c = conic.unbind(-1)
    inside = (mx >= x0) & (mx <= x1) & (my >= y0) & (my <= y1)
    thr = torch.log(opac / ALPHA_MIN) + 1e-3
    sig = lambda dx, dy: 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy  # noqa: E731
    best = torch.full_like(mx, float("inf"))
    for px in (x0, x1):
        dx = mx - px
        dy = torch.minimum(torch.maximum(-(b * dx) / c, my - y1), my - y0)
        best = torch.minimum(best, sig(dx, dy))
    for py in (y0, y1):
        dy = my - py
        dx = torch.minimum(torch.maximum(-(b * dy) / a, mx - x1), mx - x0)
        best = torch.minimum(best, sig(dx, dy))
    return inside | ~(best > thr)


class TilePlan:
    """Tile lists of one view and the chunks of tiles (similar list lengths) the compositor runs at once."""

    def __init__(self, flat, counts, tw, th, width, height):
        self.flat, self.counts, self.tw, self.th, self.width, self.height = flat, counts, tw, th, width, height
        self.offsets = torch.cumsum(counts, 0) - counts
        order = [t for t in torch.argsort(counts, stable=True).tolist() if counts[t] > 0]
        self.chunks, cur = [], []
        for t in order:  # ascending counts: a chunk's list length is its last tile's
            if cur and (len(cur) + 1) * TILE * TILE * int(counts[t]) > CHUNK_ELEMS:
                self.chunks.append(torch.tensor(cur))
                cur = []
            cur.append(t)
        if cur:
            self.chunks.append(torch.tensor(cur))


def _composite(xy, conic, opac, color, plan, go=None):
    """gsplat's rules (tile_blend.py, shared with bench_gsplat_rules.py) over the plan's tile chunks, black background.
    With `go` each chunk's graph is back-propagated at once into the (leaf) inputs."""
    tw, th = plan.tw, plan.th
    tiles_img = torch.zeros(tw * th, TILE, TILE, 3)
    px, py = pixel_centres()
    if go is not None:
        gpad = torch.zeros(th * TILE, tw * TILE, 3)
        gpad[:plan.height, :plan.width] = go
        go_tiles = gpad.reshape(th, TILE, tw, TILE, 3).permute(0, 2, 1, 3, 4).reshape(th * tw, TILE, TILE, 3)
    for tiles in plan.chunks:
        cnt, off = plan.counts[tiles], plan.offsets[tiles]
        length = int(cnt.max())
        j = torch.arange(length)
        present = j[None, :] < cnt[:, None]  # [B, L]
        ids = plan.flat[(off[:, None] + j[None, :]).clamp_max(len(plan.flat) - 1)] * present
        tx, ty = (tiles % tw).float() * TILE, (tiles // tw).float() * TILE
        with torch.enable_grad() if go is not None else torch.no_grad():
            wgt, _ = blend(xy[ids], conic[ids], opac[ids], tx, ty, px, py, present)
            col = color[ids]
            img = torch.einsum("bpl,blc->bpc", wgt, col).reshape(-1, TILE, TILE, 3)  # + T_final * black
            if go is not None:
                (img * go_tiles[tiles]).sum().backward()
        tiles_img[tiles] = img.detach()
    rgb = tiles_img.reshape(th, tw, TILE, TILE, 3).permute(0, 2, 1, 3, 4).reshape(th * TILE, tw * TILE, 3)
    return rgb[:plan.height, :plan.width]


class Composite(torch.autograd.Function):
    """The compositor as an op: forward without a graph, backward recomputing each tile chunk."""

    @staticmethod
    def forward(ctx, xy, conic, opac, color, plan):
        ctx.plan = plan
        ctx.save_for_backward(xy, conic, opac, color)
        return _composite(xy, conic, opac, color, plan)

    @staticmethod
    def backward(ctx, go):
        leaves = [t.detach().requires_grad_(True) for t in ctx.saved_tensors]
        _composite(*leaves, ctx.plan, go.contiguous())
        grads = [l.grad if l.grad is not None else torch.zeros_like(l) for l in leaves]
        return (*grads, None)


def render(gaussians, w2c, ks, width, height):
    """Every view [V, H, W, 3] from every Gaussian; also the tile intersections and the Gaussians on screen."""
    tw, th = math.ceil(width / TILE), math.ceil(height / TILE)
    images, pairs, shown = [], 0, 0
    for v in range(w2c.shape[0]):
        xy, conic, opac, color, depth, rect = project(*gaussians, w2c[v], ks[v], width, height)
        flat, counts = bin_tiles(xy.detach(), conic.detach(), opac.detach(), depth.detach(), rect, tw, th)
        images.append(Composite.apply(xy, conic, opac, color, TilePlan(flat, counts, tw, th, width, height)))
        pairs, shown = pairs + len(flat), shown + len(depth)
    return torch.stack(images), pairs, shown


# ---------------------------------------------------------------------------------------------------------------
# LPIPS (official v0.1, VGG16)

VGG_CFG = [(1, 0, 3, 64), (1, 2, 64, 64), "M", (2, 5, 64, 128), (2, 7, 128, 128), "M",
           (3, 10, 128, 256), (3, 12, 256, 256), (3, 14, 256, 256), "M",
           (4, 17, 256, 512), (4, 19, 512, 512), (4, 21, 512, 512), "M",
           (5, 24, 512, 512), (5, 26, 512, 512), (5, 28, 512, 512)]
TAPS = {"net.slice1.2", "net.slice2.7", "net.slice3.14", "net.slice4.21", "net.slice5.28"}


def lpips_dir():
    """Where ours looks (src/lpips.rs `default_weights_dir`)."""
    if os.environ.get("NODRIFT3R_LPIPS_DIR"):
        return os.environ["NODRIFT3R_LPIPS_DIR"]
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    cache = xdg if os.path.isabs(xdg) else os.path.join(os.environ.get("HOME", ""), ".cache")
    return os.path.join(cache, "nodrift3r", "lpips")


class LpipsVgg:
    def __init__(self):
        path = os.path.join(lpips_dir(), "vgg.safetensors")
        self.source = path
        if os.path.isfile(path):
            from safetensors.torch import load_file
            w = load_file(path)
        else:
            self.source = f"random weights ({path} not found: ours then runs without LPIPS, use --lpips none to match)"
            g = torch.Generator().manual_seed(2)
            w = {}
            for layer in VGG_CFG:
                if layer != "M":
                    sl, idx, cin, cout = layer
                    w[f"net.slice{sl}.{idx}.weight"] = torch.randn(cout, cin, 3, 3, generator=g) * math.sqrt(2 / (9 * cin))
                    w[f"net.slice{sl}.{idx}.bias"] = torch.zeros(cout)
            for j, c in enumerate([64, 128, 256, 512, 512]):
                w[f"lin{j}.model.1.weight"] = torch.rand(1, c, 1, 1, generator=g) / c
            w["scaling_layer.shift"] = torch.tensor([-0.030, -0.088, -0.188]).reshape(1, 3, 1, 1)
            w["scaling_layer.scale"] = torch.tensor([0.458, 0.448, 0.450]).reshape(1, 3, 1, 1)
        self.w = {k: v.float().requires_grad_(False) for k, v in w.items()}

    def features(self, x):
        h = (2 * x - 1 - self.w["scaling_layer.shift"]) / self.w["scaling_layer.scale"]
        taps = []
        for layer in VGG_CFG:
            if layer == "M":
                h = F.max_pool2d(h, 2, 2)
                continue
            name = f"net.slice{layer[0]}.{layer[1]}"
            h = F.relu(F.conv2d(h, self.w[name + ".weight"], self.w[name + ".bias"], padding=1))
            if name in TAPS:
                taps.append(h)
        return taps

    def __call__(self, img0, img1):
        """LPIPS distance [N] of images [N, 3, H, W] in [0, 1]."""
        unit = lambda t: t / (torch.sqrt((t * t).sum(1, keepdim=True)) + 1e-10)  # noqa: E731
        total = 0
        for j, (a, b) in enumerate(zip(self.features(img0), self.features(img1))):
            d = (unit(a) - unit(b)) ** 2
            total = total + (d * self.w[f"lin{j}.model.1.weight"]).sum(1).mean((1, 2))
        return total


# ---------------------------------------------------------------------------------------------------------------
# the step


def proc_status_kib(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return None


def reset_peak_rss():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def train_step(net, gs_head, lpips, target, images, head_ckpt):
    """One forward (per-stage times), the loss, and its backward; returns (stages, backward, total, rss, stats)."""
    s, _, h, w = images.shape
    stages = []
    t_all = clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        stages.append((name, now - clock))
        clock = now

    feats, _ = net.backbone(images[None], cam_token=None, export_feat_layers=[], ref_view_strategy="first")
    flat = [f[0].reshape(s, *f[0].shape[2:]) for f in feats]
    lap("backbone")
    depth, _depth_conf, ray, _ray_conf = run_head("head", net.head, flat, h, w, head_ckpt)
    lap("head")
    pose_enc = net.cam_dec(feats[-1][1])  # [1, S, 9]
    lap("pose")
    raw_gs, raw_conf = run_head("gaussian head", gs_head, flat, h, w, head_ckpt, images=images)
    gaussians = rgc_gaussians(raw_gs, raw_conf, ray, depth, images)
    lap("gaussian head")
    c2w, k = pose_encoding_to_extri_intri(pose_enc, (h, w))
    rot, tr = c2w[0, :, :, :3], c2w[0, :, :, 3:]
    w2c = torch.cat([rot.transpose(1, 2), -rot.transpose(1, 2) @ tr], 2)  # [S, 3, 4]
    ks = [(float(m[0, 0]), float(m[1, 1]), float(m[0, 2]), float(m[1, 2])) for m in k[0].detach()]
    rendered, pairs, shown = render(gaussians, w2c, ks, w, h)
    lap("render")
    loss = LOSS_MSE * ((rendered - target) ** 2).mean()
    if lpips is not None:
        nchw = lambda t: t.permute(0, 3, 1, 2)  # noqa: E731
        loss = loss + LOSS_LPIPS * lpips(nchw(rendered), nchw(target)).mean()
    lap("losses")
    rss = proc_status_kib("VmRSS")
    BACKWARD_EVENTS.clear()
    tb = time.perf_counter()
    loss.backward()
    te = time.perf_counter()
    backward = (te - tb, backward_stage_times(tb, te))
    total = time.perf_counter() - t_all
    return stages, backward, total, rss, (len(gaussians[0]), shown, pairs, float(loss))


def gib(kib):
    return "n/a" if kib is None else f"{kib * 1024 / GIB:.2f} GiB"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="da3-large", help="da3-large (default), da3-small for quick checks, ...")
    ap.add_argument("--views", default="6,12")
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--lpips", choices=["vgg", "none"], default="vgg")
    ap.add_argument("--head-checkpoint", action=argparse.BooleanOptionalAction, default=True,
                    help="checkpoint each view of both DPT heads, as ours does while training (default: on)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    t = time.perf_counter()
    net, gs_head, (dim_in, features, out_channels) = build(args.preset)
    params = [p for m in (net, gs_head) for p in m.parameters()]
    lpips = LpipsVgg() if args.lpips == "vgg" else None
    print(f"built {args.preset} with random weights + a fresh GSDPT (dim_in {dim_in}, features {features}, "
          f"out_channels {out_channels}, output_dim 11) in {time.perf_counter() - t:.1f}s: "
          f"{sum(p.numel() for p in params) / 1e6:.1f}M parameters; torch {torch.__version__}, {args.threads} threads; "
          f"render: gsplat's rules in torch; LPIPS-VGG: {lpips.source if lpips else 'off (--lpips none)'}; "
          f"checkpointing: backbone blocks{', heads per view' if args.head_checkpoint else ''}", file=sys.stderr, flush=True)
    side = args.res // 14 * 14
    g = torch.Generator().manual_seed(0)
    for s in [int(v) for v in args.views.split(",")]:
        reset_peak_rss()
        target = torch.rand(s, side, side, 3, generator=g)
        images = (target.permute(0, 3, 1, 2) * 4.0 - 2.0).contiguous()
        best = None
        for _ in range(max(1, args.repeats)):
            for p in params:
                p.grad = None
            run = train_step(net, gs_head, lpips, target, images, args.head_checkpoint)
            if best is None or run[2] < best[2]:
                best = run
        for p in params:
            p.grad = None
        stages, backward, total, rss, (n, shown, pairs, loss) = best
        print(f"render: {n} Gaussians, {shown} projected on screen over {s} views, {pairs} tile intersections; "
              f"loss {loss:.4f}", file=sys.stderr, flush=True)
        peak, process_max = proc_status_kib("VmHWM"), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        st = ", ".join(f"{name} {d:.2f}s" for name, d in stages)
        backward, backward_stages = backward
        bst = " + ".join(f"{name} {d:.2f}s" for name, d in backward_stages)
        print(f"reference {args.preset} RGC training step, {s} views x {side}x{side}: total {total:.2f}s ({st}, "
              f"backward {backward:.2f}s = {bst}), RSS after forward {gib(rss)}, peak RSS {gib(peak)} "
              f"(process max {gib(process_max)})", flush=True)


if __name__ == "__main__":
    main()
