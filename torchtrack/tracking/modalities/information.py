"""Where the images leave the pose undetermined: the mask by which a joint-angle prior defers to an image
modality (the class-agnostic pose model, ``posemodel.py``, and the motion templates' pose prior, ``priors.py``).

The image energy's Gauss–Newton matrix over the prior's J joint angles, H_J = V diag(λ) Vᵀ (cost units per
rad², robust IRLS form, at the current pose and correspondences), gives per eigen-direction the factor

    f_i = κ / (κ + λ_i)

— near 1 where the contours say little (a leg over floor tiles of its own colour, the head's turn about its own
axis), near 0 where they pin the pose. A prior with rows r = A (θ_J − θ*) then becomes

    r = A M (θ_J − θ*),    M = V diag(√f) Vᵀ,

so its curvature along direction i is scaled by f_i: it acts fully where the images are silent and hardly where
they speak. M is computed at a correspondence update and held fixed through the LM run that follows, so the
solver minimises one fixed cost.
"""

from __future__ import annotations

import torch

from torchtrack.tracking.modality import Modality
from torchtrack.tracking.solver import normal_equations


def information_mask(image: Modality, pose: torch.Tensor, joint_idx: torch.Tensor,
                     scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """M = V diag(√f) Vᵀ (B, J, J) and f (B, J) of the module docstring, float64.

    Args:
        image: the image modality (its ``update_correspondences`` already called for this iteration).
        pose: (B, P) the linearisation point.
        joint_idx: (J,) the prior's parameters in the pose vector.
        scale: κ > 0, cost units per rad².
    """
    if not scale > 0:
        raise ValueError(f"information_mask: the scale κ must be positive, got {scale}")
    blk = image.residuals(pose.detach().double(), with_jacobian=True)
    H, _ = normal_equations([blk], [image])                                           # (B, P, P)
    lam, V = torch.linalg.eigh(H[:, joint_idx][:, :, joint_idx])
    f = scale / (scale + lam.clamp_min(0.0))
    return (V * f.sqrt()[:, None, :]) @ V.transpose(1, 2), f
