"""Writing data-set files atomically: frame PNGs and the initial pose."""

from __future__ import annotations

import io
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image

from torchtrack.core import InputError, atomic_write_bytes, atomic_write_json


def write_frame_png(path: str | os.PathLike, rgb, compress_level: int = 3) -> Path:
    """Write an (H, W, 3) uint8 image (tensor or array) as an 8-bit RGB PNG, atomically.

    ``compress_level`` 0–9 trades speed for size (zlib level; 3 is ~3× faster than PIL's default 6 on
    textured 656×490 frames for a few percent more bytes).
    """
    arr = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(str(path), "rgb", f"expected an (H, W, 3) uint8 image, got {arr.dtype} {arr.shape}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr), mode="RGB").save(buf, format="PNG", compress_level=compress_level)
    return atomic_write_bytes(path, buf.getvalue())


def save_init_pose(path: str | os.PathLike, pose, param_names: Sequence[str]) -> Path:
    """Write ``init_pose.json`` = ``{"param_names": [...], "pose": [...]}`` (pose (P,) finite), atomically."""
    pose = torch.as_tensor(pose, dtype=torch.float64).reshape(-1)
    names = list(param_names)
    if len(names) != pose.numel():
        raise InputError(str(path), "pose", f"{pose.numel()} values for {len(names)} parameter names")
    if not all(math.isfinite(x) for x in pose.tolist()):
        raise InputError(str(path), "pose", "contains NaN or infinite values")
    return atomic_write_json(path, {"param_names": names, "pose": pose.tolist()})
