"""Tiny Depth Anything 3 presets built through the reference package's own config system.

Used by make_da3_fixtures.py (run it with the reference venv's python). Each tiny preset starts from the real
YAML preset (resolved with the package's load_config) and only changes sizes, so its structure - the
`__object__` blocks and their class paths - is exactly that of the real one. The ViT sizes are written as
explicit `net` fields (embed_dim, depth, num_heads, ffn_layer, patch_size, img_size); the reference `DinoV2`
only knows the four real sizes, so `SizedDinoV2` (installed in place of `DinoV2` while the models are built)
honours those fields and otherwise behaves exactly like `DinoV2`.
"""

from __future__ import annotations

import copy
import os

import torch
import torch.nn as nn
from omegaconf import OmegaConf

import depth_anything_3.model.dinov2.dinov2 as dinov2_module
from depth_anything_3.cfg import load_config, to_dict_recursive
from depth_anything_3.model.dinov2.vision_transformer import DinoVisionTransformer
from depth_anything_3.registry import MODEL_REGISTRY

_REFERENCE_DINOV2 = dinov2_module.DinoV2
VIT_FIELDS = ("embed_dim", "depth", "num_heads", "ffn_layer", "patch_size", "img_size")


class SizedDinoV2(_REFERENCE_DINOV2):
    """`DinoV2` that also accepts explicit ViT sizes (the reference hard-codes the four real ViTs)."""

    def __init__(self, name, out_layers, alt_start=-1, qknorm_start=-1, rope_start=-1, cat_token=True,
                 embed_dim=None, depth=None, num_heads=None, ffn_layer=None, patch_size=14, img_size=518,
                 **kwargs):
        if embed_dim is None:
            super().__init__(name, out_layers, alt_start, qknorm_start, rope_start, cat_token, **kwargs)
            return
        nn.Module.__init__(self)
        self.name = name
        self.out_layers = out_layers
        self.alt_start = alt_start
        self.qknorm_start = qknorm_start
        self.rope_start = rope_start
        self.cat_token = cat_token
        # Same arguments as the reference vit_* constructors, with the sizes taken from the config.
        self.pretrained = DinoVisionTransformer(
            img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=depth, num_heads=num_heads,
            mlp_ratio=4, num_register_tokens=0, ffn_layer=ffn_layer, alt_start=alt_start,
            qknorm_start=qknorm_start, rope_start=rope_start, cat_token=cat_token)


def install_sized_dinov2():
    # create_object looks the class up by module path + name at build time, so this swap is all it takes.
    dinov2_module.DinoV2 = SizedDinoV2


def real_preset(name: str) -> dict:
    """A real preset as a plain dict, resolved exactly as the reference resolves it (inheritance included)."""
    return to_dict_recursive(load_config(MODEL_REGISTRY[name]))


def _vit(net: dict, name, D, depth, heads, ffn, out_layers, start, cat_token):
    net["name"] = name
    net["out_layers"] = list(out_layers)
    net["alt_start"] = start
    net["qknorm_start"] = start
    net["rope_start"] = start
    net["cat_token"] = cat_token
    net.update(embed_dim=D, depth=depth, num_heads=heads, ffn_layer=ffn, patch_size=14, img_size=518)


def _dpt_dims(head: dict, dim_in, features, out_channels):
    head["dim_in"] = dim_in
    head["features"] = features
    head["out_channels"] = list(out_channels)


def anyview_preset(D=128, depth=6, heads=2, ffn="mlp", out_layers=(1, 3, 4, 5), start=2, gs=True,
                   features=32, out_channels=(16, 32, 64, 64)):
    """da3-giant structure (DualDPT + cam_enc + cam_dec [+ GSDPT + GaussianAdapter]) at a tiny size."""
    cfg = copy.deepcopy(real_preset("da3-giant"))
    # The reference picks SwiGLU only for name 'vitg'; keep name and ffn_layer consistent with that rule.
    _vit(cfg["net"], "vitg" if ffn == "swiglufused" else "vitl", D, depth, heads, ffn, out_layers, start, True)
    _dpt_dims(cfg["head"], 2 * D, features, out_channels)
    cfg["cam_enc"]["dim_out"] = D
    cfg["cam_dec"]["dim_in"] = 2 * D
    if gs:
        _dpt_dims(cfg["gs_head"], 2 * D, features, out_channels)
    else:
        del cfg["gs_head"]
        del cfg["gs_adapter"]
    return cfg


