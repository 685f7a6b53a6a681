"""The class-agnostic pose prior as a modality: the negative log-likelihood of the database's pose model
(``motion/posemodel.py``, a Gaussian mixture over the joint angles), added where no motion-template prior acts.

At each correspondence update the component k of highest responsibility at the current pose is fixed (as
SMPLify's max-component approximation of the mixture), and the rows are that component's whitened deviation

    r = L_k⁻¹ (θ − μ_k),    ½‖r‖² = −log N(θ; μ_k, Σ_k) + const,    ∂r/∂θ = L_k⁻¹  (J rows, root columns zero),

so within one LM run the cost is one fixed function, as the solver requires.

Where the images determine the pose, the prior must not pull it off them. With an image modality and an
information scale κ > 0 the prior acts only in the directions the images leave undetermined
(``information.py``): the rows become

    r = L_k⁻¹ M (θ − μ_k),    M = V diag(√f) Vᵀ,    f_i = κ / (κ + λ_i) over the image's Gauss–Newton H_J,

again fixed within one LM run. κ = 0 is the plain mixture term.
"""

from __future__ import annotations

from typing import Optional

import torch

from torchtrack.motion.posemodel import PoseGMM
from torchtrack.tracking.modalities.information import information_mask
from torchtrack.tracking.modality import Modality, Residuals


class PoseModelModality(Modality):
    """r = L_k⁻¹(θ − μ_k) for B problems (module docstring).

    Args:
        gmm: the pose model (``motion.posemodel.build_pose_model``).
        n_params: P of the pose vector.
        image: the image modality whose information decides where the prior acts (module docstring), updated
            before this one at each correspondence iteration (the tracker updates modalities in order); None =
            everywhere.
        information_scale: κ, cost units per rad² (0 = the plain mixture term).
        (name, weight, loss, loss_scale): see ``Modality``.
    """

    def __init__(self, gmm: PoseGMM, n_params: int, *, image: Optional[Modality] = None,
                 information_scale: float = 0.0, name: str = "pose_model", weight: float = 1.0,
                 loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name, weight, loss, loss_scale)
        if information_scale < 0:
            raise ValueError(f"{name}: information_scale must be ≥ 0, got {information_scale}")
        self.gmm, self.n_params = gmm, int(n_params)
        self.image, self.information_scale = image, float(information_scale)
        self.component: Optional[torch.Tensor] = None
        self.mask: Optional[torch.Tensor] = None          # (B, J, J) M of the module docstring, or None (= I)
        self.factors: Optional[torch.Tensor] = None       # (B, J) f_i, for logs

    def update_correspondences(self, pose: torch.Tensor) -> None:
        """Fix, per problem, the component most responsible for ``pose`` (B, P) and, with an image modality,
        the directions the prior may act in."""
        pose = pose.detach()
        self.component = self.gmm.responsible(pose[:, self.gmm.joint_idx].double())
        self.mask = self.factors = None
        if self.image is not None and self.information_scale > 0:
            self.mask, self.factors = information_mask(self.image, pose, self.gmm.joint_idx,
                                                       self.information_scale)

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, P = pose.shape
        if P != self.n_params:
            raise ValueError(f"{self.name}: pose has P = {P}, expected {self.n_params}")
        k = self.component
        if k is None or k.shape[0] != B:
            k = self.gmm.responsible(pose.detach()[:, self.gmm.joint_idx].double())
        idx = self.gmm.joint_idx
        Linv = self.gmm.whiten[k].to(pose.dtype)                                      # (B, J, J)
        if self.mask is not None and self.mask.shape[0] == B:
            Linv = Linv @ self.mask.to(pose.dtype)
        d = pose[:, idx] - self.gmm.means[k].to(pose.dtype)                           # (B, J)
        r = (Linv @ d[..., None])[..., 0]
        J = None
        if with_jacobian:
            J = pose.new_zeros(B, idx.shape[0], P)
            J[:, :, idx] = Linv
        return Residuals(r=r, J=J, name=self.name, group=1)
