"""Point-to-line incidence from given correspondences (Rosenhahn/Schmaltz; Baak et al. 2009, Eqs. 3–4).

A model point x_i bound to rig link k_i (local coordinates) is placed in the world by the pose χ:
X_i(χ) = T_world_link(χ)[k_i] · x_i. Its image correspondence q_i in some camera is a 3D line through the
camera centre C, written in Plücker form (n_i unit direction, m_i = C × n_i). X lies on the line iff

    X × n − m = 0                                                     (Eq. 3)

and ‖X × n − m‖ is the distance from X to the line (n unit, X − C = a n + d with d ⊥ n gives
X × n − C × n = d × n, of norm ‖d‖). The pose is estimated from all pairs by (Eq. 4)

    min_χ  Σ_i w_i ρ( s_i ‖X_i(χ) × n_i − m_i‖ ),

with J_i = ∂(X × n)/∂χ = −[n_i]× ∂X_i/∂χ (chained through ``rig.jacobian``), per-point weights w_i, and an
optional per-point scale s_i (pixels per metre, ≈ focal / depth along the ray) that turns the metric distance
into an image distance so that near and far views weigh alike. s_i is a constant of the cost (fixed when the
correspondences are set, or refreshed by ``update_correspondences``), so J needs no term for it.

This is the block the region modality feeds: pairs x_i ↔ the line through the moved contour point q_i.
"""

from __future__ import annotations

from typing import Optional, Protocol

import torch

from torchtrack.camera import incidence_residual  # X × n − m (Eq. 3); re-exported here
from torchtrack.tracking.modality import Modality, Residuals


class PointJacobianRig(Protocol):
    """What the modality needs from ``torchtrack.rig.Rig`` (see docs/interfaces.md)."""

    def jacobian(self, pose: torch.Tensor, link_idx: torch.Tensor, local: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]: ...  # X (B, N, 3), J (B, N, 3, P)


