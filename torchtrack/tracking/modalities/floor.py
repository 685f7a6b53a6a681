"""The floor as a soft constraint of the tracker (ours; no retrieval, no ground truth).

The capture volume's ground plane z = ``height`` is part of the calibration (world z up). A person standing,
walking or jogging on it has some sole point near it at every frame (a jog's flight phase lifts the lowest one
by a few centimetres), and no sole point below it. Region-based tracking does not know either: under image
noise both feet drift off the floor together (S4-synth v2 at σ = 40, initial step: the lowest tracked marker
200–350 mm up for hundreds of frames while the true standing ankle is at 50 mm).

Rows, each divided by σ (group 1, so M = 1 + 2S for the S sole points of each foot):

- support: r₀ = max(0, m(χ) − h_max), m = −τ log Σ_s exp(−h_s/τ) the soft minimum of the sole heights h_s of
  both feet: the lowest sole point may be at most ``max_height`` above the floor (a dead zone below that; exactly
  zero, with a zero Jacobian row, when it holds). The soft minimum (τ = ``softness``, m ≥ min_s h_s − τ log 2S)
  is smooth where sole points tie, as the six of a flat foot do: the hard minimum's Jacobian would be one
  corner's, and a Gauss–Newton step on it tilts the foot and overshoots with the other corners;
- contact: r_s = min(0, h_s(χ) + tol) for every sole point: none may sink more than ``tolerance`` into it.

Unlike the foot-on-ground prior (Eq. 8, ``modalities/priors.py``) it says nothing about *which* foot carries
the weight nor when, and it never pulls a foot that is already near the floor: it only removes the poses no
person on a floor can take. Both rows are fixed functions of the pose (no correspondences), so one LM run sees one
cost.

Off by default (``[tracker] floor_weight = 0``): with weight 5, the full S4-synth v2 initial step went 36.4 -> 50.0
mm without noise and 99.0 -> 103.6 at σ = 40 (session 10, one run each, so within the tracker's chaotic spread;
at σ = 40 the balancing's last 250 frames improved from 40-170 to 40-64 mm per 50 frames, while frames 800-1000
lost the subject altogether, 170-400 mm, the feet 270 mm up in spite of the floor rows).
"""

from __future__ import annotations

import math

import torch

from torchtrack.tracking.modality import Modality, Residuals


class FloorModality(Modality):
    """Support and non-penetration rows of the sole points of both feet against the plane z = ``height``.

    Args:
        rig: ``torchtrack.rig.Rig`` (``sole_points``, ``bound_points``, ``jacobian``).
        sigma: metres that one unit of residual stands for.
        max_height: h_max, the highest the lowest sole point may be above the floor (m).
        tolerance: how far a sole point may sink into the floor without cost (m; the nominal rig's soles
            against a subject of other proportions).
        height: z of the floor plane (m).
        softness: τ of the soft minimum (m).
        (name, weight, loss, loss_scale): see ``Modality``.

    Rows: (B, 1 + S_left + S_right): the support row, then one contact row per sole point.
    """

    def __init__(self, rig, *, sigma: float = 0.02, max_height: float = 0.1, tolerance: float = 0.03,
                 height: float = 0.0, softness: float = 0.01, name: str = "floor",
                 weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name, weight, loss, loss_scale)
        vals = (sigma, max_height, tolerance, height, softness)
        if not all(math.isfinite(float(v)) for v in vals) or not sigma > 0 or not max_height >= 0 \
                or not tolerance >= 0 or not softness > 0:
            raise ValueError(f"{name}: need finite sigma > 0, max_height >= 0, tolerance >= 0, height and "
                             f"softness > 0, got {sigma}, {max_height}, {tolerance}, {height}, {softness}")
        self.rig = rig
        self.sigma, self.max_height, self.tolerance, self.height, self.softness = (float(v) for v in vals)
        li, lo = zip(*(rig.sole_points(side) for side in ("left", "right")))
        self.link_idx, self.local = torch.cat(li), torch.cat(lo)        # (2S,), (2S, 3)

    def heights(self, pose: torch.Tensor) -> torch.Tensor:
        """Height above the floor (B, 2S) of every sole point at ``pose`` (B, P), left foot first."""
        return self.rig.bound_points(pose, self.link_idx, self.local.to(pose.dtype))[..., 2] - self.height

    def support_height(self, pose: torch.Tensor) -> torch.Tensor:
        """m (B,): the soft minimum of the sole heights at ``pose`` (B, P)."""
        return self._soft_min(self.heights(pose))

    def _soft_min(self, h: torch.Tensor) -> torch.Tensor:
        """m = −τ log Σ_s exp(−h_s/τ) over the last axis of ``h`` (B, N) → (B,)."""
        return -self.softness * torch.logsumexp(-h / self.softness, dim=1)

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, P = pose.shape
        local = self.local.to(pose.dtype)
        if with_jacobian:
            X, JX = self.rig.jacobian(pose, self.link_idx, local)          # (B, N, 3), (B, N, 3, P)
            Jz = JX[..., 2, :]                                              # (B, N, P)
        else:
            X, Jz = self.rig.bound_points(pose, self.link_idx, local), None
        h = X[..., 2] - self.height                                          # (B, N)
        low = self._soft_min(h)                                              # (B,) soft minimum m
        support = (low - self.max_height).clamp_min(0.0)
        contact = (h + self.tolerance).clamp_max(0.0)
        r = torch.cat([support[:, None], contact], 1) / self.sigma
        J = None
        if Jz is not None:
            w = torch.softmax(-h / self.softness, dim=1)                     # ∂m/∂h_s
            j0 = torch.einsum("bn,bnp->bp", w, Jz).masked_fill((support <= 0)[:, None], 0.0)
            jc = Jz.masked_fill((contact >= 0)[..., None], 0.0)
            J = torch.cat([j0[:, None], jc], 1) / self.sigma
        return Residuals(r=r, J=J, name=self.name, group=1)
