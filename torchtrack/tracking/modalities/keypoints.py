"""Keypoint reprojection: rig sites projected into the views against detected 2D keypoints.

Residual of site n in view c (a 2-vector, one robust unit):

    r_cn = √conf_cn · (π_c(X_n(χ)) − u_cn) / σ,      π_c(X) = K_c [R_c X + t_c] (pinhole, dehomogenised)

with u the keypoint in the *undistorted* pixels of camera c (the detector's distorted pixels mapped through the
exact inverse of the lens model once, ``torchtrack.camera.distortion``), so the residual is the reprojection
error through the distortion up to its local scale (< 1 % for the mild lenses of the demo). Jacobian:
∂π/∂X = (1/z) [[f_x, 0, −f_x x/z], [0, f_y, −f_y y/z]] R_c (x, y, z = camera coordinates), times the rig's
point Jacobian.
"""

from __future__ import annotations


import torch

from torchtrack.tracking.modality import Modality, Residuals


def project_with_jacobian(cameras, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection of world points X (B, N, 3) into every camera of a ``CameraSet``.

    Returns uv (B, N, C, 2) and ∂uv/∂X (B, N, C, 2, 3)."""
    R = cameras._R64.to(X.dtype)
    t = cameras._t64.to(X.dtype)
    K = cameras._K64.to(X.dtype)
    Xc = torch.einsum("cij,bnj->bnci", R, X) + t                      # (B, N, C, 3)
    z = Xc[..., 2:3]
    xn = Xc[..., :2] / z
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    f = torch.stack([fx, fy], -1)                                     # (C, 2)
    uv = xn * f + K[:, :2, 2] + torch.stack([K[:, 0, 1] * xn[..., 1], torch.zeros_like(xn[..., 1])], -1)
    # d(uv)/d(Xc): (B, N, C, 2, 3)
    dz = 1.0 / z[..., 0]
    D = Xc.new_zeros(*Xc.shape[:-1], 2, 3)
    D[..., 0, 0] = fx * dz
    D[..., 0, 1] = K[:, 0, 1] * dz
    D[..., 0, 2] = -(fx * xn[..., 0] + K[:, 0, 1] * xn[..., 1]) * dz
    D[..., 1, 1] = fy * dz
    D[..., 1, 2] = -fy * xn[..., 1] * dz
    return uv, D @ R                                                  # (B, N, C, 2, 3)


class KeypointModality(Modality):
    """Reprojection of rig sites onto 2D keypoints in every view, for B problems at one frame.

    Args:
        rig: ``torchtrack.rig.Rig`` (the subject's body).
        cameras: ``CameraSet`` of the pinhole cameras the keypoints are expressed in.
        link_idx: (N,) long, the sites' links; local: (N, 3) their offsets in the link frames.
        uv: (B|1, C, N, 2) keypoints in undistorted pixels of ``cameras``; NaN = missing.
        conf: (B|1, C, N) confidences (0 = missing).
        sigma_px: pixels that one unit of residual stands for.
        min_conf: keypoints below this confidence are ignored.
        (name, weight, loss, loss_scale): see ``Modality``; a robust loss is advisable (detectors swap limbs).

    Rows: 2 per (view, site), view-major; group 2.
    """

    def __init__(self, rig, cameras, link_idx: torch.Tensor, local: torch.Tensor, uv: torch.Tensor,
                 conf: torch.Tensor, *, sigma_px: float = 5.0, min_conf: float = 0.3, name: str = "keypoints",
                 weight: float | torch.Tensor = 1.0, loss: str = "cauchy", loss_scale: float = 2.0):
        super().__init__(name, weight, loss, loss_scale)
        if not sigma_px > 0:
            raise ValueError(f"{name}: sigma_px must be > 0, got {sigma_px}")
        self.rig, self.cameras = rig, cameras
        self.link_idx, self.local = link_idx, local.double()
        ok = torch.isfinite(uv).all(-1) & (conf >= min_conf)
        self.uv = torch.where(ok[..., None], uv, torch.zeros_like(uv)).double()
        self.sqrt_w = torch.where(ok, conf.clamp(0, 1), torch.zeros_like(conf)).double().sqrt()
        self.sigma = float(sigma_px)

    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        B, P = pose.shape
        if with_jacobian:
            X, JX = self.rig.jacobian(pose, self.link_idx, self.local.to(pose.dtype))   # (B,N,3), (B,N,3,P)
        else:
            X, JX = self.rig.bound_points(pose, self.link_idx, self.local.to(pose.dtype)), None
        uv, D = project_with_jacobian(self.cameras, X)                                  # (B,N,C,2), (B,N,C,2,3)
        obs = self.uv.to(pose.dtype).permute(0, 2, 1, 3)                                # (B|1, N, C, 2)
        sw = self.sqrt_w.to(pose.dtype).permute(0, 2, 1)[..., None]                     # (B|1, N, C, 1)
        r = ((uv - obs) * sw / self.sigma).permute(0, 2, 1, 3).reshape(B, -1)          # view-major
        J = None
        if JX is not None:
            J = torch.einsum("bncij,bnjp->bncip", D, JX) * (sw / self.sigma)[..., None]
            J = J.permute(0, 2, 1, 3, 4).reshape(B, -1, P)
        return Residuals(r=r, J=J, name=self.name, group=2)

    def reprojection_px(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, C, N) pixel distance of each projected site to its keypoint (NaN where missing)."""
        X = self.rig.bound_points(pose.double(), self.link_idx, self.local)
        uv, _ = project_with_jacobian(self.cameras, X)
        d = (uv.permute(0, 2, 1, 3) - self.uv).norm(dim=-1)
        return torch.where(self.sqrt_w > 0, d, torch.full_like(d, float("nan")))


def keypoint_modality_from(rig, cameras, sites, uv, conf, site_table: dict, **kw) -> KeypointModality:
    """A ``KeypointModality`` for named ``sites`` (a ``site_table`` of site → (link, offset in the bundled
    rig's link frame), scaled to ``rig``'s body)."""
    link_idx, local = site_binding(rig, sites, site_table)
    return KeypointModality(rig, cameras, link_idx, local, uv, conf, **kw)


def site_binding(rig, sites, site_table: dict, nominal: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """(link_idx (N,), local (N, 3) float64) of named sites on ``rig``: the table's offsets scaled by the rig's
    body (``torchtrack.rig.body``), or as in the table with ``nominal``."""
    from torchtrack.rig.body import site_factors

    links = [site_table[s][0] for s in sites]
    link_idx = rig.link_index(links)
    local = torch.tensor([site_table[s][1] for s in sites], dtype=torch.float64)
    if not nominal and rig.body is not None:
        local = local * site_factors(rig.body, links)
    return link_idx, local
