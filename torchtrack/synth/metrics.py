"""Difficulty figures of S4-synth that benchmark.md pins: colour overlap between subject and background,
subject size in the image, and self-occlusion."""

from __future__ import annotations

import torch


def rgb_histogram(pixels: torch.Tensor, bins: int = 16) -> torch.Tensor:
    """Joint RGB histogram (bins³,) counts of uint8 pixels (N, 3)."""
    q = (pixels.long() * bins) // 256
    idx = (q[:, 0] * bins + q[:, 1]) * bins + q[:, 2]
    return torch.bincount(idx, minlength=bins**3).double()


def bhattacharyya(h1: torch.Tensor, h2: torch.Tensor) -> float:
    """Bhattacharyya coefficient Σ sqrt(p q) of two histograms (normalised here)."""
    p, q = h1 / h1.sum().clamp_min(1), h2 / h2.sum().clamp_min(1)
    return float((p * q).sqrt().sum())


def height_span(mask: torch.Tensor) -> torch.Tensor:
    """Subject height as a fraction of image height per view, (C,) for masks (C, H, W) (0 where empty)."""
    rows = mask.any(-1)
    H = mask.shape[-2]
    idx = torch.arange(H).expand_as(rows)
    top = torch.where(rows, idx, H).min(-1).values
    bot = torch.where(rows, idx, -1).max(-1).values
    return ((bot - top + 1).clamp_min(0)).float() / H


def self_occlusion(uv: torch.Tensor, depth: torch.Tensor, normals: torch.Tensor, view_dirs: torch.Tensor,
                   zbuf: torch.Tensor, tol: float = 0.02) -> torch.Tensor:
    """Share of front-facing, in-image vertices hidden behind another part of the body, per view (C,).

    Args: uv (C, V, 2) pixel coords, depth (C, V) z_cam, normals (V, 3) world, view_dirs (C, V, 3) unit from the
    camera centre to each vertex, zbuf (C, H, W) rendered depth.
    """
    C, H, W = zbuf.shape
    u = uv[..., 0].round().long()
    v = uv[..., 1].round().long()
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (depth > 0)
    front = (normals.unsqueeze(0) * view_dirs).sum(-1) < -0.2
    cand = inside & front
    zb = zbuf[torch.arange(C)[:, None], v.clamp(0, H - 1), u.clamp(0, W - 1)]
    hidden = cand & (depth > zb + tol)
    return hidden.sum(-1).float() / cand.sum(-1).clamp_min(1).float()
