"""A Gaussian term on the pose parameters: the temporal (dynamic-model) term toward the frame's prediction.

It is the residual rows of a diagonal Gaussian (the solver's soft-constraint form, M3T):

    r_j = (χ_j − χ*_j) / σ_j,        J = diag(1/σ_j) on the selected parameters j,

- ``temporal_modality``: χ* = the frame's constant-velocity prediction χ̂ (``Tracker.predict``), σ_j =
  ``sigma_deg`` for every joint angle and the root rotation, the root translation left free: the motion model
  of a Kalman-style tracker. Where the contours of a limb carry no information (floor tiles of the trousers'
  or shoes' colours, say) it holds the limb on its predicted path instead of letting it slide onto tile edges;
  against ~10³ contour lines a σ of a few degrees is negligible for a well-observed limb.

It is not a motion-class prior (Baak et al. Sect. 4): it knows nothing of the motion but its last velocity.
"""

from __future__ import annotations

import math
from typing import Sequence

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


def temporal_modality(param_names: Sequence[str], sigma_deg: float, name: str = "temporal") -> GaussianPoseModality:
    """All angles (the root rotation included) at ``sigma_deg`` degrees, the root translation free; the target
    is set to the prediction each frame."""
    if not sigma_deg > 0:
        raise ValueError(f"{name}: sigma_deg must be positive, got {sigma_deg}")
    trans = torch.tensor([n.startswith("root_t") for n in param_names])
    sigma = torch.where(trans, torch.tensor(math.inf, dtype=torch.float64),
                        torch.tensor(math.radians(sigma_deg), dtype=torch.float64))
    return GaussianPoseModality(param_names, sigma, name=name)
