"""Plücker lines of viewing rays and the point–line incidence residual (Baak et al. 2009, Eq. 3).

A 3D line through point C with unit direction n is the pair (n, m), m = C × n (the moment). A point X lies on
it iff X × n − m = 0, and ‖X × n − m‖ = ‖(X − C) × n‖ is the distance from X to the line.
"""

from __future__ import annotations

import torch

from torchtrack.camera.camera import Camera
from torchtrack.core import InputError


def plucker_lines(cam: Camera, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plücker coordinates of the viewing rays through pixels.

    Args: cam, uv (..., 2) pixel coordinates.
    Returns: n (..., 3) unit direction in world coordinates, m (..., 3) = C × n with C the camera centre.
    """
    if not isinstance(cam, Camera):
        raise InputError(None, "cam", f"expected a Camera, got {type(cam).__name__}")
    origin, n = cam.pixel_rays(uv)
    m = torch.linalg.cross(origin.expand_as(n), n, dim=-1)
    return n, m


def incidence_residual(X: torch.Tensor, n: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """X × n − m for points X (..., 3) and lines (n, m) (..., 3), broadcast → (..., 3).

    Zero iff X is on the line; its norm is the point-to-line distance when n is a unit vector (paper Eq. 3).
    """
    for field, v in (("X", X), ("n", n), ("m", m)):
        if not isinstance(v, torch.Tensor) or v.ndim == 0 or v.shape[-1] != 3:
            raise InputError(None, field, f"expected a tensor of shape (..., 3), got "
                                          f"{tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__}")
    X, n, m = torch.broadcast_tensors(X, n, m)
    return torch.linalg.cross(X, n, dim=-1) - m
