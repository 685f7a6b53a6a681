"""Alternative hypotheses for the legs: the crossed-legs ambiguity, and a leg lost over the floor.

Over S4-synth's floor (whose tiles carry the trousers' and shoes' colours) a walking or balancing subject's
legs are often tracked *crossed*: each hip leads to the other foot (both thighs adducted across the midline).
Side views cannot tell the two apart, and the front/back views see the legs against the floor, where the
region evidence is weak, so the tracker stays in that local minimum for tens of frames (docs/figures).

The alternative hypothesis puts each knee and ankle where the *other* leg's knee and ankle are now, found by
a small least-squares inverse kinematics over the leg parameters only (the shared solver, with a point-target
modality ``r = (X(χ) − X*) / σ``, 3 rows per point), then refined on the images like any frame. The tracker
keeps whichever has the better region energy (``RegionModality.image_score``: the seed tracker's
segmentation energy, Σ over the projected silhouette of log p_f / (1 − p_f)).

Under image noise a single leg also gets lost: it swings out over floor tiles of its own colour (abducted or
flexed far from the other leg) and stays there. ``mirrored_leg`` restarts one leg from the mirror image of the
other leg's joint angles (the sides' Euler conventions from ``motion.mirror_pose``): a pose near the body from
which the refinement on the images can find the leg again.

``model_leg`` restarts one leg from the database instead: its joint angles become their mean given the rest of
the body under the class-agnostic pose model (``motion/posemodel.py``, ``PoseGMM.conditional_mean``) — where
the body stands, kicks or balances, the leg where people in the database put it then. Like every hypothesis it
is only taken where, refined on the images, it explains them better.
"""

from __future__ import annotations

import torch

from torchtrack.motion.motion import mirror_pose
from torchtrack.tracking.modality import Modality, Residuals
from torchtrack.tracking.solver import levenberg_marquardt

LEG_MARKERS = (("lknee", "rknee"), ("lankle", "rankle"))


class PointTargetModality(Modality):
    """r = (X(χ) − X*) / σ for link-bound points X (3 rows per point).

    Args:
        rig: the ``Rig``.  link_idx: (N,) long.  local: (N, 3) link-local points.  target: (B, N, 3) world.
        sigma: metres per unit residual.
    """

    def __init__(self, rig, link_idx: torch.Tensor, local: torch.Tensor, target: torch.Tensor, sigma: float = 0.01,
                 name: str = "point_target"):
        super().__init__(name, 1.0, "l2", 1.0)
        self.rig, self.link_idx, self.local, self.target, self.sigma = rig, link_idx, local, target, float(sigma)

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B = pose.shape[0]
        local = self.local.to(pose.dtype)
        if with_jacobian:
            X, JX = self.rig.jacobian(pose, self.link_idx, local)
            J = (JX / self.sigma).reshape(B, -1, pose.shape[1])
        else:
            X, J = self.rig.bound_points(pose, self.link_idx, local), None
        r = ((X - self.target.to(pose.dtype)) / self.sigma).reshape(B, -1)
        return Residuals(r=r, J=J, name=self.name, group=3)


LEG_JOINTS = ("_hip_", "_knee", "_ankle_")


def leg_mask(param_names) -> torch.Tensor:
    """(P,) bool: the hip, knee and ankle parameters of both legs."""
    return leg_param_mask(param_names, "left") | leg_param_mask(param_names, "right")


def uncrossed_legs(rig, pose: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, iters: int = 10
                   ) -> torch.Tensor:
    """The pose (B, P) whose left knee/ankle sit where the right ones are in ``pose`` and vice versa (legs only;
    the rest of the pose is unchanged)."""
    names = list(rig.marker_names)
    link_idx, local = rig.marker_binding()
    pick = [names.index(a) for pair in LEG_MARKERS for a in pair]
    swap = [names.index(b) for pair in LEG_MARKERS for b in pair[::-1]]
    now = rig.markers(pose.double())                                                # (B, 15, 3)
    target = now[:, swap]
    mod = PointTargetModality(rig, link_idx[pick], local[pick], target)
    start = pose.double().clone()
    out, _ = levenberg_marquardt(start, [mod], iters, damping_init=1e-2, lower=lower.double(), upper=upper.double(),
                                 free_mask=leg_mask(rig.param_names), tikhonov=1e-3)
    return out.to(pose.dtype)


def leg_param_mask(param_names, side: str) -> torch.Tensor:
    """(P,) bool: the hip, knee and ankle parameters of one leg (``side`` "left" or "right")."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return torch.tensor([n.startswith(side + "_") and any(k in n for k in LEG_JOINTS) for n in param_names])


def _within(pose: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """``pose`` (B, P) clamped into the joint limits (P,)."""
    return torch.minimum(torch.maximum(pose, lower.to(pose.dtype)), upper.to(pose.dtype))


def model_leg(rig, pose: torch.Tensor, side: str, gmm, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """The pose (B, P) whose ``side`` leg takes its conditional mean given the rest of the body's joint angles
    under ``gmm`` (a ``motion.posemodel.PoseGMM``; the root unchanged), clamped into the joint limits."""
    idx = gmm.joint_idx
    free = leg_param_mask(rig.param_names, side)[idx]
    out = pose.clone()
    out[:, idx] = gmm.conditional_mean(pose[:, idx].double(), free).to(pose.dtype)
    return _within(out, lower, upper)


def mirrored_leg(rig, pose: torch.Tensor, side: str, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """The pose (B, P) whose ``side`` leg takes the mirror image of the other leg's joint angles (the rest of
    the pose unchanged), clamped into the joint limits."""
    mask = leg_param_mask(rig.param_names, side)
    out = torch.where(mask, mirror_pose(pose), pose)
    return _within(out, lower, upper)