def plucker_through(origin: torch.Tensor, point: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plücker line through ``origin`` (..., 3) and ``point`` (..., 3): n = unit(point − origin), m = origin × n."""
    n = point - origin
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)
    return n, torch.linalg.cross(origin.expand_as(n), n, dim=-1)


def pixel_scale_from_depth(X: torch.Tensor, centers: torch.Tensor, n: torch.Tensor, focal: float | torch.Tensor,
                           min_depth: float = 1e-3) -> torch.Tensor:
    """Pixels per metre of a displacement ⊥ to the ray at X: focal / ((X − C)·n). Shapes (..., 3) → (...).

    For a pinhole this is exact on the optical axis and within 1/cos²(field angle) elsewhere (a few percent for
    the 40–60° fields of view used here); it is meant as a weight, not as a projection.
    """
    depth = ((X - centers) * n).sum(-1).clamp_min(min_depth)
    return torch.as_tensor(focal, dtype=X.dtype, device=X.device) / depth


def cross_columns(JX: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Column-wise cross product J[..., :, p] = JX[..., :, p] × n: JX (B, N, 3, P), n (B, N, 3) → (B, N, 3, P).

    Written out per component (4× faster here than ``torch.linalg.cross`` on the expanded n).
    """
    j0, j1, j2 = JX.unbind(-2)                                   # (B, N, P) each
    n0, n1, n2 = (c[..., None] for c in n.unbind(-1))            # (B, N, 1) each
    return torch.stack([j1 * n2 - j2 * n1, j2 * n0 - j0 * n2, j0 * n1 - j1 * n0], dim=-2)


class PointToLineModality(Modality):
    """Incidence residuals X_i(χ) × n_i − m_i for N bound model points and their target lines, B problems.

    Rows: 3 per point (point-major: x, y, z of point 0, then point 1, ...), ``group = 3`` so the robust loss
    acts on the point-to-line distance. M = 3N.

    Args:
        rig: provides ``jacobian(pose (B, P), link_idx (N,), local (B|1, N, 3)) -> (X (B,N,3), J (B,N,3,P))``.
        link_idx: (N,) long, the link of each model point.
        local: (B|1, N, 3) model points in link coordinates.
        n, m: (B|1, N, 3) target Plücker lines (n unit).
        point_weight: (B|1, N) ≥ 0 confidences (e.g. 1/σ²; 0 disables a point), default 1.
        pixel_scale: (B|1, N) constant residual scale s_i (pixels per metre), default none (metres).
        centers, focal: (B|1, N, 3) camera centre of each line and the focal length(s) in pixels (float or
            (B|1, N)); when given, ``update_correspondences(pose)`` (and the constructor, if ``pose`` is
            passed) sets pixel_scale = focal / depth of X_i along its ray.
        pose: optional (B, P) pose at which to compute the pixel scale right away.
        (name, weight, loss, loss_scale): see ``Modality``; loss_scale is in pixels if scaled, else metres.
    """

    def __init__(self, rig: PointJacobianRig, link_idx: torch.Tensor, local: torch.Tensor, n: torch.Tensor,
                 m: torch.Tensor, point_weight: Optional[torch.Tensor] = None, *,
                 pixel_scale: Optional[torch.Tensor] = None, centers: Optional[torch.Tensor] = None,
                 focal: Optional[float | torch.Tensor] = None, pose: Optional[torch.Tensor] = None,
                 name: str = "point_line", weight: float | torch.Tensor = 1.0, loss: str = "l2",
                 loss_scale: float = 1.0):
        super().__init__(name, weight, loss, loss_scale)
        self.rig = rig
        self.link_idx = torch.as_tensor(link_idx, dtype=torch.long)
        if self.link_idx.dim() != 1:
            raise ValueError(f"{name}: link_idx must be (N,), got {tuple(self.link_idx.shape)}")
        self.local = self._check_points(local, "local")
        if (centers is None) != (focal is None):
            raise ValueError(f"{name}: give both centers and focal for the pixel scale, or neither")
        self.centers, self.focal = centers, focal
        self.set_lines(n, m, point_weight, pixel_scale)
        if centers is not None:
            self._check_points(centers, "centers")
            if pose is not None:
                self.update_correspondences(pose)

    @property
    def n_points(self) -> int:
        return int(self.link_idx.shape[0])

    def _check_points(self, x: torch.Tensor, field: str) -> torch.Tensor:
        N = self.n_points
        if x.dim() != 3 or x.shape[1:] != (N, 3):
            raise ValueError(f"{self.name}: {field} must be (B|1, N={N}, 3), got {tuple(x.shape)}")
        return x

    def _check_rows(self, x: Optional[torch.Tensor], field: str) -> Optional[torch.Tensor]:
        if x is not None and (x.dim() != 2 or x.shape[1] != self.n_points):
            raise ValueError(f"{self.name}: {field} must be (B|1, N={self.n_points}), got {tuple(x.shape)}")
        return x

    def set_lines(self, n: torch.Tensor, m: torch.Tensor, point_weight: Optional[torch.Tensor] = None,
                  pixel_scale: Optional[torch.Tensor] = None) -> None:
        """Replace the target lines (B|1, N, 3), the weights (B|1, N) and the pixel scale (B|1, N)."""
        self.n, self.m = self._check_points(n, "n"), self._check_points(m, "m")
        self.point_weight = self._check_rows(point_weight, "point_weight")
        self.pixel_scale = self._check_rows(pixel_scale, "pixel_scale")

    def update_correspondences(self, pose: torch.Tensor) -> None:
        """Refresh the pixel scale at ``pose`` (B, P) when camera centres and focal were given (lines are
        given from outside; the region modality replaces them with ``set_lines``)."""
        if self.centers is None:
            return
        X = self.points(pose)
        self.pixel_scale = pixel_scale_from_depth(X, self.centers.to(X.dtype), self.n.to(X.dtype),
                                                  self.focal).detach()

    def points(self, pose: torch.Tensor) -> torch.Tensor:
        """World positions X (B, N, 3) of the model points at ``pose`` (B, P)."""
        B = pose.shape[0]
        local = self.local.to(pose.dtype).expand(B, -1, -1)
        if hasattr(self.rig, "bound_points"):
            return self.rig.bound_points(pose, self.link_idx, local)
        return self.rig.jacobian(pose, self.link_idx, local)[0]

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, N = pose.shape[0], self.n_points
        dt = pose.dtype
        n = self.n.to(dt).expand(B, -1, -1)
        m = self.m.to(dt).expand(B, -1, -1)
        if with_jacobian:
            X, JX = self.rig.jacobian(pose, self.link_idx, self.local.to(dt))     # (B,N,3), (B,N,3,P)
        else:
            X, JX = self.points(pose), None
        if self.pixel_scale is not None:                                          # s (X × n − m) = X × (s n) − s m
            s = self.pixel_scale.to(dt).expand(B, -1)[..., None]
            n, m = n * s, m * s
        r = incidence_residual(X, n, m)                                            # (B, N, 3)
        J = None
        if JX is not None:                                                         # ∂X/∂χ × n = −[n]× ∂X/∂χ
            J = cross_columns(JX, n).reshape(B, 3 * N, -1)
        w = None
        if self.point_weight is not None:
            w = self.point_weight.to(dt).expand(B, -1).repeat_interleave(3, dim=1)
        return Residuals(r=r.reshape(B, 3 * N), J=J, w=w, name=self.name, group=3)
