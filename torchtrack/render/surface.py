"""The 3D surface point behind a pixel: intersect the pixel's viewing ray with the triangle the renderer saw."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from torchtrack.camera import Camera, CameraSet
from torchtrack.core import InputError, small_sum


class SurfacePoints(NamedTuple):
    """X (N, 3) world points, bary (N, 3) barycentric weights of the triangle's vertices (X = Σ bary_k v_k),
    depth (N,) z_cam, valid (N,) bool (a triangle was hit and the ray is not parallel to it)."""
    X: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    valid: torch.Tensor


def intersect_rays_triangles(origin: torch.Tensor, direction: torch.Tensor, v0: torch.Tensor, v1: torch.Tensor,
                             v2: torch.Tensor, eps: float = 1e-12) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Möller–Trumbore intersection of rays with the planes of triangles, all (..., 3), broadcast.

    Returns: s (...) ray parameter (X = origin + s·direction), bary (..., 3) barycentric coordinates of X in
    (v0, v1, v2) (outside [0, 1] when the ray misses the triangle itself), ok (...) False where the ray is
    parallel to the triangle's plane (s and bary are then 0).
    """
    e1, e2 = v1 - v0, v2 - v0
    p = torch.linalg.cross(direction, e2, dim=-1)
    det = small_sum(e1 * p)
    ok = det.abs() > eps
    inv = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
    tvec = origin - v0
    b1 = small_sum(tvec * p) * inv
    q = torch.linalg.cross(tvec, e1, dim=-1)
    b2 = small_sum(direction * q) * inv
    s = small_sum(e2 * q) * inv
    return s, torch.stack([1.0 - b1 - b2, b1, b2], dim=-1), ok


def surface_points(cameras: CameraSet | Sequence[Camera] | Camera, cam_idx: torch.Tensor, uv: torch.Tensor,
                   tri_id: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor) -> SurfacePoints:
    """Surface points behind N pixels, batched over cameras.

    Args:
        cameras: the C cameras the mesh was rendered into.
        cam_idx: (N,) long camera index of each pixel.  uv: (N, 2) pixel coordinates (u = column, v = row).
        tri_id: (N,) triangle ids from ``Renderer.render(...)["tri_id"]`` at those pixels (−1 = background).
        vertices: (V, 3) the rendered world vertices.  faces: (F, 3).
    Returns: ``SurfacePoints(X (N,3), bary (N,3), depth (N,), valid (N,))``; rows with tri_id = −1 are invalid
    (X = camera centre, bary = 0). Pixel-centre rays hit their triangle inside it up to rasterisation ties at
    edges, where bary may leave [0, 1] by a rounding error.
    """
    cams = CameraSet.of(cameras)
    if not isinstance(uv, torch.Tensor) or not uv.is_floating_point() or uv.ndim != 2 or uv.shape[1] != 2:
        raise InputError(None, "uv", f"expected a float tensor (N, 2), got {tuple(getattr(uv, 'shape', ()))}")
    N = uv.shape[0]
    for field, x in (("cam_idx", cam_idx), ("tri_id", tri_id)):
        if not isinstance(x, torch.Tensor) or x.is_floating_point() or tuple(x.shape) != (N,):
            raise InputError(None, field, f"expected an integer tensor of shape ({N},)")
    if N and (cam_idx.min() < 0 or cam_idx.max() >= len(cams)):
        raise InputError(None, "cam_idx", f"camera indices must lie in [0, {len(cams)})")
    if N and (tri_id.min() < -1 or tri_id.max() >= faces.shape[0]):
        raise InputError(None, "tri_id", f"triangle ids must lie in [-1, {faces.shape[0]})")
    dtype = vertices.dtype
    cam_idx = cam_idx.long()
    uv = uv.to(dtype)
    Kinv = cams._Kinv64.to(dtype)[cam_idx]                           # (N, 3, 3)
    R = cams._R64.to(dtype)[cam_idx]
    t = cams._t64.to(dtype)[cam_idx]
    origin = -(R.transpose(1, 2) @ t[..., None])[..., 0]             # camera centres (N, 3)
    d_cam = (Kinv @ torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1)[..., None])[..., 0]   # z_cam = 1
    direction = (R.transpose(1, 2) @ d_cam[..., None])[..., 0]       # unnormalised: s is then z_cam
    hit = tri_id >= 0
    tri = faces.long()[tri_id.clamp_min(0)]                          # (N, 3)
    v = vertices[tri]                                                # (N, 3, 3)
    s, bary, ok = intersect_rays_triangles(origin, direction, v[:, 0], v[:, 1], v[:, 2])
    valid = hit & ok
    s = torch.where(valid, s, torch.zeros_like(s))
    bary = torch.where(valid[:, None], bary, torch.zeros_like(bary))
    X = origin + s[:, None] * direction
    return SurfacePoints(X, bary, s, valid)
