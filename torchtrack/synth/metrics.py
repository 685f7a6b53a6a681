"""Difficulty figures of S4-synth that docs/benchmark.md §4 pins: colour overlap between subject and background,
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


def weighted_rgb_histogram(pixels: torch.Tensor, weights: torch.Tensor, bins: int = 16) -> torch.Tensor:
    """Joint RGB histogram (bins³,) of uint8 pixels (N, 3), each counted with its weight (N,)."""
    q = (pixels.long() * bins) // 256
    idx = (q[:, 0] * bins + q[:, 1]) * bins + q[:, 2]
    return torch.bincount(idx, weights=weights.double(), minlength=bins**3)


def projected_height_spans(vertices: torch.Tensor, cameras) -> torch.Tensor:
    """Subject height as a fraction of image height, (F, C), from projecting the surface vertices (F, V, 3) into
    each camera: the vertical extent of the projections, clipped to the image (0 where nothing is in view).

    The prediction of ``height_span`` without rendering: the silhouette's top and bottom rows are the extreme
    projected vertices (within a pixel at 656×490).
    """
    out = torch.zeros(vertices.shape[0], len(cameras), dtype=torch.float64)
    X = vertices.float()
    for ci, cam in enumerate(cameras):
        uv, depth = cam.project(X)
        W, H = cam.width, cam.height
        ok = (depth > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) \
            & (uv[..., 1] <= H - 0.5)
        v = uv[..., 1]
        top = torch.where(ok, v, torch.full_like(v, float("inf"))).min(-1).values
        bot = torch.where(ok, v, torch.full_like(v, float("-inf"))).max(-1).values
        seen = ok.any(-1)
        span = (bot.clamp(-0.5, H - 0.5) - top.clamp(-0.5, H - 0.5)) / H
        out[:, ci] = torch.where(seen, span, torch.zeros_like(span))
    return out
