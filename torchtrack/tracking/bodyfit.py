"""Fitting the rig — pose of the first frames *and* the subject's body — to 2D keypoints in all views.

One robust least-squares problem on the tracker's solver (``solver.levenberg_marquardt``): the parameter
vector is x = [χ_1 … χ_F, s] (F poses of P parameters, then the S segment-length factors of
``torchtrack.rig.body``), the energy

    E(x) = Σ_f Σ_c Σ_n ρ(‖√conf · (π_c(X_n(χ_f; s)) − u_fcn) / σ‖)                (keypoint reprojection)
         + Σ_k ((s_k − 1) / σ_s)²                                                (body prior)
         + Σ_f ‖W (χ_{f+1} − χ_f)‖²                                              (smooth first frames)

with the joint limits as bounds, s in [0.6, 1.6]. The Jacobian is analytic: the rig's point Jacobian for the
poses, ``BodyDerivative`` for the lengths, ``project_with_jacobian`` for the cameras. It runs in three stages
from a start pose built from the keypoints triangulated at the first frame (root position and heading):
the root alone, then all poses, then poses and body together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from torchtrack.rig.body import LENGTH_SEGMENTS, SCALE_RANGE, Body, BodyDerivative, site_factors
from torchtrack.tracking.modalities.keypoints import project_with_jacobian, site_binding
from torchtrack.tracking.modality import LinearModality, Modality, Residuals
from torchtrack.tracking.solver import levenberg_marquardt


@dataclass
class BodyFitConfig:
    """Settings of the keypoint fit (``[init]`` in configs/recording.toml).

    Attributes:
        sigma_px: keypoint noise, pixels of the original images (one unit of residual).
        loss, loss_scale: robust loss on each keypoint's 2-vector (detectors confuse left and right).
        min_conf: keypoints below this confidence are ignored.
        body_sigma: σ of the prior on the length factors toward the bundled rig's (1).
        smooth_rad, smooth_m: σ of the frame-to-frame change of joint angles (rad) / root position (m).
        spine_sigma: σ (rad) of a prior holding the chest joint's angles near 0: the hip keypoints lie on the
            pelvis' lateral axis, so its pitch is seen only through the spine, and pelvis pitch, spine bend and
            trunk length trade off against each other without it.
        iterations: LM iterations of the three stages (root, poses, poses and body).
        fit_body: False = keep the bundled rig's body (fit the poses only).
    """

    sigma_px: float = 6.0
    loss: str = "cauchy"
    loss_scale: float = 2.0
    min_conf: float = 0.3
    body_sigma: float = 0.15
    smooth_rad: float = 0.1
    smooth_m: float = 0.03
    spine_sigma: float = 0.2
    iterations: tuple[int, int, int] = (15, 30, 40)
    fit_body: bool = True


@dataclass
class BodyFit:
    """Result of ``fit_body``: ``rig`` (the subject's), ``body``, ``poses`` (F, P) float64, ``reprojection_px``
    (F, C, N) pinhole pixel error per keypoint (NaN where none), ``cost`` per stage."""

    rig: object
    body: Body
    poses: torch.Tensor
    reprojection_px: torch.Tensor
    cost: list = field(default_factory=list)


class BodyFitModality(Modality):
    """Keypoint reprojection of F frames over x = [χ_1 … χ_F, s] (module docstring). One problem (B = 1).

    Args:
        rig: the bundled (nominal) rig.  cameras: ``CameraSet`` the keypoints are expressed in (pinhole).
        sites: site names; site_table: site → (link, nominal offset).
        uv: (F, C, N, 2) keypoints (undistorted pixels); conf: (F, C, N).
        thickness: thickness factors of the body (kept fixed here).
    """

    def __init__(self, rig, cameras, sites, site_table, uv: torch.Tensor, conf: torch.Tensor, *,
                 thickness: Optional[dict] = None, sigma_px: float = 6.0, min_conf: float = 0.3,
                 loss: str = "cauchy", loss_scale: float = 2.0):
        super().__init__("keypoints", 1.0, loss, loss_scale)
        self.rig, self.cameras = rig, cameras
        self.link_idx, self.local0 = site_binding(rig, sites, site_table, nominal=True)
        self.links = [site_table[s][0] for s in sites]
        self.deriv = BodyDerivative(rig, self.link_idx, self.local0)
        ok = torch.isfinite(uv).all(-1) & (conf >= min_conf)
        self.uv = torch.where(ok[..., None], uv, torch.zeros_like(uv)).double().permute(0, 2, 1, 3)  # (F,N,C,2)
        self.sw = torch.where(ok, conf.clamp(0, 1), torch.zeros_like(conf)).double().sqrt().permute(0, 2, 1)
        self.sigma = float(sigma_px)
        self.F, self.P, self.S = uv.shape[0], rig.n_params, len(LENGTH_SEGMENTS)
        self.thickness = dict(thickness or {})
        self._rigs: dict[tuple, object] = {}

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (1, F·P + S) → poses (F, P), length factors (S,)."""
        return x[0, :self.F * self.P].view(self.F, self.P), x[0, self.F * self.P:]

    def body_rig(self, s: torch.Tensor):
        key = tuple(round(v, 12) for v in s.tolist())
        if key not in self._rigs:
            if len(self._rigs) > 8:
                self._rigs.clear()
            body = Body.from_vector(s, self.thickness)
            self._rigs[key] = self.rig.with_body(body)
        return self._rigs[key]

    def residuals(self, x: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        poses, s = self.split(x.double())
        rig = self.body_rig(s)
        local = self.local0 * site_factors(rig.body, self.links)
        if with_jacobian:
            X, JX = rig.jacobian(poses, self.link_idx, local)                     # (F,N,3), (F,N,3,P)
        else:
            X = rig.bound_points(poses, self.link_idx, local)
        uv, D = project_with_jacobian(self.cameras, X)                            # (F,N,C,2), (F,N,C,2,3)
        scale = (self.sw / self.sigma)[..., None]                                 # (F,N,C,1)
        r = ((uv - self.uv) * scale).reshape(1, -1)
        J = None
        if with_jacobian:
            JS = self.deriv(rig.link_transforms(poses))                            # (F,N,3,S)
            Jp = torch.einsum("fncij,fnjp->fncip", D, JX) * scale[..., None]     # (F,N,C,2,P)
            Js = torch.einsum("fncij,fnjs->fncis", D, JS) * scale[..., None]     # (F,N,C,2,S)
            F, N, C = Jp.shape[:3]
            rows = N * C * 2
            J = x.new_zeros(F, rows, F * self.P + self.S, dtype=torch.float64)
            for f in range(F):
                J[f, :, f * self.P:(f + 1) * self.P] = Jp[f].reshape(rows, self.P)
            J[:, :, F * self.P:] = Js.reshape(F, rows, self.S)
            J = J.reshape(1, F * rows, -1)
        return Residuals(r=r, J=J, name=self.name, group=2)

    def reprojection_px(self, x: torch.Tensor) -> torch.Tensor:
        """(F, C, N) pinhole pixel distance of each site to its keypoint (NaN where missing)."""
        poses, s = self.split(x.double())
        rig = self.body_rig(s)
        X = rig.bound_points(poses, self.link_idx, self.local0 * site_factors(rig.body, self.links))
        uv, _ = project_with_jacobian(self.cameras, X)
        d = (uv - self.uv).norm(dim=-1)
        return torch.where(self.sw > 0, d, torch.full_like(d, float("nan"))).permute(0, 2, 1)


def triangulate(cameras, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted linear (DLT) triangulation. uv (C, N, 2) pinhole pixels, w (C, N) ≥ 0 → (N, 3), NaN where
    fewer than two views have weight."""
    K, R, t = (cameras._K64.numpy(), cameras._R64.numpy(), cameras._t64.numpy())
    Pm = K @ np.concatenate([R, t[:, :, None]], axis=2)                  # (C, 3, 4)
    N = uv.shape[1]
    out = np.full((N, 3), np.nan)
    for n in range(N):
        rows = []
        for c in range(len(Pm)):
            if w[c, n] > 0 and np.isfinite(uv[c, n]).all():
                u, v = uv[c, n]
                rows += [w[c, n] * (u * Pm[c, 2] - Pm[c, 0]), w[c, n] * (v * Pm[c, 2] - Pm[c, 1])]
        if len(rows) >= 4:
            _, _, vt = np.linalg.svd(np.asarray(rows))
            X = vt[-1]
            if abs(X[3]) > 1e-12:
                out[n] = X[:3] / X[3]
    return out


def start_pose(rig, sites, X: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> torch.Tensor:
    """A start pose (P,) from triangulated sites X (N, 3): the root at the hips' midpoint, heading from the
    hip (or shoulder) line, upright, joint angles zero. Needs both hips or both shoulders."""
    idx = {s: i for i, s in enumerate(sites)}
    pose = torch.zeros(rig.n_params, dtype=torch.float64)

    def pair(a, b):
        pa, pb = X[idx[a]], X[idx[b]]
        return (pa, pb) if np.isfinite(pa).all() and np.isfinite(pb).all() else None

    hips, shoulders = pair("lhip", "rhip"), pair("lshoulder", "rshoulder")
    if hips is None and shoulders is None:
        raise ValueError("neither both hips nor both shoulders could be triangulated")
    left, right = hips if hips is not None else shoulders
    centre = (left + right) / 2 if hips is not None else (left + right) / 2 - 0.5 * up
    lateral = right - left
    forward = np.cross(-lateral, up)                       # the rig faces +x with its right at −y (zero pose)
    yaw = math.atan2(forward[1], forward[0])
    names = list(rig.param_names)
    pose[names.index("root_tx")], pose[names.index("root_ty")], pose[names.index("root_tz")] = map(float, centre)
    pose[names.index("root_rz")] = yaw
    return pose


def fit_body(rig, cameras, sites, site_table, uv: torch.Tensor, conf: torch.Tensor,
             cfg: Optional[BodyFitConfig] = None, thickness: Optional[dict] = None) -> BodyFit:
    """Fit F poses and the body to keypoints (module docstring).

    Args:
        rig: the bundled rig (float64 advisable).  cameras: ``CameraSet`` of the keypoints' pinhole cameras.
        sites, site_table: the N site names and their (link, nominal offset).
        uv: (F, C, N, 2) keypoints in undistorted pixels (NaN = missing); conf: (F, C, N).
    Raises: ValueError when the first frame's hips or shoulders are not seen in two views.
    """
    cfg = cfg or BodyFitConfig()
    mod = BodyFitModality(rig, cameras, sites, site_table, uv, conf, thickness=thickness, sigma_px=cfg.sigma_px,
                          min_conf=cfg.min_conf, loss=cfg.loss, loss_scale=cfg.loss_scale)
    F, P, S = mod.F, mod.P, mod.S
    w0 = np.where(conf[0].numpy() >= cfg.min_conf, conf[0].numpy(), 0.0)
    X0 = triangulate(cameras, uv[0].numpy(), w0)
    pose0 = start_pose(rig, sites, X0)
    x = torch.cat([pose0.repeat(F), torch.ones(S, dtype=torch.float64)])[None]
    lo_p, hi_p = rig.lower.double(), rig.upper.double()
    lower = torch.cat([lo_p.repeat(F), torch.full((S,), 0.6, dtype=torch.float64)])
    upper = torch.cat([hi_p.repeat(F), torch.full((S,), 1.6, dtype=torch.float64)])
    lower[F * P:] = max(lower[F * P], SCALE_RANGE[0])

    # body prior and smoothness: linear rows on x
    A_b = torch.zeros(S, F * P + S, dtype=torch.float64)
    A_b[:, F * P:] = torch.eye(S, dtype=torch.float64) / cfg.body_sigma
    b_b = torch.ones(S, dtype=torch.float64) / cfg.body_sigma
    priors: list[Modality] = [LinearModality(A_b[None], b_b[None], name="body_prior")]
    if F > 1:
        trans = torch.tensor([n.startswith("root_t") for n in rig.param_names])
        inv = torch.where(trans, torch.tensor(1.0 / cfg.smooth_m), torch.tensor(1.0 / cfg.smooth_rad)).double()
        A_s = torch.zeros((F - 1) * P, F * P + S, dtype=torch.float64)
        for f in range(F - 1):
            rows = slice(f * P, (f + 1) * P)
            A_s[rows, f * P:(f + 1) * P] = -torch.diag(inv)
            A_s[rows, (f + 1) * P:(f + 2) * P] = torch.diag(inv)
        priors.append(LinearModality(A_s[None], torch.zeros(1, (F - 1) * P, dtype=torch.float64),
                                     name="smooth"))

    if cfg.spine_sigma > 0:
        spine = [i for i, n in enumerate(rig.param_names) if n.startswith("chest_")]
        A_c = torch.zeros(F * len(spine), F * P + S, dtype=torch.float64)
        for f in range(F):
            for k, i in enumerate(spine):
                A_c[f * len(spine) + k, f * P + i] = 1.0 / cfg.spine_sigma
        priors.append(LinearModality(A_c[None], torch.zeros(1, A_c.shape[0], dtype=torch.float64), name="spine"))

    root = torch.tensor([n.startswith("root_") for n in rig.param_names])
    stages = [torch.cat([root.repeat(F), torch.zeros(S, dtype=torch.bool)]),
              torch.cat([torch.ones(F * P, dtype=torch.bool), torch.zeros(S, dtype=torch.bool)]),
              torch.ones(F * P + S, dtype=torch.bool)]
    if not cfg.fit_body:
        stages = stages[:2]
    costs = []
    for free, iters in zip(stages, cfg.iterations):
        x, info = levenberg_marquardt(x, [mod, *priors], iters, lower=lower, upper=upper, free_mask=free,
                                      step_tol=1e-9, cost_tol=1e-10)
        costs.append(float(info.final_cost[0]))
    poses, s = mod.split(x)
    body = Body.from_vector(s, thickness)
    return BodyFit(rig=rig.with_body(body), body=body, poses=poses.clone(), reprojection_px=mod.reprojection_px(x),
                   cost=costs)


def fit_thickness(rig, cameras, images: torch.Tensor, pose: torch.Tensor, region_cfg=None, colour_cfg=None,
                  factors: tuple[float, ...] = (0.7, 0.8, 0.9, 1.0, 1.12, 1.25, 1.4), regroup=None,
                  log=None) -> tuple[dict, dict]:
    """Limb thickness from the images of one frame: per thickness group (torso, legs, arms, head, in turn), the
    factor whose mesh explains the images best at ``pose``.

    The colour models are estimated once, from the split of the body rig as it is (thickness 1); each candidate
    rig (``Rig.with_body`` with that group's factor changed) is then scored by the region energy of its split
    under those fixed models (``RegionModality.image_score``: Σ log p_f/(1 − p_f) over its silhouettes). A mesh
    too thin leaves foreground-coloured pixels outside, one too thick takes in background-coloured ones.

    Args:
        rig: the subject's rig (with its body; lengths kept).  cameras: the working pinhole ``CameraSet``.
        images: (1, C, H, W, 3) uint8 working images.  pose: (P,) the pose at that frame.
        regroup: optional function applied to every candidate rig (e.g. the recording's appearance groups).
    Returns: (thickness factors by group, {group: {factor: score}}).
    """
    from torchtrack.render import Renderer
    from torchtrack.rig.body import THICKNESS_GROUPS
    from torchtrack.tracking.modalities.region import RegionModality

    regroup = regroup or (lambda r: r)
    body = rig.body if rig.body is not None else Body()
    W, H = cameras.image_size
    renderer = Renderer(W, H)
    p = pose.float()[None]
    base = RegionModality(regroup(rig.with_body(Body(body.lengths, {}))), cameras, region_cfg, colour_cfg,
                          renderer=renderer)
    base.set_images(images)
    base.update_colours(p, reset=True)
    thickness = {g: 1.0 for g in THICKNESS_GROUPS}
    scores: dict = {}
    for group in THICKNESS_GROUPS:
        scores[group] = {}
        for f in factors:
            cand = regroup(rig.with_body(Body(body.lengths, {**thickness, group: f})))
            mod = RegionModality(cand, cameras, region_cfg, colour_cfg, renderer=renderer)
            mod.set_images(images)
            mod.colour = base.colour
            scores[group][f] = float(mod.image_score(p)[0])
        thickness[group] = max(scores[group], key=scores[group].get)
        if log is not None:
            log(f"  thickness {group}: {thickness[group]:g} (region energy " +
                ", ".join(f"{k:g}: {v:.0f}" for k, v in scores[group].items()) + ")")
    return thickness, scores
