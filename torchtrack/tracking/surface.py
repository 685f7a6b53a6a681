"""The subject's surface offset from the first frame: how far the clothing lies outside the rig's body.

The rig's surface (``Rig.mesh``) is a body without clothing. A real subject's, and S4-synth's, is larger by some
10–20 mm (docs/benchmark.md §2). With a surface that is too small, the region energy has no single best pose:
the rig can slide within the clothed silhouette, and the pose that explains the images best lies off the true
one (``scripts/oracle_floor.py``: most of that error is at the pelvis and hips, where the trunk's and the thighs'
contours meet).

The first frame's pose is given, so its images can tell the offset d: for each candidate d the rig's surface is
grown by d along its vertex normals (``Rig.with_surface_offset``), the colour models are estimated from the
split at the given pose, as ``Tracker.start`` does, and the split is scored by the region energy
(``RegionModality.image_score``, Σ log p_f / (1 − p_f) over the projected silhouette). A surface that is too
small leaves clothing pixels outside, in the background's statistics; one too large takes background pixels
in, which score below 0. The estimate is the peak of the parabola through the best candidate and its two
neighbours (the best candidate itself at the ends of the grid).

The colour models use the tracker's pre-filtered images (``[colour] blur_sigma``), whose blur spreads the
silhouette's edge outward, so the estimate runs outward by up to about a pixel: on a test scene of 1.2 px per cm
by 1–3 mm, at 0.65 px per cm by some 20 mm. Without the blur it was unbiased on both (tests/test_surface.py's
scenes; ``[surface] blur = false``); docs/results.md has its initial step on S4-synth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class SurfaceOffsetFit:
    """``offset``: the estimate (m). ``grid``: the candidates (m). ``scores``: the first frame's region energy
    at each, summed over the problems of the batch."""

    offset: float
    grid: tuple[float, ...]
    scores: tuple[float, ...]

    def to_dict(self) -> dict:
        return {"offset_m": self.offset, "grid_m": list(self.grid), "scores": list(self.scores)}


def parabola_peak(x: tuple[float, ...], y: tuple[float, ...]) -> float:
    """The abscissa of the highest ``y`` over the increasing grid ``x``, refined by the vertex of the parabola
    through it and its two neighbours (kept within them); the grid point itself at either end."""
    if len(x) != len(y) or not x:
        raise ValueError("parabola_peak: x and y must be of the same, non-zero length")
    i = max(range(len(y)), key=lambda k: y[k])
    if i == 0 or i == len(y) - 1:
        return float(x[i])
    (x0, x1, x2), (y0, y1, y2) = x[i - 1: i + 2], y[i - 1: i + 2]
    # Vertex of the parabola through the three points (Lagrange form, unequal spacing allowed).
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
    if a >= 0:                                   # flat or not concave: no better place than the grid point
        return float(x1)
    return float(min(max(-b / (2 * a), x0), x2))


def estimate_surface_offset(rig, cameras, images: torch.Tensor, pose0: torch.Tensor, configs: tuple,
                            grid) -> SurfaceOffsetFit:
    """The surface offset (m) that best explains the first frame's ``images`` (B, C, H, W, 3) uint8 at its given
    pose ``pose0`` (B, P).

    Args:
        rig: the ``Rig`` (its own offset is replaced by each candidate's).  cameras: the data set's cameras.
        configs: (TrackerConfig, RegionConfig, ColourConfig) of the tracker that will track the sequence.
        grid: increasing candidate offsets in metres (at least one).
    """
    from torchtrack.tracking.tracker import Tracker

    grid = tuple(float(d) for d in grid)
    if not grid or any(b <= a for a, b in zip(grid, grid[1:])):
        raise ValueError(f"surface grid must be increasing and non-empty, got {list(grid)}")
    tcfg, rcfg, ccfg = configs
    scores = []
    for d in grid:
        tracker = Tracker(rig.with_surface_offset(d), cameras, tcfg, rcfg, ccfg)
        try:
            start = tracker.start(pose0, images)
            scores.append(float(tracker.region.image_score(start).sum()))
        finally:
            tracker.close()
    return SurfaceOffsetFit(parabola_peak(grid, tuple(scores)), grid, tuple(scores))
