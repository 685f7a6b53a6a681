"""Calibrated pinhole cameras in the OpenCV convention.

x_cam = R·x_world + t; the camera looks along +z_cam; image u grows to the right (column), v downwards (row);
integer pixel coordinates (u, v) are pixel *centres*, (0, 0) the centre of the top-left pixel. No distortion.

Calibrations are held in float64 (they are small) and used in the dtype of the points they are applied to;
the public tensors ``K``, ``R``, ``t``, ``center`` are float32 as everywhere in torchtrack.
"""

from __future__ import annotations

import math
from typing import Iterator, Sequence

import torch

from torchtrack.core import InputError

ROTATION_TOL = 1e-5


def check_calibration(K, R, t, width, height, source: str | None = None, prefix: str = "camera"):
    """Validate one calibration; raise ``InputError(source, "<prefix>.<field>", ...)`` on the first problem.

    K must be a 3×3 intrinsic matrix (positive focal lengths, K[1,0] = 0, bottom row [0, 0, 1]), R a rotation
    (orthonormal and det +1 within ``ROTATION_TOL``), t of length 3, all finite; width/height positive ints.
    Returns float64 tensors ``(K (3,3), R (3,3), t (3,))``.
    """
    def as_tensor(x, field, shape):
        try:
            x = torch.as_tensor(x, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            raise InputError(source, f"{prefix}.{field}", f"expected a {shape} array of numbers") from None
        want = (3, 3) if shape == "3×3" else (3,)
        if tuple(x.shape) != want:
            raise InputError(source, f"{prefix}.{field}", f"expected a {shape} array, got shape {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise InputError(source, f"{prefix}.{field}", "contains NaN or infinite values")
        return x

    K = as_tensor(K, "K", "3×3")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(source, f"{prefix}.K", f"focal lengths must be positive, got fx={K[0, 0].item():g}, "
                                               f"fy={K[1, 1].item():g}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise InputError(source, f"{prefix}.K", "not an intrinsic matrix: expected K[1,0] = 0 and bottom row "
                                               f"[0, 0, 1], got rows {K.tolist()}")
    R = as_tensor(R, "R", "3×3")
    ortho = (R @ R.T - torch.eye(3, dtype=torch.float64)).abs().max().item()
    det = torch.linalg.det(R).item()
    if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise InputError(source, f"{prefix}.R", f"not a rotation matrix (max |R·Rᵀ − I| = {ortho:.2e}, "
                                               f"det = {det:.6f}; tolerance {ROTATION_TOL:g})")
    t = as_tensor(t, "t", "length-3")
    for field, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise InputError(source, f"{prefix}.{field}", f"expected a positive integer, got {v!r}")
    return K, R, t


class Camera:
    """One calibrated pinhole camera.

    Args:
        name: unique name (the image folder of a data set).
        K: (3, 3) intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels.
        R: (3, 3) world → camera rotation.  t: (3,) translation (x_cam = R·x_world + t), metres.
        width, height: image size in pixels.
    """

    def __init__(self, name: str, K, R, t, width: int, height: int):
        if not isinstance(name, str) or not name:
            raise InputError(None, "camera.name", f"expected a non-empty string, got {name!r}")
        K64, R64, t64 = check_calibration(K, R, t, width, height, prefix=f"camera {name!r}")
        self.name, self.width, self.height = name, width, height
        self._K64, self._R64, self._t64 = K64, R64, t64
        self._Kinv64 = torch.linalg.inv(K64)
        self._C64 = -R64.T @ t64
        self.K, self.R, self.t = K64.float(), R64.float(), t64.float()

    # ------------------------------------------------------------------ geometry
    @property
    def center(self) -> torch.Tensor:
        """(3,) camera centre in world coordinates, C = −Rᵀ t."""
        return self._C64.float()

    def _cal(self, dtype):
        return self._K64.to(dtype), self._R64.to(dtype), self._t64.to(dtype)

    def to_camera(self, X: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) → camera coordinates (..., 3)."""
        _check_points(X, "X")
        _, R, t = self._cal(X.dtype)
        return X @ R.T + t

    def project(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points.

        Args: X (..., 3) world points.
        Returns: uv (..., 2) pixel coordinates, depth (...) z_cam in metres. Points with z_cam ≤ 0 (behind the
        camera) get meaningless uv: mask them with ``depth > 0``.
        """
        _check_points(X, "X")
        K, R, t = self._cal(X.dtype)
        Xc = X @ R.T + t
        depth = Xc[..., 2]
        x = Xc[..., :2] / depth.unsqueeze(-1)
        uv = x @ K[:2, :2].T + K[:2, 2]
        return uv, depth

    def unproject(self, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Inverse of ``project``: pixel coordinates uv (..., 2) and z_cam depth (...) → world points (..., 3)."""
        _check_points(uv, "uv", 2)
        if tuple(depth.shape) != tuple(uv.shape[:-1]):
            raise InputError(None, "depth", f"expected shape {tuple(uv.shape[:-1])}, got {tuple(depth.shape)}")
        _, R, t = self._cal(uv.dtype)
        Xc = self._rays_cam(uv) * depth.unsqueeze(-1)
        return (Xc - t) @ R

    def _rays_cam(self, uv: torch.Tensor) -> torch.Tensor:
        """(..., 2) pixels → (..., 3) camera-frame ray directions with z = 1."""
        Kinv = self._Kinv64.to(uv.dtype)
        h = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
        return h @ Kinv.T

    def pixel_rays(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Viewing rays through pixel coordinates.

        Args: uv (..., 2) pixel coordinates (integers are pixel centres).
        Returns: origin (3,) the camera centre, direction (..., 3) unit vectors in world coordinates.
        """
        _check_points(uv, "uv", 2)
        _, R, _ = self._cal(uv.dtype)
        d = self._rays_cam(uv) @ R          # Rᵀ·d_cam, row-vector form
        return self._C64.to(uv.dtype), d / d.norm(dim=-1, keepdim=True)

    def pixel_grid(self, dtype=torch.float32) -> torch.Tensor:
        """(H, W, 2) pixel-centre coordinates (u = column, v = row)."""
        v, u = torch.meshgrid(torch.arange(self.height, dtype=dtype), torch.arange(self.width, dtype=dtype),
                              indexing="ij")
        return torch.stack([u, v], dim=-1)

    # ------------------------------------------------------------------ misc
    def to_dict(self) -> dict:
        """The ``cameras.json`` record of this camera."""
        return {"name": self.name, "K": self._K64.tolist(), "R": self._R64.tolist(), "t": self._t64.tolist(),
                "width": self.width, "height": self.height}

    def __repr__(self) -> str:
        fx, fy = self._K64[0, 0].item(), self._K64[1, 1].item()
        c = ", ".join(f"{v:.3f}" for v in self.center.tolist())
        return f"Camera({self.name!r}, {self.width}×{self.height}, f=({fx:.1f}, {fy:.1f}), center=({c}))"


class CameraSet:
    """Several cameras with stacked calibrations for batched projection.

    Attributes: ``K (C,3,3)``, ``R (C,3,3)``, ``t (C,3)``, ``centers (C,3)`` float32; ``names``, ``widths``,
    ``heights`` lists. Indexable and iterable like a list of ``Camera``.
    """

    def __init__(self, cameras: Sequence[Camera]):
        cameras = list(cameras)
        if not cameras or not all(isinstance(c, Camera) for c in cameras):
            raise InputError(None, "cameras", "expected a non-empty sequence of Camera")
        names = [c.name for c in cameras]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InputError(None, "cameras", f"duplicate camera names {dup}")
        self.cameras = cameras
        self.names = names
        self.widths = [c.width for c in cameras]
        self.heights = [c.height for c in cameras]
        self._K64 = torch.stack([c._K64 for c in cameras])
        self._R64 = torch.stack([c._R64 for c in cameras])
        self._t64 = torch.stack([c._t64 for c in cameras])
        self._Kinv64 = torch.stack([c._Kinv64 for c in cameras])
        self.K, self.R, self.t = self._K64.float(), self._R64.float(), self._t64.float()
        self.centers = torch.stack([c.center for c in cameras])

    @staticmethod
    def of(cameras) -> "CameraSet":
        """A CameraSet from a CameraSet, a Camera, or a sequence of Camera."""
        if isinstance(cameras, CameraSet):
            return cameras
        if isinstance(cameras, Camera):
            return CameraSet([cameras])
        return CameraSet(cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i) -> Camera:
        return self.cameras[i]

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) shared by all cameras; InputError if they differ."""
        sizes = set(zip(self.widths, self.heights))
        if len(sizes) != 1:
            raise InputError(None, "cameras", f"cameras have different image sizes {sorted(sizes)}")
        return next(iter(sizes))

    def to_camera(self, X: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) → camera coordinates (..., C, 3)."""
        _check_points(X, "X")
        R, t = self._R64.to(X.dtype), self._t64.to(X.dtype)
        return torch.einsum("cij,...j->...ci", R, X) + t

    def project_points(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points (..., 3) into every camera → uv (..., C, 2), depth (..., C) (z_cam)."""
        Xc = self.to_camera(X)
        K = self._K64.to(X.dtype)
        depth = Xc[..., 2]
        x = Xc[..., :2] / depth.unsqueeze(-1)
        uv = torch.einsum("cij,...cj->...ci", K[:, :2, :2], x) + K[:, :2, 2]
        return uv, depth

    def project(self, X: torch.Tensor) -> torch.Tensor:
        """Project world points (..., 3) into every camera → uv (..., C, 2). E.g. X (B, N, 3) → (B, N, C, 2);
        use ``.movedim(-2, -3)`` for (B, C, N, 2). ``project_points`` also returns the depths."""
        return self.project_points(X)[0]

    def __repr__(self) -> str:
        return f"CameraSet({self.names})"


def look_at(eye, target, up=(0.0, 0.0, 1.0), *, K=None, fov: float | None = None, width: int, height: int,
            name: str = "cam") -> Camera:
    """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

    Give either ``K`` (3, 3) or ``fov``, the horizontal field of view in radians (square pixels, principal
    point at the image centre ((W−1)/2, (H−1)/2)).
    """
    eye = torch.as_tensor(eye, dtype=torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64)
    up = torch.as_tensor(up, dtype=torch.float64)
    for field, v in (("eye", eye), ("target", target), ("up", up)):
        if tuple(v.shape) != (3,):
            raise InputError(None, field, f"expected shape (3,), got {tuple(v.shape)}")
    if (K is None) == (fov is None):
        raise InputError(None, "K/fov", "give exactly one of K or fov")
    if K is None:
        if not 0 < fov < math.pi:
            raise InputError(None, "fov", f"expected a horizontal field of view in (0, π) radians, got {fov}")
        f = (width / 2) / math.tan(fov / 2)
        K = [[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]]
    forward = target - eye
    if forward.norm() < 1e-12:
        raise InputError(None, "target", "eye and target coincide")
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, up)
    if right.norm() < 1e-9:
        raise InputError(None, "up", "up is parallel to the viewing direction")
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    R = torch.stack([right, down, forward])
    return Camera(name, K, R, -R @ eye, width, height)


def _check_points(X, field: str, dim: int = 3):
    if not isinstance(X, torch.Tensor) or not X.is_floating_point():
        raise InputError(None, field, f"expected a floating-point torch tensor (..., {dim})")
    if X.ndim == 0 or X.shape[-1] != dim:
        raise InputError(None, field, f"expected shape (..., {dim}), got {tuple(X.shape)}")
