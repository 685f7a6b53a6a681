"""OpenCV's radial-tangential ("plumb bob") lens distortion, as plain batched torch functions.

Conventions (as in ``camera.py``): OpenCV's, x_cam = R·x_world + t with R world → camera; the camera looks along
+z_cam; pixel (u, v) = (column, row) and integer pixel coordinates are pixel *centres*, (0, 0) the centre of the
top-left pixel (what ``cv2.projectPoints``, ``cv2.undistortPoints`` and ``cv2.remap`` use).

Coefficients ``dist = [k1, k2, p1, p2]``, ``[k1, k2, p1, p2, k3]`` or the rational model
``[k1, k2, p1, p2, k3, k4, k5, k6]`` (OpenCV's order; missing ones are 0). On normalised coordinates
(x, y) = (X_cam/Z_cam, Y_cam/Z_cam) and r² = x² + y², OpenCV's model (docs of ``cv::projectPoints``, "Camera
Calibration and 3D Reconstruction") is

    x_d = x·(1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶) + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y·(1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶) + p1 (r² + 2 y²) + 2 p2 x y
    u = fx·x_d + s·y_d + cx,   v = fy·y_d + cy

(OpenCV ignores the skew s; it is 0 in every real calibration, and honoured here). The thin-prism and tilted
models (12 or 14 coefficients) and fisheye lenses are not supported.

Everything works in the dtype of the points (use float64 for calibration-grade accuracy); calibrations are
cast to it. The inverse ``undistort_normalized`` runs OpenCV's fixed-point iteration followed by Newton steps,
so it is exact to ~1e-12 (not just OpenCV's 5 default iterations).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from torchtrack.core import InputError

SUPPORTED_COEFFS = (4, 5, 8)


# ---------------------------------------------------------------------------------------------- validation
def check_distortion(dist, source: str | None = None, field: str = "dist") -> torch.Tensor:
    """Validate distortion coefficients (a list, a (D,) tensor or OpenCV's 1×D / D×1 matrix); returns them as a
    float64 (D,) tensor. Raises ``InputError(source, field, ...)`` unless D ∈ {4, 5, 8} finite numbers."""
    try:
        d = torch.as_tensor(dist, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise InputError(source, field, "expected a list of 4, 5 or 8 numbers [k1, k2, p1, p2(, k3(, k4, k5, "
                                        "k6))]") from None
    d = d.reshape(-1) if d.ndim == 2 and 1 in tuple(d.shape) else d     # OpenCV's 1×N or N×1 matrices
    if d.ndim != 1 or d.shape[0] not in SUPPORTED_COEFFS:
        n = d.shape[0] if d.ndim == 1 else f"shape {tuple(d.shape)}"
        extra = (" (the thin-prism / tilted models are not supported)" if d.ndim == 1 and d.shape[0] in (12, 14)
                 else "")
        raise InputError(source, field, f"expected 4, 5 or 8 distortion coefficients [k1, k2, p1, p2(, k3(, k4, "
                                        f"k5, k6))], got {n}{extra}")
    if not torch.isfinite(d).all():
        raise InputError(source, field, "contains NaN or infinite values")
    return d


def _coeffs(dist, dtype, device):
    """The 8 coefficients [k1, k2, p1, p2, k3, k4, k5, k6] (zero-padded) as scalars of ``dtype``."""
    d = check_distortion(dist)
    return F.pad(d, (0, 8 - d.shape[0])).to(dtype=dtype, device=device).unbind()


def _check_xy(x, field: str, dim: int = 2):
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise InputError(None, field, f"expected a floating-point torch tensor (..., {dim})")
    if x.ndim == 0 or x.shape[-1] != dim:
        raise InputError(None, field, f"expected shape (..., {dim}), got {tuple(x.shape)}")


def _check_K(K, field: str = "K") -> torch.Tensor:
    K = torch.as_tensor(K, dtype=torch.float64)
    if tuple(K.shape) != (3, 3):
        raise InputError(None, field, f"expected a 3×3 matrix, got shape {tuple(K.shape)}")
    if not torch.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(None, field, "expected finite values and positive focal lengths")
    return K


# ---------------------------------------------------------------------------------------------- the model
def _distort(x, y, k1, k2, p1, p2, k3, k4, k5, k6, jacobian: bool = False):
    r2 = x * x + y * y
    a = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    b = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    rad = a / b
    xy2 = 2 * x * y
    xd = x * rad + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + p2 * xy2
    if not jacobian:
        return xd, yd
    da = k1 + r2 * (2 * k2 + 3 * k3 * r2)            # d a / d r²
    db = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    drad = (da * b - a * db) / (b * b)               # d rad / d r²
    j_xx = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    j_yy = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    j_xy = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y   # = d xd/dy = d yd/dx
    return xd, yd, j_xx, j_xy, j_yy


def distort_normalized(xy: torch.Tensor, dist) -> torch.Tensor:
    """Apply the lens model to normalised camera coordinates.

    Args: xy (..., 2) ideal normalised coordinates (X/Z, Y/Z); dist (D,) with D in {4, 5, 8}.
    Returns: (..., 2) distorted normalised coordinates (x_d, y_d).
    """
    _check_xy(xy, "xy")
    c = _coeffs(dist, xy.dtype, xy.device)
    xd, yd = _distort(xy[..., 0], xy[..., 1], *c)
    return torch.stack([xd, yd], dim=-1)


def undistort_normalized(xy_d: torch.Tensor, dist, iters: int = 20, newton_iters: int = 5) -> torch.Tensor:
    """Invert the lens model on normalised coordinates (the core of ``cv2.undistortPoints``).

    ``iters`` steps of OpenCV's fixed-point iteration x ← (x_d − Δ_tangential(x)) / radial(x), then
    ``newton_iters`` Newton steps on distort(x) = x_d (2×2 analytic Jacobian; a step is only taken where it
    lowers the residual, so a point far outside the calibrated field cannot blow up). For the mild distortions of
    real lenses this is exact to float precision everywhere in the image.

    Args: xy_d (..., 2) distorted normalised coordinates; dist (D,).
    Returns: (..., 2) ideal normalised coordinates.
    """
    _check_xy(xy_d, "xy_d")
    k1, k2, p1, p2, k3, k4, k5, k6 = c = _coeffs(dist, xy_d.dtype, xy_d.device)
    x0, y0 = xy_d[..., 0], xy_d[..., 1]
    x, y = x0, y0
    for _ in range(iters):
        r2 = x * x + y * y
        icdist = (1 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
    for _ in range(newton_iters):
        xd, yd, jxx, jxy, jyy = _distort(x, y, *c, jacobian=True)
        ex, ey = xd - x0, yd - y0
        det = jxx * jyy - jxy * jxy
        ok = det.abs() > 1e-12
        det = torch.where(ok, det, torch.ones_like(det))
        xn = x - (jyy * ex - jxy * ey) / det
        yn = y - (jxx * ey - jxy * ex) / det
        xnd, ynd = _distort(xn, yn, *c)
        better = ok & ((xnd - x0) ** 2 + (ynd - y0) ** 2 < ex * ex + ey * ey)
        x, y = torch.where(better, xn, x), torch.where(better, yn, y)
    return torch.stack([x, y], dim=-1)


# ---------------------------------------------------------------------------------------------- pixels
def _apply_K(xy, K):
    """(..., 2) normalised → pixels with K (3, 3) (skew honoured)."""
    return xy @ K[:2, :2].T + K[:2, 2]


def _invert_K(uv, K):
    """(..., 2) pixels → normalised with K (3, 3)."""
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return torch.stack([x, y], dim=-1)


def project_distorted(X: torch.Tensor, K, dist, R=None, t=None) -> torch.Tensor:
    """Project 3D points through the lens (``cv2.projectPoints`` with rvec = Rodrigues(R), tvec = t).

    Args:
        X: (..., 3) world points (or camera-frame points when R and t are None).
        K: (3, 3) intrinsics; dist: (D,) coefficients; R: (3, 3) world → camera rotation; t: (3,) translation.
    Returns: (..., 2) distorted pixel coordinates. Points with z_cam ≤ 0 (behind the camera) get meaningless
    values: mask them with the depth (``(X @ R.T + t)[..., 2] > 0``).
    """
    _check_xy(X, "X", 3)
    K = _check_K(K).to(X)
    if (R is None) != (t is None):
        raise InputError(None, "R/t", "give both R and t (world points) or neither (camera-frame points)")
    if R is not None:
        R = torch.as_tensor(R, dtype=torch.float64).to(X)
        t = torch.as_tensor(t, dtype=torch.float64).to(X)
        if tuple(R.shape) != (3, 3) or tuple(t.shape) != (3,):
            raise InputError(None, "R/t", f"expected R (3, 3) and t (3,), got {tuple(R.shape)} and "
                                          f"{tuple(t.shape)}")
        X = X @ R.T + t
    xy = X[..., :2] / X[..., 2:3]
    return _apply_K(distort_normalized(xy, dist), K)


def undistort_pixels(uv_d: torch.Tensor, K, dist, K_new=None, iters: int = 20,
                     newton_iters: int = 5) -> torch.Tensor:
    """Distorted pixels → pixels of the ideal (distortion-free) pinhole camera ``K_new`` (default ``K``), with the
    same rotation (``cv2.undistortPoints(uv_d, K, dist, P=K_new)``, but converged).

    Args: uv_d (..., 2) pixels of the real image; K (3, 3); dist (D,); K_new (3, 3) or None.
    Returns: (..., 2).
    """
    _check_xy(uv_d, "uv_d")
    K = _check_K(K).to(uv_d)
    K_new = K if K_new is None else _check_K(K_new, "K_new").to(uv_d)
    xy = undistort_normalized(_invert_K(uv_d, K), dist, iters, newton_iters)
    return _apply_K(xy, K_new)


def undistort_map(K, dist, K_new, width_new: int, height_new: int) -> torch.Tensor:
    """Sampling map that undistorts an image (``cv2.initUndistortRectifyMap`` with R = I, as one array).

    For every pixel centre (u, v) of the ideal pinhole camera ``K_new`` with the image size
    (``width_new``, ``height_new``), where to sample the distorted source image of the camera (K, dist): the pixel
    is un-projected through K_new, distorted and projected with K. Computed in float64.

    Returns: (H_new, W_new, 2) float32, [..., 0] = source column u, [..., 1] = source row v.
    """
    K = _check_K(K)
    K_new = _check_K(K_new, "K_new")
    for field, v in (("width_new", width_new), ("height_new", height_new)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise InputError(None, field, f"expected a positive integer, got {v!r}")
    v, u = torch.meshgrid(torch.arange(height_new, dtype=torch.float64),
                          torch.arange(width_new, dtype=torch.float64), indexing="ij")
    xy = _invert_K(torch.stack([u, v], dim=-1), K_new)
    return _apply_K(distort_normalized(xy, dist), K).float()


def remap_bilinear(image: torch.Tensor, map_uv: torch.Tensor) -> torch.Tensor:
    """Sample ``image`` at ``map_uv`` with bilinear interpolation and border replication
    (``cv2.remap(image, map_x, map_y, INTER_LINEAR, borderMode=BORDER_REPLICATE)``).

    Args:
        image: (H, W, C) or (H, W) tensor, uint8 or floating point.
        map_uv: (H_new, W_new, 2) source pixel coordinates (u = column, v = row; integers are pixel centres),
            e.g. from ``undistort_map``.
    Returns: (H_new, W_new, C) (or (H_new, W_new)) in the dtype of ``image``; uint8 is rounded to nearest.
    """
    if not isinstance(image, torch.Tensor) or image.ndim not in (2, 3):
        raise InputError(None, "image", "expected a (H, W, C) or (H, W) torch tensor")
    if image.dtype != torch.uint8 and not image.is_floating_point():
        raise InputError(None, "image", f"expected uint8 or floating point, got {image.dtype}")
    if not isinstance(map_uv, torch.Tensor) or map_uv.ndim != 3 or map_uv.shape[-1] != 2 \
            or not map_uv.is_floating_point():
        raise InputError(None, "map_uv", f"expected a floating-point (H_new, W_new, 2) tensor, got "
                                         f"{tuple(map_uv.shape) if isinstance(map_uv, torch.Tensor) else map_uv!r}")
    gray = image.ndim == 2
    img = image[..., None] if gray else image
    H, W = img.shape[:2]
    work = torch.float32 if image.dtype in (torch.uint8, torch.float16, torch.bfloat16) else image.dtype
    src = img.to(device=map_uv.device, dtype=work).permute(2, 0, 1)[None]           # (1, C, H, W)
    m = map_uv.to(work)
    # align_corners=True: −1 / +1 are the centres of the first / last pixel, i.e. pixel centres at integers.
    gx = m[..., 0] * (2.0 / max(W - 1, 1)) - 1.0
    gy = m[..., 1] * (2.0 / max(H - 1, 1)) - 1.0
    out = F.grid_sample(src, torch.stack([gx, gy], dim=-1)[None], mode="bilinear", padding_mode="border",
                        align_corners=True)[0].permute(1, 2, 0)
    if image.dtype == torch.uint8:
        out = out.round().clamp(0, 255).to(torch.uint8)
    else:
        out = out.to(image.dtype)
    return out[..., 0] if gray else out
