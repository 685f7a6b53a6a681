"""Reading and writing ``cameras.json``: ``{"fps": f, "cameras": [{"name","K","R","t","width","height"}, ...]}``.

Every problem raises one ``InputError(path, "cameras[i].<field>", ...)`` naming the file and the field.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

from torchtrack.camera.camera import Camera, check_calibration
from torchtrack.core import InputError, atomic_write_json, read_json_object

CAMERA_FIELDS = ("name", "K", "R", "t", "width", "height")


def load_cameras(path: str | os.PathLike) -> tuple[list[Camera], float]:
    """Read and validate a ``cameras.json``. Returns ``(cameras, fps)``."""
    path = Path(path)
    src = str(path)
    doc = read_json_object(path, "'fps' and 'cameras'")
    fps = doc.get("fps")
    if fps is None:
        raise InputError(src, "fps", "missing field")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise InputError(src, "fps", f"expected a positive number, got {fps!r}")
    records = doc.get("cameras")
    if records is None:
        raise InputError(src, "cameras", "missing field")
    if not isinstance(records, list) or not records:
        raise InputError(src, "cameras", "expected a non-empty list of camera records")
    cameras, seen = [], {}
    for i, rec in enumerate(records):
        where = f"cameras[{i}]"
        if not isinstance(rec, dict):
            raise InputError(src, where, "expected an object")
        for key in CAMERA_FIELDS:
            if key not in rec:
                raise InputError(src, f"{where}.{key}", "missing field")
        name = rec["name"]
        if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
            raise InputError(src, f"{where}.name", f"expected a non-empty string usable as a folder name, "
                                                   f"got {name!r}")
        if name in seen:
            raise InputError(src, f"{where}.name", f"duplicate camera name {name!r} (also cameras[{seen[name]}])")
        seen[name] = i
        K, R, t = check_calibration(rec["K"], rec["R"], rec["t"], rec["width"], rec["height"], src, where)
        cameras.append(Camera(name, K, R, t, rec["width"], rec["height"]))
    return cameras, float(fps)


def save_cameras(path: str | os.PathLike, cameras: Sequence[Camera], fps: float) -> Path:
    """Write ``cameras.json`` atomically (full float64 precision)."""
    cameras = list(cameras)
    if not cameras or not all(isinstance(c, Camera) for c in cameras):
        raise InputError(str(path), "cameras", "expected a non-empty sequence of Camera")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise InputError(str(path), "fps", f"expected a positive number, got {fps!r}")
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise InputError(str(path), "cameras", f"duplicate camera names in {names}")
    return atomic_write_json(path, {"fps": float(fps), "cameras": [c.to_dict() for c in cameras]})
