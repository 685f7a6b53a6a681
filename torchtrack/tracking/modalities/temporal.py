"""Gaussian terms on the pose parameters: a temporal (dynamic-model) term toward the frame's prediction and a
weak anatomical term toward the neutral pose for the parameters silhouettes hardly observe.

Both are the residual rows of a diagonal Gaussian (the solver's soft-constraint form, M3T):

    r_j = (χ_j − χ*_j) / σ_j,        J = diag(1/σ_j) on the selected parameters j,

- ``temporal_modality``: χ* = the frame's constant-velocity prediction χ̂ (``Tracker.predict``), σ_j =
  ``sigma_deg`` for every angle (``sigma_m`` for the root translation, or left free): the motion model of a
  Kalman-style tracker. Where the contours of a limb carry no information — in S4-synth the floor tiles carry
  the trousers' and shoes' colours — it holds the limb on its predicted path instead of letting it slide onto
  tile edges; against ~10³ contour lines a σ of a few degrees is negligible for a well-observed limb.
- ``neutral_modality``: χ* = 0 (the rig's neutral pose) for a few named joints, e.g. the hip ab/adduction and
  twists (hip_x, hip_y) and the neck twist: twists about a limb's own axis change its silhouette hardly at
  all, and a symmetric leg silhouette is explained as well by both legs adducted across each other (crossed
  legs, each hip leading to the other foot) as by the true parallel legs. A wide σ (10–20°) leaves normal
  gait and balancing poses nearly free and only breaks those ties.

Neither is a motion-class prior (Baak et al. Sect. 4): they know nothing of the motion but its last velocity
and the anatomy's neutral pose.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch

from torchtrack.tracking.modality import Modality, Residuals


class GaussianPoseModality(Modality):
    """r = (χ − χ*)/σ on the parameters with a finite σ, for B problems (module docstring).

    Args:
        param_names: the P pose parameter names.
        sigma: (P,) σ per parameter in its own unit (radians, metres); ``inf`` = not constrained.
        (name, weight, loss, loss_scale): see ``Modality``.
    Use: ``set_target(target)`` with χ* (B|1, P) before a solve (default: zeros).
    """

    def __init__(self, param_names: Sequence[str], sigma: torch.Tensor, *, name: str = "gaussian_pose",
                 weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name, weight, loss, loss_scale)
        sigma = torch.as_tensor(sigma, dtype=torch.float64)
        self.param_names = list(param_names)
        if sigma.shape != (len(self.param_names),) or not bool((sigma > 0).all()):
            raise ValueError(f"{name}: sigma must be (P={len(self.param_names)},) positive, got {tuple(sigma.shape)}")
        self.idx = torch.isfinite(sigma).nonzero().squeeze(1)                       # (J,)
        if self.idx.numel() == 0:
            raise ValueError(f"{name}: no parameter has a finite sigma")
        self.inv_sigma = 1.0 / sigma[self.idx]                                      # (J,)
        self.n_params = len(self.param_names)
        self.target = torch.zeros(1, self.n_params, dtype=torch.float64)

    def set_target(self, target: torch.Tensor) -> None:
        """χ* (B|1, P) the pose is pulled toward."""
        if target.dim() != 2 or target.shape[1] != self.n_params:
            raise ValueError(f"{self.name}: target must be (B|1, P={self.n_params}), got {tuple(target.shape)}")
        self.target = target.detach().clone()

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, P = pose.shape
        if P != self.n_params:
            raise ValueError(f"{self.name}: pose has P = {P}, expected {self.n_params}")
        if self.target.shape[0] not in (1, B):
            raise ValueError(f"{self.name}: target for B={self.target.shape[0]} problems, pose has B={B}")
        s = self.inv_sigma.to(pose.dtype)
        r = (pose[:, self.idx] - self.target[:, self.idx].to(pose.dtype)) * s
        J = None
        if with_jacobian:
            n = self.idx.shape[0]
            J = pose.new_zeros(B, n, P)
            J[:, torch.arange(n), self.idx] = s
        return Residuals(r=r, J=J, name=self.name, group=1)


def temporal_modality(param_names: Sequence[str], sigma_deg: float, sigma_m: float = 0.0,
                      name: str = "temporal") -> GaussianPoseModality:
    """All angles at ``sigma_deg`` degrees, the root translation at ``sigma_m`` metres (≤ 0: free); the target
    is set to the prediction each frame."""
    if not sigma_deg > 0:
        raise ValueError(f"{name}: sigma_deg must be positive, got {sigma_deg}")
    trans = torch.tensor([n.startswith("root_t") for n in param_names])
    sig_t = float(sigma_m) if sigma_m > 0 else math.inf
    sigma = torch.where(trans, torch.tensor(sig_t, dtype=torch.float64),
                        torch.tensor(math.radians(sigma_deg), dtype=torch.float64))
    return GaussianPoseModality(param_names, sigma, name=name)


def neutral_modality(param_names: Sequence[str], sigma_deg: Mapping[str, float],
                     name: str = "neutral") -> GaussianPoseModality:
    """The named joint angles toward 0 with σ in degrees, e.g. {"left_hip_y": 15, "neck_y": 15}."""
    names = list(param_names)
    unknown = sorted(set(sigma_deg) - set(names))
    if unknown:
        raise ValueError(f"{name}: unknown parameters {unknown}")
    if any(n.startswith("root_") for n in sigma_deg):
        raise ValueError(f"{name}: the root is not a joint angle")
    sigma = torch.full((len(names),), math.inf, dtype=torch.float64)
    for n, s in sigma_deg.items():
        if not float(s) > 0:
            raise ValueError(f"{name}: sigma of {n} must be positive, got {s}")
        sigma[names.index(n)] = math.radians(float(s))
    return GaussianPoseModality(names, sigma, name=name)
