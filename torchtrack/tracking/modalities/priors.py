"""Retrieved motion priors as soft constraints (Baak et al. 2009, Sect. 4; docs/retrieval.md §6).

Each prior is a ``Modality``: extra residual rows of the same least-squares problem as the image evidence, with a
configured weight — to the solver it is indistinguishable from an image modality (M3T's soft constraints). A
prior is built for ONE frame from the frame's active constraint specs (the pipeline turns the allocated specs
into these objects; tracking never sees the specs themselves, nor retrieval).

Residuals are divided by a tolerance σ (metres or radians) so that a weight of 1 makes a violation of σ cost ½,
comparable across kinds. All hinge residuals are *exactly* zero when the constraint holds (their Jacobian rows
are zero there too), so a satisfied prior does not pull at all.

- ``FootOnGroundModality`` (Eq. 8): sole points y_s(χ) pushed onto their ground projections z_s,
  r_s = (y_s(χ) − z_s)/σ, 3 rows per point (group 3). z_s = (x_s, y_s, g) is taken at the linearisation point
  in ``update_correspondences`` and held fixed during one solver run (so the x, y rows are zero there and only
  resist sliding). A sole point within ``tolerance`` of the ground counts as on it: the z row is the dead-zone
  residual sign(h)·max(0, |h| − tol) of its height h above the ground plane. With ``contact_band`` ≥ 0 (ours)
  only the sole points near the foot's lowest one are pushed down; the rest may only not sink below the ground.
- ``MovesToFrontModality`` (F1/2, F40/41 as soft constraints): the displacement, since the previous frame, of a
  limb point q (wrist or ankle) relative to the torso point p = lhip along the torso's forward normal n,
  d(χ) = ⟨n, (q(χ) − p(χ)) − (q⁻ − p⁻)⟩, with n = unit((neck⁻ − lhip⁻) × (rhip⁻ − lhip⁻)) and q⁻, p⁻, neck⁻, ...
  taken at the previous frame's tracked pose (fixed). This is the feature's velPlane(neck, rhip, lhip; q) times
  the frame time, unsmoothed. Hinge r = min(0, d − d_min)/σ: no residual while the point moves to the front by
  at least d_min per frame.
- ``ElbowBentModality`` (F7/8): the interior elbow angle a = ∠(shoulder − elbow, wrist − elbow) of the feature
  points, hinge r = max(0, a − a_max)/σ (a_max = the feature's strict 110° by default).
- ``PosePriorModality``: joint angles Θ (not the root) toward a target Θ* (the source frame's), r = (Θ − Θ*)/σ;
  optionally deferring to the images (``information.py``: only in the directions they leave undetermined).
- ``SafeguardedPrior`` wraps any of them and lowers its weight where it fights the image evidence (beyond the
  paper; see its docstring).
- ``DeferringPrior`` wraps any of them so that it sees the joint angles only along the directions the images
  leave undetermined (ours; ``information.py``).

Jacobians are analytic, through ``rig.jacobian`` (dX/dχ of link-bound points).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

from torchtrack.motion.posemodel import joint_indices
from torchtrack.tracking.modalities.information import information_mask
from torchtrack.tracking.modality import Modality, Residuals
from torchtrack.tracking.solver import normal_equations, robust_cost

SIDES = ("left", "right")
PRIOR_MODALITY_KINDS = ("foot_on_ground", "foot_to_front", "hand_to_front", "elbow_bent", "pose")


def _check_side(side: str, who: str) -> str:
    if side not in SIDES:
        raise ValueError(f"{who}: side must be 'left' or 'right', got {side!r}")
    return side


def _expand_pose(x: torch.Tensor, B: int, P: int, who: str) -> torch.Tensor:
    if x.dim() != 2 or x.shape[1] != P or x.shape[0] not in (1, B):
        raise ValueError(f"{who}: expected (B|1, P={P}), got {tuple(x.shape)}")
    return x.expand(B, -1)


class FootOnGroundModality(Modality):
    """Sole points of one foot pushed onto the ground plane z = ``ground`` (paper Eq. 8).

    Args:
        rig: ``torchtrack.rig.Rig`` (``sole_points(side)``, ``jacobian``).
        side: "left" | "right".
        sigma: tolerance in metres that one unit of residual stands for.
        tolerance: dead zone in metres: a sole point at height |h| ≤ tolerance is on the ground.
        contact_band: negative (default) = every sole point is pushed onto the ground, as in Eq. 8. ≥ 0 (ours,
            a contact model): only the sole points within this height (m) of the foot's lowest one at the
            linearisation point are (the *contact* points: all of a flat foot, the toe row at heel-off, the heel
            row at toe-on); the others only may not go below the ground (hinge min(0, h + tolerance)) and have no
            x, y rows, so a foot rolling over its toe or heel is not flattened.
        ground: height of the ground plane (world z up).
        pose: optional (B, P) linearisation point at which to take the projections z_s right away.
        (name, weight, loss, loss_scale): see ``Modality``.

    Rows: 3 per sole point, point-major (x, y, z), group 3; M = 3S.
    """

    def __init__(self, rig, side: str, *, sigma: float = 0.02, tolerance: float = 0.005, ground: float = 0.0,
                 contact_band: float = -1.0, pose: Optional[torch.Tensor] = None, name: str = "",
                 weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name or f"foot_on_ground_{side}", weight, loss, loss_scale)
        self.rig, self.side = rig, _check_side(side, "FootOnGroundModality")
        if not sigma > 0 or not tolerance >= 0 or not math.isfinite(float(contact_band)):
            raise ValueError(f"{self.name}: need sigma > 0, tolerance >= 0 and a finite contact_band, got "
                             f"{sigma}, {tolerance}, {contact_band}")
        self.sigma, self.tolerance, self.ground = float(sigma), float(tolerance), float(ground)
        self.contact_band = float(contact_band)
        self.link_idx, self.local = rig.sole_points(side)            # (S,), (S, 3)
        self.projection: Optional[torch.Tensor] = None               # z_s (B, S, 3)
        self.contact: Optional[torch.Tensor] = None                  # (B, S) bool: pushed onto the ground
        if pose is not None:
            self.update_correspondences(pose)

    def sole_positions(self, pose: torch.Tensor) -> torch.Tensor:
        """World sole points y_s (B, S, 3) at ``pose`` (B, P)."""
        return self.rig.bound_points(pose, self.link_idx, self.local.to(pose.dtype))

    def update_correspondences(self, pose: torch.Tensor) -> None:
        """z_s = ground projection of y_s at ``pose`` (B, P), and the contact points, fixed until the next call."""
        z = self.sole_positions(pose).detach().clone()
        h = z[..., 2] - self.ground                                  # (B, S)
        if self.contact_band < 0:
            self.contact = torch.ones_like(h, dtype=torch.bool)
        else:
            self.contact = h <= h.min(dim=-1, keepdim=True).values + self.contact_band
        z[..., 2] = self.ground
        self.projection = z

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        if self.projection is None:
            raise RuntimeError(f"{self.name}: update_correspondences(pose) before residuals (z_s is unset)")
        B = pose.shape[0]
        if with_jacobian:
            X, J = self.rig.jacobian(pose, self.link_idx, self.local.to(pose.dtype))  # (B,S,3), (B,S,3,P)
        else:
            X, J = self.sole_positions(pose), None
        contact = self.contact.expand(B, -1)                                         # (B, S)
        r = X - self.projection.to(pose.dtype).expand(B, -1, -1)                   # (B, S, 3)
        h = r[..., 2]
        # contact points: dead zone |h| <= tol; the others: only below the ground, h < -tol
        idle = (h.abs() <= self.tolerance) | (~contact & (h >= -self.tolerance))
        r = torch.cat([r[..., :2].masked_fill(~contact[..., None], 0.0),
                       (h - self.tolerance * h.sign()).masked_fill(idle, 0.0)[..., None]], -1)
        if J is not None:
            J = J.clone()
            J[..., :2, :] = J[..., :2, :].masked_fill(~contact[..., None, None], 0.0)
            J[..., 2, :] = J[..., 2, :].masked_fill(idle[..., None], 0.0)
            J = J.reshape(B, -1, J.shape[-1]) / self.sigma
        return Residuals(r=r.reshape(B, -1) / self.sigma, J=J, name=self.name, group=3)


# points of the feature definitions (docs/retrieval.md §3): F1/2 hands, F40/41 feet, plane (neck, rhip, lhip)
LIMB_POINTS = {("hand", "right"): "rwrist", ("hand", "left"): "lwrist",
               ("foot", "right"): "rankle", ("foot", "left"): "lankle"}
TORSO_POINTS = ("neck", "rhip", "lhip")


def forward_normal(neck: torch.Tensor, rhip: torch.Tensor, lhip: torch.Tensor) -> torch.Tensor:
    """Forward normal of the torso plane (neck, rhip, lhip), unit((neck − lhip) × (rhip − lhip)): (..., 3) each
    → (..., 3). Points forward (docs/retrieval.md §3 notes; +x for the rig's rest pose)."""
    n = torch.linalg.cross(neck - lhip, rhip - lhip, dim=-1)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


class MovesToFrontModality(Modality):
    """A hand (wrist) or foot (ankle) moves to the front relative to the torso (F1/2, F40/41; paper Sect. 4).

    d(χ) = ⟨n⁻, (q(χ) − lhip(χ)) − (q⁻ − lhip⁻)⟩ is the limb point's displacement since the previous frame,
    relative to the left hip (the feature's plane point), along the previous frame's torso forward normal n⁻;
    one hinge row r = min(0, d − d_min)/σ, zero (with a zero Jacobian row) when d ≥ d_min.

    Args:
        rig: ``torchtrack.rig.Rig``.
        limb: "hand" | "foot".  side: "left" | "right".
        previous_pose: (B|1, P) the previous frame's tracked pose (the reference; fixed).
        min_displacement: d_min in metres per frame (e.g. a minimum speed × frame time; 0 = just forward).
        sigma: metres per unit residual.
        (name, weight, loss, loss_scale): see ``Modality``.
    """

    def __init__(self, rig, limb: str, side: str, previous_pose: torch.Tensor, *, min_displacement: float = 0.0,
                 sigma: float = 0.01, name: str = "", weight: float | torch.Tensor = 1.0, loss: str = "l2",
                 loss_scale: float = 1.0):
        super().__init__(name or f"{limb}_to_front_{side}", weight, loss, loss_scale)
        if (limb, side) not in LIMB_POINTS:
            raise ValueError(f"MovesToFrontModality: limb must be 'hand' or 'foot' and side 'left' or 'right', "
                             f"got {limb!r}, {side!r}")
        if not sigma > 0:
            raise ValueError(f"{self.name}: sigma must be positive, got {sigma}")
        self.rig, self.limb, self.side = rig, limb, side
        self.sigma, self.min_displacement = float(sigma), float(min_displacement)
        self.link_idx, self.local = rig.point_binding([LIMB_POINTS[limb, side], "lhip"])   # (2,), (2, 3)
        self.set_reference(previous_pose)

    def set_reference(self, previous_pose: torch.Tensor) -> None:
        """Take q⁻ − lhip⁻ (B|1, 3) and the forward normal n⁻ (B|1, 3) from ``previous_pose`` (B|1, P)."""
        X = self.rig.points(previous_pose.detach(), [LIMB_POINTS[self.limb, self.side], *TORSO_POINTS])
        self.reference = X[:, 0] - X[:, 3]                    # q⁻ − lhip⁻
        self.forward = forward_normal(X[:, 1], X[:, 2], X[:, 3])

    def displacement(self, pose: torch.Tensor, with_jacobian: bool = True
                     ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """d (B,) and ∂d/∂χ (B, P) (or None) at ``pose`` (B, P)."""
        B = pose.shape[0]
        n = self.forward.to(pose.dtype).expand(B, -1)
        if with_jacobian:
            X, JX = self.rig.jacobian(pose, self.link_idx, self.local.to(pose.dtype))   # (B,2,3), (B,2,3,P)
        else:
            X, JX = self.rig.bound_points(pose, self.link_idx, self.local.to(pose.dtype)), None
        rel = X[:, 0] - X[:, 1] - self.reference.to(pose.dtype).expand(B, -1)
        d = (n * rel).sum(-1)
        J = None if JX is None else torch.einsum("bk,bkp->bp", n, JX[:, 0] - JX[:, 1])
        return d, J

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        d, Jd = self.displacement(pose, with_jacobian)
        active = d < self.min_displacement                                           # (B,)
        r = torch.where(active, d - self.min_displacement, torch.zeros_like(d))[:, None] / self.sigma
        J = None if Jd is None else (Jd * active[:, None].to(Jd.dtype))[:, None, :] / self.sigma
        return Residuals(r=r, J=J, name=self.name, group=1)


ELBOW_POINTS = {"right": ("rshoulder", "relbow", "rwrist"), "left": ("lshoulder", "lelbow", "lwrist")}


def elbow_angle(shoulder: torch.Tensor, elbow: torch.Tensor, wrist: torch.Tensor) -> torch.Tensor:
    """Interior elbow angle (radians, π = straight arm) of the feature angleJoint(shoulder, wrist; elbow):
    (..., 3) each → (...). atan2 form, accurate near 0 and π."""
    u, v = shoulder - elbow, wrist - elbow
    return torch.atan2(torch.linalg.cross(u, v, dim=-1).norm(dim=-1), (u * v).sum(-1))


class ElbowBentModality(Modality):
    """Soft bound on the interior elbow angle a (F7/8, elbowBent): r = max(0, a − a_max)/σ.

    ∂a/∂wrist = −e_v/|v|, ∂a/∂shoulder = −e_u/|u|, ∂a/∂elbow = −(∂a/∂shoulder + ∂a/∂wrist), with
    u = shoulder − elbow, v = wrist − elbow and e_v (e_u) the unit component of û (v̂) orthogonal to v (u): moving
    the wrist toward the upper arm closes the angle. For a straight arm (sin a < 1e-6) the angle is not
    differentiable and both e_u, e_v are replaced by the direction in which the elbow joint moves the wrist
    (its column of the rig Jacobian, made orthogonal to the forearm) — the one-sided derivative of the bend.

    Args:
        rig: ``torchtrack.rig.Rig``.  side: "left" | "right".
        max_angle_deg: a_max (110° = the feature's strict threshold; 120° the lenient one).
        sigma_deg: degrees per unit residual.
        (name, weight, loss, loss_scale): see ``Modality``.
    """

    def __init__(self, rig, side: str, *, max_angle_deg: float = 110.0, sigma_deg: float = 10.0, name: str = "",
                 weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name or f"elbow_bent_{side}", weight, loss, loss_scale)
        self.rig, self.side = rig, _check_side(side, "ElbowBentModality")
        if not sigma_deg > 0 or not 0 < max_angle_deg < 180:
            raise ValueError(f"{self.name}: need sigma_deg > 0 and 0 < max_angle_deg < 180")
        self.max_angle, self.sigma = math.radians(max_angle_deg), math.radians(sigma_deg)
        self.link_idx, self.local = rig.point_binding(list(ELBOW_POINTS[side]))     # (3,), (3, 3)
        self.joint = list(rig.param_names).index(f"{side}_elbow")

    def angle(self, pose: torch.Tensor) -> torch.Tensor:
        """Interior elbow angle (B,) radians at ``pose`` (B, P)."""
        X = self.rig.bound_points(pose, self.link_idx, self.local.to(pose.dtype))
        return elbow_angle(X[:, 0], X[:, 1], X[:, 2])

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        if not with_jacobian:
            a = self.angle(pose)
            return Residuals(r=(a - self.max_angle).clamp_min(0.0)[:, None] / self.sigma, name=self.name)
        X, JX = self.rig.jacobian(pose, self.link_idx, self.local.to(pose.dtype))       # (B,3,3), (B,3,3,P)
        S, E, W = X.unbind(1)
        a = elbow_angle(S, E, W)
        u, v = S - E, W - E
        lu, lv = u.norm(dim=-1, keepdim=True), v.norm(dim=-1, keepdim=True)
        uh, vh = u / lu, v / lv
        c = (uh * vh).sum(-1, keepdim=True)
        e_v, e_u = uh - c * vh, vh - c * uh
        straight = e_v.norm(dim=-1) < 1e-6                                             # (B,)
        bend = JX[:, 2, :, self.joint] - JX[:, 1, :, self.joint]                      # wrist − elbow motion
        bend = bend - (bend * vh).sum(-1, keepdim=True) * vh
        unit = lambda x: x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)            # noqa: E731
        e_v = torch.where(straight[:, None], unit(bend), unit(e_v))
        e_u = torch.where(straight[:, None], unit(bend), unit(e_u))
        dS, dW = -e_u / lu, -e_v / lv                                                  # ∂a/∂S, ∂a/∂W (B, 3)
        Ja = (torch.einsum("bk,bkp->bp", dS, JX[:, 0]) + torch.einsum("bk,bkp->bp", dW, JX[:, 2])
              - torch.einsum("bk,bkp->bp", dS + dW, JX[:, 1]))                         # (B, P)
        active = a > self.max_angle
        r = torch.where(active, a - self.max_angle, torch.zeros_like(a))[:, None] / self.sigma
        J = (Ja * active[:, None].to(Ja.dtype))[:, None, :] / self.sigma
        return Residuals(r=r, J=J, name=self.name, group=1)


class PosePriorModality(Modality):
    """Joint angles toward a target: r_j = (χ_j − Θ*_j)/σ for the joint-angle parameters j (not the root).

    Computed as a difference first (not as A·χ − b), so r is exactly zero at χ_j = Θ*_j. J is the constant
    selection matrix / σ (B, J, P).

    With an image modality and an information scale κ > 0 (ours, as the class-agnostic pose model does) the
    prior defers to the images: at each ``update_correspondences`` the mask M of ``information.py`` is taken from
    the image's Gauss–Newton matrix over these joints, and the rows become r = M (χ_J − Θ*)/σ, J = M·S/σ, fixed
    until the next update. A target that disagrees with what the images pin (the subject's own style of holding
    the head, say) then hardly pulls; where the images leave a direction open (a limb over background of its
    colour, a turn they cannot see) the prior decides as before.

    Args:
        param_names: the P pose parameter names; the joints are those not starting with ``root_`` (or
            ``joints`` when given).
        target: (B|1, J) or (J,) target angles Θ* (radians) of the J selected joints, in parameter order.
        sigma_deg: degrees per unit residual.
        joints: optional names of the parameters to constrain.
        image: the image modality to defer to, updated before this one at each correspondence iteration (the
            tracker updates modalities in list order); None = the plain prior.
        information_scale: κ, cost units per rad² (0 = the plain prior, whatever ``image`` is).
        (name, weight, loss, loss_scale): see ``Modality``.
    """

    def __init__(self, param_names: Sequence[str], target: torch.Tensor, *, sigma_deg: float = 10.0,
                 joints: Optional[Sequence[str]] = None, image: Optional[Modality] = None,
                 information_scale: float = 0.0, name: str = "pose_prior",
                 weight: float | torch.Tensor = 1.0, loss: str = "l2", loss_scale: float = 1.0):
        super().__init__(name, weight, loss, loss_scale)
        names = list(param_names)
        joints = [n for n in names if not n.startswith("root_")] if joints is None else list(joints)
        unknown = sorted(set(joints) - set(names))
        if unknown:
            raise ValueError(f"{name}: unknown joints {unknown}")
        if not sigma_deg > 0:
            raise ValueError(f"{name}: sigma_deg must be positive, got {sigma_deg}")
        if not information_scale >= 0:
            raise ValueError(f"{name}: information_scale must be ≥ 0, got {information_scale}")
        self.n_params = len(names)
        self.joint_idx = torch.tensor([names.index(j) for j in joints], dtype=torch.long)
        self.joint_names = tuple(joints)
        self.sigma = math.radians(sigma_deg)
        self.image, self.information_scale = image, float(information_scale)
        self.mask: Optional[torch.Tensor] = None          # (B, J, J) M, or None (= I)
        self.factors: Optional[torch.Tensor] = None       # (B, J) f_i of the last update, for logs
        self.set_target(target)

    def set_target(self, target: torch.Tensor) -> None:
        """Replace Θ* (B|1, J) or (J,)."""
        target = torch.as_tensor(target, dtype=torch.float64)
        if target.dim() == 1:
            target = target[None]
        if target.dim() != 2 or target.shape[1] != len(self.joint_names):
            raise ValueError(f"{self.name}: target must be (B|1, J={len(self.joint_names)}), got "
                             f"{tuple(target.shape)}")
        self.target = target

    def update_correspondences(self, pose: torch.Tensor) -> None:
        """With an image modality and κ > 0, fix the mask M at ``pose`` (B, P)."""
        self.mask = self.factors = None
        if self.image is not None and self.information_scale > 0:
            self.mask, self.factors = information_mask(self.image, pose, self.joint_idx, self.information_scale)

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, P = pose.shape
        if P != self.n_params:
            raise ValueError(f"{self.name}: pose has P = {P}, expected {self.n_params}")
        r = (pose[:, self.joint_idx] - self.target.to(pose.dtype).expand(B, -1)) / self.sigma
        mask = self.mask.to(pose.dtype) if self.mask is not None and self.mask.shape[0] == B else None
        if mask is not None:
            r = (mask @ r[..., None])[..., 0]
        J = None
        if with_jacobian:
            n = len(self.joint_names)
            J = pose.new_zeros(B, n, P)
            if mask is None:
                J[:, torch.arange(n), self.joint_idx] = 1.0 / self.sigma
            else:
                J[:, :, self.joint_idx] = mask / self.sigma
        return Residuals(r=r, J=J, name=self.name, group=1)


class DeferringPrior(Modality):
    """Any prior, seeing the joint angles only through the directions the images leave open (ours; the
    nonlinear counterpart of ``PosePriorModality``'s ``information_scale``).

    At ``update_correspondences(θ₀)`` (after the image modality's) the mask M of ``information.py`` is fixed
    over the joint angles (identity on the root's parameters, whose units differ), and the prior is evaluated at

        r'(θ) = r(θ₀ + M (θ − θ₀)),    J'(θ) = J(θ₀ + M (θ − θ₀)) · M,

    an exact chain rule, so the solver minimises one fixed, consistent cost until the next update. At θ₀ the
    prior's cost is unchanged, but its pull along a direction the contours pin (λ ≫ κ) is scaled by √(κ/(κ+λ)):
    a foot or hand prior can still act where the images are silent, and hardly move what they see.

    Args:
        prior: the wrapped prior (its name, weight, loss are used).
        image: the image modality to defer to.
        information_scale: κ > 0, cost units per rad².
        joint_idx: (J,) the joint-angle parameters (the rest pass through unmasked).
    """

    def __init__(self, prior: Modality, image: Modality, information_scale: float, joint_idx: torch.Tensor):
        if not information_scale > 0:
            raise ValueError(f"{prior.name}: information_scale must be positive, got {information_scale}")
        super().__init__(prior.name, prior.weight, prior.loss, prior.loss_scale)
        self.prior, self.image, self.information_scale = prior, image, float(information_scale)
        self.joint_idx = torch.as_tensor(joint_idx, dtype=torch.long)
        self.anchor: Optional[torch.Tensor] = None       # θ₀ (B, P)
        self.mask: Optional[torch.Tensor] = None         # (B, P, P)
        self.factors: Optional[torch.Tensor] = None      # (B, J), for logs

    def update_correspondences(self, pose: torch.Tensor) -> None:
        self.prior.update_correspondences(pose)
        B, P = pose.shape
        Mj, self.factors = information_mask(self.image, pose, self.joint_idx, self.information_scale)
        M = torch.eye(P, dtype=torch.float64).expand(B, P, P).clone()
        idx = self.joint_idx
        M[:, idx[:, None], idx[None, :]] = Mj
        self.anchor, self.mask = pose.detach().double().clone(), M

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        if self.mask is None or self.mask.shape[0] != pose.shape[0]:
            return self.prior.residuals(pose, with_jacobian)
        M, x0 = self.mask.to(pose.dtype), self.anchor.to(pose.dtype)
        moved = x0 + ((M @ (pose - x0)[..., None])[..., 0])
        blk = self.prior.residuals(moved, with_jacobian)
        J = None if blk.J is None else blk.J @ M
        return Residuals(r=blk.r, J=J, w=blk.w, name=blk.name, group=blk.group)


# ----------------------------------------------------------------------------------------------------------
# Safeguard (beyond the paper): down-weight a prior where it fights the image evidence

class ImageEvidence:
    """The image modality's local quadratic model at a pose, shared by the safeguarded priors of a frame:
    E_I (B,), H_I (B, P, P), g_I (B, P) (robust IRLS form, float64).

    ``model(pose)`` computes it once and then returns the cached model until ``invalidate()`` (called by the
    group's leading ``SafeguardedPrior`` at each correspondence update: the image's correspondences change
    there even when the pose does not)."""

    def __init__(self, image: Modality):
        self.image = image
        self._model = None

    def invalidate(self) -> None:
        self._model = None

    def model(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(E_I, H_I, g_I) at ``pose`` (B, P); call after the image modality's ``update_correspondences``."""
        if self._model is None:
            blk = self.image.residuals(pose, with_jacobian=True)
            E, _ = robust_cost([blk], [self.image])
            H, g = normal_equations([blk], [self.image])
            self._model = (E, H, g)
        return self._model


class SafeguardedPrior(Modality):
    """A prior whose weight is lowered where it fights the image evidence (beyond the paper: its Sect. 6 names
    misallocated priors as the main failure and confidence measures as future work).

    At every ``update_correspondences(pose)`` (after the image modality has updated its own correspondences —
    the tracker calls modalities in list order and the image modality comes first), with the image's local
    model q_I(δ) = E_I + g_Iᵀδ + ½ δᵀH_Iδ and the prior's (H_p, g_p) at full weight:

        δ_I  = −(H_I + D)⁻¹ g_I                 (image alone)
        δ_IP = −(H_I + H_p + D)⁻¹ (g_I + g_p)   (image and prior),   D = ``damping``·diag(H_I) + ``tikhonov``,

    the prior's *fight* is the image cost its pull gives up, relative to what the image alone reaches:
    f = max(0, q_I(δ_IP) − q_I(δ_I)) / max(q_I(δ_I), ε). The weight becomes weight·s with
    s = max(``min_factor``, 1/(1 + (f/``tolerance``)²)): a prior that costs the image ``tolerance`` of its energy
    is halved; one acting along directions the images do not see (depth, left/right swaps) keeps its weight.
    s is fixed until the next update, so one solver run minimises one fixed cost.

    Args:
        prior: the wrapped prior modality (its residuals, loss and name are used; its weight is the base).
        evidence: ``ImageEvidence`` of the image modality (share one per frame).
        tolerance: relative image-cost increase at which the weight is halved.
        min_factor: lower bound of s.
        damping, tikhonov: the regularisation D of the two trial steps (float, (P,) or (B, P) for tikhonov).
        leader: refresh the shared ``evidence`` at each update (True for a lone prior; ``safeguard_priors``
            makes only the first of a group the leader, so the image model is computed once per update).
    """

    def __init__(self, prior: Modality, evidence: ImageEvidence, *, tolerance: float = 0.1,
                 min_factor: float = 0.0, damping: float = 1e-3, tikhonov: float | torch.Tensor = 0.0,
                 leader: bool = True):
        if not tolerance > 0 or not 0 <= min_factor <= 1:
            raise ValueError("SafeguardedPrior: need tolerance > 0 and 0 <= min_factor <= 1")
        super().__init__(prior.name, prior.weight, prior.loss, prior.loss_scale)
        self.prior, self.evidence = prior, evidence
        self.base_weight = prior.weight
        self.tolerance, self.min_factor, self.damping = float(tolerance), float(min_factor), float(damping)
        self.tikhonov, self.leader = tikhonov, leader
        self.factor: Optional[torch.Tensor] = None     # s (B,) of the last update
        self.fight: Optional[torch.Tensor] = None      # f (B,)

    def update_correspondences(self, pose: torch.Tensor) -> None:
        self.prior.update_correspondences(pose)
        if self.leader:
            self.evidence.invalidate()
        B, P = pose.shape
        E, H_I, g_I = self.evidence.model(pose)
        blk = self.prior.residuals(pose, with_jacobian=True)
        H_p, g_p = normal_equations([blk], [self.prior])
        T = torch.as_tensor(self.tikhonov, dtype=torch.float64)
        T = torch.diag_embed(T.expand(B, P)) if T.dim() > 0 else T * torch.eye(P, dtype=torch.float64)
        D = self.damping * torch.diag_embed(torch.diagonal(H_I, dim1=1, dim2=2).clamp_min(1e-9)) + T
        eye = 1e-9 * torch.eye(P, dtype=torch.float64)

        def q_image(delta):
            return E + (g_I * delta).sum(-1) + 0.5 * torch.einsum("bp,bpq,bq->b", delta, H_I, delta)

        d_I = -torch.linalg.solve(H_I + D + eye, g_I)
        d_IP = -torch.linalg.solve(H_I + H_p + D + eye, g_I + g_p)
        base = q_image(d_I)
        self.fight = (q_image(d_IP) - base).clamp_min(0.0) / base.abs().clamp_min(1e-12)
        s = 1.0 / (1.0 + (self.fight / self.tolerance) ** 2)
        self.factor = s.clamp_min(self.min_factor)
        w = torch.as_tensor(self.base_weight, dtype=torch.float64)
        self.weight = w * self.factor

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        return self.prior.residuals(pose, with_jacobian)


def safeguard_priors(priors: Sequence[Modality], image: Modality, **options) -> list[SafeguardedPrior]:
    """Wrap each prior in a ``SafeguardedPrior`` sharing one ``ImageEvidence`` of ``image`` (options: see there).
    Keep the returned order in the modality list (the first refreshes the shared image model)."""
    evidence = ImageEvidence(image)
    return [SafeguardedPrior(p, evidence, leader=(k == 0), **options) for k, p in enumerate(priors)]


# ----------------------------------------------------------------------------------------------------------
# Factory: one prior of a frame from plain data

def build_prior_modality(rig, kind: str, side: str, *, confidence: float = 1.0,
                         target: Optional[torch.Tensor] = None, previous_pose: Optional[torch.Tensor] = None,
                         dt: Optional[float] = None, options: Optional[dict] = None,
                         image: Optional[Modality] = None) -> Modality:
    """Build the soft constraint of one active prior at one frame.

    Args:
        rig: ``torchtrack.rig.Rig``.
        kind: one of ``PRIOR_MODALITY_KINDS``.  side: "left" | "right" (ignored for "pose").
        confidence: multiplies the configured weight (allocation-time confidence, 1 = full).
        target: (J,) or (1, J) joint-angle targets (pose priors), parameters not starting with ``root_``.
        previous_pose: (B|1, P) previous frame's tracked pose (the "to front" priors' reference).
        dt: frame time in seconds (turns ``min_speed`` into the per-frame ``min_displacement``).
        options: the kind's ``[modalities.<kind>]`` section of configs/priors.toml: ``weight``, ``loss``,
            ``loss_scale`` and the constructor's keywords (``min_speed`` in m/s for the "to front" kinds).
        image: the frame's image modality, which a prior with ``information_scale`` > 0 in its options defers
            to: the pose prior by its own mask, the others wrapped in ``DeferringPrior``.
    """
    opts = dict(options or {})
    if kind != "pose":
        scale = float(opts.pop("information_scale", 0.0))
        if scale > 0 and image is not None:
            inner = build_prior_modality(rig, kind, side, confidence=confidence, target=target,
                                         previous_pose=previous_pose, dt=dt, options=opts)
            return DeferringPrior(inner, image, scale, joint_indices(rig.param_names))
    weight = float(opts.pop("weight", 1.0)) * float(confidence)
    common = {"weight": weight, "loss": opts.pop("loss", "l2"), "loss_scale": float(opts.pop("loss_scale", 1.0))}
    if kind == "foot_on_ground":
        return FootOnGroundModality(rig, side, **opts, **common)
    if kind in ("foot_to_front", "hand_to_front"):
        if previous_pose is None:
            raise ValueError(f"{kind}: needs previous_pose (the previous frame's tracked pose)")
        min_speed = float(opts.pop("min_speed", 0.0))
        if min_speed and dt is None:
            raise ValueError(f"{kind}: min_speed needs the frame time dt")
        return MovesToFrontModality(rig, kind.split("_")[0], side, previous_pose,
                                    min_displacement=min_speed * (dt or 0.0), **opts, **common)
    if kind == "elbow_bent":
        return ElbowBentModality(rig, side, **opts, **common)
    if kind == "pose":
        if target is None:
            raise ValueError("pose: needs the target joint angles")
        return PosePriorModality(rig.param_names, torch.as_tensor(target), image=image, **opts, **common)
    raise ValueError(f"unknown prior kind {kind!r}; expected one of {PRIOR_MODALITY_KINDS}")
