"""Smoothing of a tracked pose sequence over time: a Gaussian low-pass, zero-phase (it looks ahead as far as back).

The tracker estimates every frame on its own images, so its poses carry frame-to-frame jitter that the body
does not make. A Gaussian of σ seconds over time attenuates frequencies above about √(ln 2) / (2π σ) Hz by more
than half (σ = 15 ms: 8.8 Hz); walking and jogging live below it. The filter is offline: frame t uses frames
t ± ⌈4σ·fps⌉, the sequence continued beyond its ends by point reflection (a trend carries on).

Per kind of pose entry (``rotations.split_pose``): the root translation and the hinge angles are averaged as
they are; every rotation group (the root's and each spherical joint's Euler triplet) is averaged as a unit
quaternion (the weighted sum of the sign-aligned quaternions, normalised), never as Euler angles, and turned back
into the Euler triplet nearest to the tracked one (of the two that give each rotation), so that the angles stay
on the tracked branch. The result is clamped into the joint limits.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from torchtrack.motion.rotations import ROT_GROUPS, join_pose, split_pose


def gaussian_kernel(sigma_frames: float) -> torch.Tensor:
    """(2R + 1,) float64 normalised Gaussian taps, R = ⌈4σ⌉ (σ in frames, > 0)."""
    R = max(1, math.ceil(4.0 * sigma_frames))
    x = torch.arange(-R, R + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (x / sigma_frames) ** 2)
    return w / w.sum()


def smooth_series(x: torch.Tensor, sigma_frames: float) -> torch.Tensor:
    """x (T, ...) float64 convolved along T with ``gaussian_kernel``, continued beyond each end by its point
    reflection about the end frame (x₋ₖ = 2x₀ − xₖ), so that a trend (a walk's root, a turn) is not pulled back at
    the ends (T, ...)."""
    if sigma_frames <= 0 or x.shape[0] < 2:
        return x.clone()
    w = gaussian_kernel(sigma_frames)
    R = (w.numel() - 1) // 2
    T = x.shape[0]
    k = torch.arange(R, 0, -1).clamp(max=T - 1)                        # R .. 1 (repeated where T ≤ R)
    left = 2 * x[:1] - x.index_select(0, k)
    right = 2 * x[-1:] - x.index_select(0, T - 1 - k.flip(0))
    xp = torch.cat([left, x, right])                                   # (T + 2R, ...)
    out = torch.zeros_like(x)
    for j in range(w.numel()):                                         # 2R + 1 shifted adds (R ~ 4σ·fps)
        out += w[j] * xp[j:j + T]
    return out


def nearest_euler(euler: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Per row the Euler triplet of the same rotation as ``euler`` (N, 3) (a, b, c) — itself or (a + π, π − b,
    c + π), each angle shifted by whole turns — that is nearest (sum of squares) to ``reference`` (N, 3)."""
    alt = torch.stack([euler[:, 0] + math.pi, math.pi - euler[:, 1], euler[:, 2] + math.pi], dim=1)
    best = []
    for cand in (euler, alt):
        cand = cand + 2 * math.pi * torch.round((reference - cand) / (2 * math.pi))   # nearest whole turn
        best.append(cand)
    d0 = ((best[0] - reference) ** 2).sum(1)
    d1 = ((best[1] - reference) ** 2).sum(1)
    return torch.where((d1 < d0)[:, None], best[1], best[0])


def smooth_poses(pose: torch.Tensor, fps: float, sigma_s: float, lower: torch.Tensor | None = None,
                 upper: torch.Tensor | None = None) -> torch.Tensor:
    """The pose sequence (T, P) (the rig's ``PARAM_NAMES`` order) smoothed over time by a Gaussian of ``sigma_s``
    seconds at ``fps`` (module docstring), clamped into [lower, upper] (P,) where given. ``sigma_s`` = 0 returns a
    copy. Returns (T, P) float64."""
    if not (math.isfinite(sigma_s) and sigma_s >= 0):
        raise ValueError(f"smooth_poses: sigma_s must be a finite number of seconds >= 0, got {sigma_s!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"smooth_poses: fps must be positive, got {fps!r}")
    pose = pose.detach().to(torch.float64)
    sigma = sigma_s * fps
    if sigma == 0 or pose.shape[0] < 2:
        out = pose.clone()
    else:
        parts = split_pose(pose)                                       # quaternions sign-continuous along T
        parts.trans = smooth_series(parts.trans, sigma)
        parts.hinge = smooth_series(parts.hinge, sigma)
        q = smooth_series(parts.quats, sigma)
        parts.quats = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        with warnings.catch_warnings():       # at gimbal lock scipy picks one of the triplets; ours follow
            warnings.filterwarnings("ignore", message="Gimbal lock detected")
            out = join_pose(parts)
        for _, idx, _ in ROT_GROUPS:                                   # back onto the tracked Euler branch
            out[:, idx] = nearest_euler(out[:, idx], pose[:, idx])
    if lower is not None:
        out = torch.maximum(out, lower.to(out))
    if upper is not None:
        out = torch.minimum(out, upper.to(out))
    return out


def jitter_mm(points: np.ndarray | torch.Tensor) -> float:
    """Mean size of the second difference of point trajectories (T, N, 3) metres, in mm per frame²: the
    frame-to-frame jitter a smoothing removes (0 for motion at constant velocity)."""
    X = torch.as_tensor(points, dtype=torch.float64)
    if X.shape[0] < 3:
        return 0.0
    acc = X[2:] - 2 * X[1:-1] + X[:-2]
    return float(acc.norm(dim=-1).mean() * 1000.0)
