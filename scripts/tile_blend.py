"""gsplat's compositing rules for a batch of 16x16 tiles, in vectorised torch (gsplat has no CPU compositor).

Shared by bench_gsplat_rules.py (rasterizer benchmark) and bench_train_reference.py (training-step benchmark):
a Gaussian is skipped where sigma < 0 or alpha < 1/255, alpha = min(0.999, o exp(-sigma)), and a pixel stops at the
Gaussian whose transmittance T (1 - alpha) would reach 1e-4 (that Gaussian excluded).
"""

import torch

TILE = 16
ALPHA_MIN, ALPHA_MAX, T_MIN = float(torch.tensor(1.0 / 255.0, dtype=torch.float32)), 0.999, 1e-4


def pixel_centres():
    """The pixel centres of one tile relative to its corner, row-major: (px, py), 256 each."""
    py, px = torch.meshgrid(torch.arange(TILE), torch.arange(TILE), indexing="ij")
    return px.reshape(-1).float() + 0.5, py.reshape(-1).float() + 0.5


def blend(m, q, o, tx, ty, px, py, present):
    """Blend weights [B, 256, L] and final transmittance [B, 256] of B tiles with corners (tx, ty), each listing L
    Gaussians (means m [B, L, 2], conics q [B, L, 3], opacities o [B, L]; `present` [B, L] masks the padding)."""
    dx = m[:, None, :, 0] - (tx[:, None, None] + px[None, :, None])  # [B, 256, L]
    dy = m[:, None, :, 1] - (ty[:, None, None] + py[None, :, None])
    sig = 0.5 * (q[:, None, :, 0] * dx * dx + q[:, None, :, 2] * dy * dy) + q[:, None, :, 1] * dx * dy
    alpha = torch.clamp_max(o[:, None, :] * torch.exp(-sig), ALPHA_MAX)
    alpha = torch.where((sig >= 0) & (alpha >= ALPHA_MIN) & present[:, None, :], alpha, torch.zeros(()))
    t_incl = torch.cumprod(1 - alpha, -1)
    keep = torch.cumsum((t_incl <= T_MIN).int(), -1) == 0  # before the stopping Gaussian
    t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], -1)
    wgt = torch.where(keep, alpha * t_excl, torch.zeros(()))
    t_final = torch.where(keep, 1 - alpha, torch.ones(())).prod(-1)
    return wgt, t_final
