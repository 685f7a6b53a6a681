"""Modalities: the residual blocks that the solver sums (M3T-style; see docs/interfaces.md, tracking).

A *modality* turns one kind of evidence (image contours, a motion prior, a joint-limit or smoothness soft
constraint) into residual rows r (B, M) and their Jacobian J = ∂r/∂pose (B, M, P) at the current
linearisation point, for B independent problems at once. The solver minimises

    E(χ) = Σ_modalities  weight_m · Σ_units ρ_m( ‖ diag(√w) r_u(χ) ‖ ; k_m )

where a *unit* is a group of ``Residuals.group`` consecutive rows (1 for scalar rows, 3 for the 3-vector of a
point-to-line incidence, so that a robust loss acts on the point-to-line distance and not on its components),
w are per-row confidence weights (e.g. 1/σ²), and ρ is the modality's robust loss (``robust.py``) with scale
k_m. With ρ = ½ s² this is the weighted least squares ½ Σ w r². A prior is added later by adding a modality;
the solver never changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from torchtrack.tracking import robust


@dataclass
class Residuals:
    """One residual block of a modality at one linearisation point.

    Attributes:
        r: residuals (B, M).
        J: Jacobian ∂r/∂pose (B, M, P), or None when the caller asked for residuals only.
        w: per-row confidence weights (B, M) ≥ 0, or None for all ones. Rows of one unit should share a weight.
        name: the modality's name (for logs and TensorBoard).
        group: rows per robust unit (M must be a multiple of it): 1 for scalar rows, 3 for point-to-line.
    """

    r: torch.Tensor
    J: Optional[torch.Tensor] = None
    w: Optional[torch.Tensor] = None
    name: str = ""
    group: int = 1

    def validate(self, batch: int, n_params: int) -> "Residuals":
        """Raise ValueError unless the shapes agree with B = ``batch`` problems and P = ``n_params``."""
        if self.r.dim() != 2 or self.r.shape[0] != batch:
            raise ValueError(f"{self.name}: r must be (B={batch}, M), got {tuple(self.r.shape)}")
        M = self.r.shape[1]
        if self.J is not None and tuple(self.J.shape) != (batch, M, n_params):
            raise ValueError(f"{self.name}: J must be (B, M, P) = {(batch, M, n_params)}, got {tuple(self.J.shape)}")
        if self.w is not None and tuple(self.w.shape) != (batch, M):
            raise ValueError(f"{self.name}: w must be (B, M) = {(batch, M)}, got {tuple(self.w.shape)}")
        if self.group < 1 or M % self.group != 0:
            raise ValueError(f"{self.name}: M = {M} rows is not a multiple of group = {self.group}")
        return self

    def where(self, mask: torch.Tensor, other: "Residuals") -> "Residuals":
        """Per problem: this block where ``mask`` (B,) is true, else ``other`` (same shapes)."""
        m2 = mask[:, None]

        def pick(a, b, m):
            if a is None and b is None:
                return None
            if a is None or b is None:
                raise ValueError(f"{self.name}: cannot merge a block with and one without {'J' if m.dim() == 3 else 'w'}")
            return torch.where(m, a, b)

        return Residuals(
            r=torch.where(m2, self.r, other.r),
            J=pick(self.J, other.J, mask[:, None, None]),
            w=pick(self.w, other.w, m2),
            name=self.name,
            group=self.group,
        )


class Modality:
    """Base class of a residual source for ``levenberg_marquardt``.

    Subclasses implement ``residuals``; those whose correspondences depend on the pose (the region modality
    re-renders) override ``update_correspondences``, which the *tracker* calls between solver runs — never the
    solver itself, so that the cost is one fixed function during one LM run and accept/reject is meaningful.

    Args:
        name: label in logs.
        weight: global weight of the modality in the energy; a float or a (B,) tensor (per problem).
        loss: robust loss, one of ``robust.LOSSES`` ("l2", "huber", "cauchy", "tukey").
        loss_scale: the loss's scale k, in the units of the (whitened) residual norm of one unit.
    """

    def __init__(self, name: str, weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        robust.check_loss(loss, loss_scale)
        self.name = name
        self.weight = weight
        self.loss = loss
        self.loss_scale = float(loss_scale)

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        """Residual block at ``pose`` (B, P); J = ∂r/∂pose (B, M, P) when ``with_jacobian``, else None."""
        raise NotImplementedError(f"{type(self).__name__}.residuals")

    def update_correspondences(self, pose: torch.Tensor) -> None:
        """Re-establish correspondences at ``pose`` (B, P) (a fresh render, new contour matches). No-op here."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, weight={self.weight}, loss={self.loss!r}, k={self.loss_scale})"


class LinearModality(Modality):
    """Affine residuals r = A·pose − b: a soft constraint, a Gaussian pose prior, or a test problem.

    With A = diag(1/σ) restricted to some parameters and b = A·pose_prior this is the prior
    ½ Σ ((χ_j − χ̄_j)/σ_j)²; with A of a finite-difference stencil it is a smoothness term.

    Args:
        A: (B|1, M, P).
        b: (B|1, M).
        w: optional per-row weights (B|1, M).
        group: rows per robust unit.
        (name, weight, loss, loss_scale): see ``Modality``.
    """

    def __init__(self, A: torch.Tensor, b: torch.Tensor, w: Optional[torch.Tensor] = None, *, group: int = 1,
                 name: str = "linear", weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name, weight, loss, loss_scale)
        if A.dim() != 3 or b.dim() != 2 or A.shape[1] != b.shape[1]:
            raise ValueError(f"{name}: A must be (B|1, M, P) and b (B|1, M), got {tuple(A.shape)}, {tuple(b.shape)}")
        self.A, self.b, self.w, self.group = A, b, w, group

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, P = pose.shape
        if self.A.shape[2] != P:
            raise ValueError(f"{self.name}: A has {self.A.shape[2]} columns, the pose has P = {P}")
        A = self.A.to(pose.dtype).expand(B, -1, -1)
        r = torch.einsum("bmp,bp->bm", A, pose) - self.b.to(pose.dtype)
        w = None if self.w is None else self.w.to(pose.dtype).expand(B, -1)
        return Residuals(r=r, J=A if with_jacobian else None, w=w, name=self.name, group=self.group)