def metric_preset(D=64, depth=4, heads=1, out_layers=(0, 1, 2, 3), features=32, out_channels=(16, 32, 64, 64)):
    """da3metric-large structure (no alt/rope/qknorm, no cat token, DPT with sky head, no cameras), tiny."""
    cfg = copy.deepcopy(real_preset("da3metric-large"))
    _vit(cfg["net"], "vitl", D, depth, heads, "mlp", out_layers, -1, False)
    _dpt_dims(cfg["head"], D, features, out_channels)
    return cfg


def nested_preset(anyview: dict, metric: dict):
    """da3nested-giant-large structure with the two tiny nets inlined (inheritance resolved)."""
    cfg = copy.deepcopy(real_preset("da3nested-giant-large"))
    assert set(cfg) == {"__object__", "anyview", "metric"}, cfg.keys()
    cfg["anyview"] = copy.deepcopy(anyview)
    cfg["metric"] = copy.deepcopy(metric)
    return cfg


def register(name: str, cfg: dict, directory: str) -> str:
    """Write cfg as a YAML preset and register it under `name` (what DepthAnything3(model_name=...) reads)."""
    path = os.path.join(directory, f"{name}.yaml")
    OmegaConf.save(OmegaConf.create(cfg), path)
    MODEL_REGISTRY[name] = path
    return path


# ------------------------------------------------------------------------------------------------------------
# Seeded, non-trivial weights
# ------------------------------------------------------------------------------------------------------------

def reinit_weights(model: nn.Module, gen: torch.Generator, weight_gain: float = 1.0):
    """Replace every parameter by seeded noise of a sensible scale.

    Linear/conv weights ~ N(0, gain²/fan_in), biases ~ N(0, 0.05²), LayerNorm weights 1 ± 0.1, LayerScale gammas
    uniform in [0.1, 1], tokens/pos-embed N(0, 0.2²..0.5²). Parameters are visited in named order, so the result
    depends only on the generator's seed.
    """
    norm_params = set()
    for module in model.modules():
        if isinstance(module, nn.LayerNorm):
            norm_params.add(id(module.weight))
            norm_params.add(id(module.bias))
    done = set()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if id(p) in done:
                continue
            done.add(id(p))
            leaf = name.rsplit(".", 1)[-1]
            if id(p) in norm_params:
                if leaf == "weight":
                    p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=gen))
                else:
                    p.copy_(0.05 * torch.randn(p.shape, generator=gen))
            elif leaf == "gamma":
                p.copy_(0.1 + 0.9 * torch.rand(p.shape, generator=gen))
            elif leaf in ("cls_token", "camera_token"):
                p.copy_(0.5 * torch.randn(p.shape, generator=gen))
            elif leaf == "pos_embed":
                p.copy_(0.2 * torch.randn(p.shape, generator=gen))
            elif leaf == "bias":
                p.copy_(0.05 * torch.randn(p.shape, generator=gen))
            elif leaf == "weight" and p.dim() >= 2:
                if ".resize_layers.0." in name or ".resize_layers.1." in name:
                    fan_in = p.shape[0]  # ConvTranspose2d with stride == kernel: each output sees `in` inputs
                else:
                    fan_in = p[0].numel()
                p.copy_(weight_gain / fan_in**0.5 * torch.randn(p.shape, generator=gen))
            else:
                raise ValueError(f"no init rule for parameter {name} {tuple(p.shape)}")


def round_params_to_f16(model: nn.Module):
    """Round every parameter to the nearest float16 value (kept in float32)."""
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(p.half().float())
