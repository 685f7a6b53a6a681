"""Robust losses for iteratively reweighted least squares (IRLS).

Every loss is a function ρ(s; k) of a non-negative residual magnitude ``s`` (the norm of one robust unit: a
scalar row, or the 3-vector of a point-to-line incidence) with a scale ``k`` in the units of ``s``. All are
normalised so that ρ(s) ≈ ½ s² for s ≪ k, i.e. they agree with plain least squares near zero, and the IRLS
weight ω(s) = ρ'(s) / s is 1 at s = 0 (Zhang, "Parameter estimation techniques", IVC 1997, Table 1).

- ``l2``     ρ = ½ s²                                                   ω = 1
- ``huber``  ρ = ½ s² (s ≤ k),   k (s − ½ k) (s > k)                     ω = min(1, k / s)
- ``cauchy`` ρ = ½ k² log(1 + (s/k)²)                                    ω = 1 / (1 + (s/k)²)
- ``tukey``  ρ = k²/6 (1 − (1 − (s/k)²)³) (s ≤ k),   k²/6 (s > k)         ω = (1 − (s/k)²)² (s ≤ k), 0 (s > k)

Huber is convex (the minimiser is unique but outliers still pull linearly); Cauchy and Tukey are redescending
(outliers lose influence entirely with Tukey) but non-convex, so they need a start inside the basin, which
tracking from the previous frame provides. In an IRLS Gauss–Newton / LM step the Hessian is approximated by
Jᵀ diag(ω) J and the gradient is Jᵀ diag(ω) r, with ω evaluated at the current linearisation point.

Shapes: ``s`` is any tensor (..., ); the result has the same shape and dtype.
"""

from __future__ import annotations

import torch

LOSSES = ("l2", "huber", "cauchy", "tukey")


def l2_rho(s: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """ρ(s) = ½ s² (``scale`` is unused; present for a uniform signature)."""
    return 0.5 * s * s


def l2_weight(s: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """ω(s) = 1."""
    return torch.ones_like(s)


def huber_rho(s: torch.Tensor, scale: float) -> torch.Tensor:
    """Huber: ½ s² for |s| ≤ k, k (|s| − ½ k) beyond."""
    a = s.abs()
    return torch.where(a <= scale, 0.5 * a * a, scale * (a - 0.5 * scale))


def huber_weight(s: torch.Tensor, scale: float) -> torch.Tensor:
    """Huber IRLS weight min(1, k / |s|)."""
    return torch.clamp(scale / s.abs().clamp_min(torch.finfo(s.dtype).tiny), max=1.0)


def cauchy_rho(s: torch.Tensor, scale: float) -> torch.Tensor:
    """Cauchy (Lorentzian): ½ k² log(1 + (s/k)²)."""
    return 0.5 * scale * scale * torch.log1p((s / scale) ** 2)


def cauchy_weight(s: torch.Tensor, scale: float) -> torch.Tensor:
    """Cauchy IRLS weight 1 / (1 + (s/k)²)."""
    return 1.0 / (1.0 + (s / scale) ** 2)


def tukey_rho(s: torch.Tensor, scale: float) -> torch.Tensor:
    """Tukey biweight: k²/6 (1 − (1 − (s/k)²)³) for |s| ≤ k, k²/6 beyond."""
    u = torch.clamp((s / scale) ** 2, max=1.0)
    return (scale * scale / 6.0) * (1.0 - (1.0 - u) ** 3)


def tukey_weight(s: torch.Tensor, scale: float) -> torch.Tensor:
    """Tukey IRLS weight (1 − (s/k)²)² for |s| ≤ k, 0 beyond."""
    u = torch.clamp((s / scale) ** 2, max=1.0)
    return (1.0 - u) ** 2


_RHO = {"l2": l2_rho, "huber": huber_rho, "cauchy": cauchy_rho, "tukey": tukey_rho}
_WEIGHT = {"l2": l2_weight, "huber": huber_weight, "cauchy": cauchy_weight, "tukey": tukey_weight}


def check_loss(loss: str, scale: float) -> None:
    """Raise ValueError for an unknown loss name or a non-positive scale."""
    if loss not in _RHO:
        raise ValueError(f"unknown robust loss {loss!r}; expected one of {LOSSES}")
    if not (float(scale) > 0.0):
        raise ValueError(f"robust loss scale must be > 0, got {scale!r}")


def rho(loss: str, s: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """ρ(s; k) of the named loss (one of ``LOSSES``)."""
    check_loss(loss, scale)
    return _RHO[loss](s, scale)


def irls_weight(loss: str, s: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """IRLS weight ω(s) = ρ'(s) / s of the named loss (one of ``LOSSES``)."""
    check_loss(loss, scale)
    return _WEIGHT[loss](s, scale)
