"""Recording hooks for the reference DepthAnything3Net (used by make_da3_fixtures.py).

`Tracer(net, rec)` attaches forward hooks / thin wrappers to one DepthAnything3Net and writes the tensors it
sees into `rec` (a dict) under the trace key names of fixtures/da3/README.md. Nothing here changes what the
network computes: every hook only clones what passes through.
"""

from __future__ import annotations

import contextlib

import torch

import depth_anything_3.model.dinov2.vision_transformer as vit_module
from depth_anything_3.model.reference_view_selector import select_reference_view

STRATEGIES = ("first", "middle", "saddle_balanced", "saddle_sim_range")


def put(rec: dict, key: str, value):
    if key in rec:
        raise KeyError(f"trace key recorded twice: {key}")
    if not isinstance(value, torch.Tensor):
        value = torch.tensor(value)
    rec[key] = value.detach().clone().contiguous()


@contextlib.contextmanager
def patched(obj, attr, new):
    old = getattr(obj, attr)
    setattr(obj, attr, new)
    try:
        yield old
    finally:
        setattr(obj, attr, old)


class Tracer(contextlib.ExitStack):
    """Context manager recording one forward of `net` (a DepthAnything3Net) into `rec` with `prefix`."""

    def __init__(self, net, rec: dict, prefix: str = "", blocks=True, feats=True, head=True, raw=True):
        super().__init__()
        self.net, self.rec, self.prefix = net, rec, prefix
        self.want_blocks, self.want_feats, self.want_head, self.want_raw = blocks, feats, head, raw

    def put(self, key, value):
        put(self.rec, self.prefix + key, value)

    def hook(self, module, fn):
        handle = module.register_forward_hook(fn)
        self.callback(handle.remove)

    def __enter__(self):
        super().__enter__()
        net = self.net
        vit = net.backbone.pretrained
        self._trace_backbone(vit, self.want_blocks)
        # The backbone's return value: per out layer (patch features, camera token), original view order.
        def on_backbone(_m, _inp, out):
            feats, _aux = out
            for j, (feat, camtok) in enumerate(feats):
                self.put(f"bb.feat{j}", feat)
                self.put(f"bb.camtok{j}", camtok)
        if self.want_feats:
            self.hook(net.backbone, on_backbone)
        if self.want_head:
            self._trace_head(net.head)
        # Raw head outputs that the final dict loses: the ray map (deleted after pose estimation), the sky map
        # and the depth before the mono sky fill (which edits depth). depth/depth_conf are taken by the caller.
        original = net._process_depth_head

        def depth_head(feats, H, W):
            out = original(feats, H, W)
            for k in ("ray", "ray_conf", "sky"):
                if k in out:
                    self.put(k, out[k])
            if "sky" in out:
                self.put("depth_before_sky_fill", out["depth"])
            return out
        if self.want_raw:
            self.enter_context(patched(net, "_process_depth_head", depth_head))
        if net.cam_dec is not None:
            self.hook(net.cam_dec, lambda _m, _i, out: self.put("pose_enc", out))
            self.hook(net.cam_enc, lambda _m, _i, out: self.put("cam_enc", out))
        if net.gs_head is not None:
            def on_gs(_m, _i, out):
                self.put("gs.raw", out.raw_gs)
                self.put("gs.raw_conf", out.raw_gs_conf)
            self.hook(net.gs_head, on_gs)
        return self

    def _trace_backbone(self, vit, blocks: bool):
        def selector(x, strategy="saddle_balanced"):
            self.put("bb.cls_for_select", x[:, :, 0])
            for name in STRATEGIES:
                self.put(f"refview.{name}", select_reference_view(x, strategy=name))
            b_idx = select_reference_view(x, strategy=strategy)
            self.put("bb.ref_view", b_idx)
            return b_idx
        if vit.alt_start != -1:  # only nets with cross-view attention ever call the selector
            self.enter_context(patched(vit_module, "select_reference_view", selector))
        if not blocks:
            return
        S_holder = {}

        def on_patch(_m, _i, out):
            self.put("bb.patch_embed", out)
        self.hook(vit.patch_embed, on_patch)

        interp = vit.interpolate_pos_encoding

        def pos(x, w, h):
            out = interp(x, w, h)
            self.put("bb.pos_embed", out)
            return out
        self.enter_context(patched(vit, "interpolate_pos_encoding", pos))

        prep = vit.prepare_tokens_with_masks

        def tokens(x, *a, **k):
            out = prep(x, *a, **k)
            S_holder["S"] = out.shape[1]
            self.put("bb.tokens", out)
            return out
        self.enter_context(patched(vit, "prepare_tokens_with_masks", tokens))

        for i, blk in enumerate(vit.blocks):
            def on_block(_m, _i, out, i=i):
                # Local blocks see [(B*S), n, D], global ones [B, S*n, D]; both reshape to [B, S, n, D] (B = 1).
                self.put(f"bb.block{i}", out.reshape(1, S_holder["S"], -1, out.shape[-1]))
            self.hook(blk, on_block)

    def _trace_head(self, head):
        for j in range(4):
            self.hook(head.resize_layers[j], lambda _m, _i, out, j=j: self.put(f"head.stage{j}", out))
            rn = getattr(head.scratch, f"layer{j + 1}_rn")
            self.hook(rn, lambda _m, _i, out, j=j: self.put(f"head.rn{j}", out))
        for k in (4, 3, 2):
            for suffix in ("", "_aux"):
                mod = getattr(head.scratch, f"refinenet{k}{suffix}", None)
                if mod is not None:
                    self.hook(mod, lambda _m, _i, out, k=k, s=suffix: self.put(f"head.fuse{k}{s}", out))


@contextlib.contextmanager
def record_randperm(rec: dict, prefix: str, table_calls: int = 100, table_cols: int = 8):
    """Record the torch.randperm calls of one ray->pose solve.

    The first `table_calls` calls build the RANSAC table (each used as [:table_cols]); they are stored together
    as `<prefix>sample_idx` [table_calls, table_cols] (their full permutations would be ~1 MB and are never read).
    Any later call (the >8000-inlier subsampling) is stored in full as `<prefix>randperm{k}`, k = call index.
    `<prefix>randperm_count` is the number of calls.
    """
    calls = []
    original = torch.randperm

    def randperm(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(out.clone())
        return out
    torch.randperm = randperm
    try:
        yield calls
    finally:
        torch.randperm = original
    if len(calls) < table_calls:
        raise RuntimeError(f"expected at least {table_calls} randperm calls, saw {len(calls)}")
    put(rec, f"{prefix}sample_idx", torch.stack([c[:table_cols] for c in calls[:table_calls]]))
    put(rec, f"{prefix}randperm_count", torch.tensor([len(calls)], dtype=torch.int64))
    for k in range(table_calls, len(calls)):
        put(rec, f"{prefix}randperm{k}", calls[k])
