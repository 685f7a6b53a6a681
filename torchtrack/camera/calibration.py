"""Reading multi-camera calibrations of other tools: Pose2Sim / anipose / FreeMoCap TOML and EasyMocap YAML.

Conventions: OpenCV's. x_cam = R·x_world + t with R the world → camera rotation (given as a Rodrigues vector or a
3×3 matrix), t in metres; K the 3×3 intrinsics in pixels of the *original* (distorted) frames; integer pixel
coordinates are pixel centres; ``dist`` OpenCV's [k1, k2, p1, p2(, k3(, k4, k5, k6))] (see ``distortion.py``).

Every problem with a file is one ``InputError(file, field, message)``: for TOML the field is
``<table>.<key>`` (e.g. ``int_cam01_img.matrix``), for EasyMocap the YAML key itself (e.g. ``K_cam01``,
``Rot_cam01``), which names the camera, in the file it belongs to (intri.yml or extri.yml).

A ``CalibratedCamera`` keeps the full calibration (with distortion); ``pinhole(scale, width, height)`` gives the
ideal pinhole ``Camera`` of the working images (undistorted with ``undistort_map`` and resized by ``scale``),
which is what the rest of torchtrack uses. ``match_cameras`` pairs calibration cameras with video files.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch

from torchtrack.camera.camera import Camera, check_calibration
from torchtrack.camera.distortion import (check_distortion, project_distorted, undistort_map,
                                          undistort_pixels)
from torchtrack.core import InputError

TOML_CAMERA_KEYS = ("name", "size", "matrix", "distortions", "rotation", "translation", "fisheye")
ROTATION_AGREEMENT_TOL = 1e-4   # R_ (Rodrigues) vs Rot_ (matrix) of one EasyMocap camera


@dataclass(frozen=True, eq=False)
class CalibratedCamera:
    """One camera of a calibration file, lens distortion included.

    Attributes:
        name: the camera's name in the file (TOML ``name`` field, EasyMocap ``names`` entry).
        K: (3, 3) float64 intrinsics of the original frames. dist: (D,) float64, D in {4, 5, 8}, as given.
        R: (3, 3) float64 world → camera rotation. t: (3,) float64 translation (metres).
        width, height: the frame size the calibration was made for, or None when the file does not say
            (EasyMocap without ``H_``/``W_``): take it from the video (``with_size``).
        source: the file read (for EasyMocap the intri.yml; the extrinsics come from the extri.yml beside it).
    """

    name: str
    K: torch.Tensor
    dist: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    width: int | None
    height: int | None
    source: str

    @property
    def center(self) -> torch.Tensor:
        """(3,) float64 camera centre in world coordinates, C = −Rᵀ t."""
        return -self.R.T @ self.t

    def to_camera(self, X: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) → camera coordinates (..., 3) (z_cam > 0 in front of the camera)."""
        return X @ self.R.to(X).T + self.t.to(X)

    def project(self, X: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) → distorted pixels (..., 2) of the original frames (``cv2.projectPoints``).
        Points behind the camera (``to_camera(X)[..., 2] <= 0``) get meaningless values."""
        return project_distorted(X, self.K, self.dist, self.R, self.t)

    def pinhole_K(self, scale: float = 1.0) -> torch.Tensor:
        """(3, 3) float64 intrinsics of the undistorted frames resized by ``scale``: focal lengths (and skew)
        times ``scale``, principal point c' = (c + 0.5)·scale − 0.5 (pixel centres at integers)."""
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) \
                or scale <= 0:
            raise InputError(None, "scale", f"expected a positive number, got {scale!r}")
        K = self.K.clone()
        K[:2, :2] *= scale
        K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        return K

    def pinhole(self, scale: float, width: int, height: int, name: str | None = None) -> Camera:
        """The ideal pinhole ``Camera`` of the working images (undistorted, resized by ``scale``, of size
        width × height): K = ``pinhole_K(scale)``, the same R and t. ``name`` defaults to this camera's."""
        return Camera(self.name if name is None else name, self.pinhole_K(scale), self.R, self.t, width, height)

    def undistort_map(self, scale: float, width: int, height: int) -> torch.Tensor:
        """(height, width, 2) float32 map from the working image of ``pinhole(scale, width, height)`` to the
        original frame, for ``remap_bilinear(frame, map)``."""
        return undistort_map(self.K, self.dist, self.pinhole_K(scale), width, height)

    def undistort_pixels(self, uv_d: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
        """Distorted pixels (..., 2) of the original frames → pixels (..., 2) of ``pinhole(scale, ...)``."""
        return undistort_pixels(uv_d, self.K, self.dist, self.pinhole_K(scale))

    def with_size(self, width: int, height: int) -> "CalibratedCamera":
        """A copy with the frame size set (e.g. from the video when the calibration file has none)."""
        for field, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise InputError(self.source, f"{self.name}.{field}", f"expected a positive integer, got {v!r}")
        return dataclasses.replace(self, width=width, height=height)

    def __repr__(self) -> str:
        size = f"{self.width}×{self.height}" if self.width else "size unknown"
        c = ", ".join(f"{v:.3f}" for v in self.center.tolist())
        return (f"CalibratedCamera({self.name!r}, {size}, f=({self.K[0, 0].item():.1f}, {self.K[1, 1].item():.1f}), "
                f"dist={[round(v, 5) for v in self.dist.tolist()]}, center=({c}))")


# ---------------------------------------------------------------------------------------------- dispatch
def load_calibration(path: str | os.PathLike) -> list[CalibratedCamera]:
    """Read a calibration, choosing the reader from what ``path`` is:

    * a ``.toml`` file (or a folder holding exactly one) → ``read_toml_calibration`` (Pose2Sim / anipose /
      FreeMoCap);
    * an ``intri.yml`` (or ``extri.yml``) file, or a folder holding ``intri.yml`` + ``extri.yml`` →
      ``read_easymocap_calibration`` (``.yaml`` works too).
    """
    path = Path(path)
    src = str(path)
    if path.is_dir():
        for ext in (".yml", ".yaml"):
            if (path / f"intri{ext}").is_file():
                return read_easymocap_calibration(path / f"intri{ext}", path / f"extri{ext}")
        tomls = sorted(path.glob("*.toml"))
        if len(tomls) == 1:
            return read_toml_calibration(tomls[0])
        what = f"{len(tomls)} .toml files" if tomls else "no .toml file"
        raise InputError(src, None, f"calibration folder has {what} and no intri.yml: expected one .toml "
                                    f"calibration or an EasyMocap intri.yml + extri.yml pair")
    if not path.is_file():
        raise InputError(src, None, "calibration file or folder not found")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return read_toml_calibration(path)
    if suffix in (".yml", ".yaml") and path.stem.lower() in ("intri", "extri"):
        return read_easymocap_calibration(path.with_name(f"intri{path.suffix}"),
                                          path.with_name(f"extri{path.suffix}"))
    raise InputError(src, None, "unknown calibration format: expected a .toml file (Pose2Sim / anipose) or an "
                                "EasyMocap intri.yml / extri.yml (or a folder holding them)")


# ---------------------------------------------------------------------------------------------- helpers
def rodrigues(rvec) -> torch.Tensor:
    """Rotation vector (3,) (axis × angle in radians) → (3, 3) float64 rotation matrix, as ``cv2.Rodrigues``."""
    r = torch.as_tensor(rvec, dtype=torch.float64).reshape(3)
    theta = r.norm()
    Kx = torch.zeros(3, 3, dtype=torch.float64)
    Kx[0, 1], Kx[0, 2], Kx[1, 2] = -r[2], r[1], -r[0]
    Kx = Kx - Kx.T
    th = theta.item()
    if th < 1e-6:   # series: sin θ/θ ≈ 1 − θ²/6, (1 − cos θ)/θ² ≈ 1/2 − θ²/24
        a, b = 1 - th * th / 6, 0.5 - th * th / 24
    else:
        a, b = math.sin(th) / th, (1 - math.cos(th)) / (th * th)
    return torch.eye(3, dtype=torch.float64) + a * Kx + b * (Kx @ Kx)


def _numbers(value, shape: tuple, source, field, what: str) -> torch.Tensor:
    """``value`` as a float64 tensor reshaped to ``shape`` (same number of entries), finite; else InputError."""
    if isinstance(value, (str, bytes, dict)):
        raise InputError(source, field, f"expected {what}, got {value!r}")
    try:
        x = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise InputError(source, field, f"expected {what}, got {value!r}") from None
    if [s for s in x.shape if s != 1] != [s for s in shape if s != 1]:     # (3, 1), (1, 3), (3,) all fit (3,)
        raise InputError(source, field, f"expected {what}, got shape {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise InputError(source, field, "contains NaN or infinite values")
    return x.reshape(shape)


def _size_value(v, source, field) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0 or v != int(v):
        raise InputError(source, field, f"expected a positive whole number of pixels, got {v!r}")
    return int(v)


def _check_name(name, source, field):
    if not isinstance(name, str) or not name.strip() or "/" in name or "\\" in name or name in (".", ".."):
        raise InputError(source, field, f"expected a non-empty camera name usable as a folder name, got {name!r}")
    return name


def _check_KRt(K, R, t, width, height, where: dict):
    """``check_calibration`` with its errors re-labelled: ``where`` maps "K"/"R"/"t"/"width"/"height" to the
    (file, field) the value came from."""
    try:
        return check_calibration(K, R, t, width or 1, height or 1, "-", "x")
    except InputError as e:
        key = e.field.split(".", 1)[1]
        source, field = where[key]
        raise InputError(source, field, e.problem) from None


# ---------------------------------------------------------------------------------------------- TOML
def read_toml_calibration(path: str | os.PathLike) -> list[CalibratedCamera]:
    """Read a Pose2Sim / anipose / FreeMoCap calibration TOML.

    One table per camera: ``name`` (optional, default the table's key), ``size`` [width, height],
    ``matrix`` (K 3×3), ``distortions`` [k1, k2, p1, p2(, k3(, k4, k5, k6))], ``rotation`` (Rodrigues vector,
    world → camera), ``translation`` (3, metres), ``fisheye`` (optional bool; true is refused). Tables with none
    of these keys (``[metadata]``) are skipped. Cameras are returned in the file's order.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputError(src, None, "calibration file not found")
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(src, None, f"not valid TOML: {e}") from None
    cameras, seen = [], {}
    for key, table in doc.items():
        if not isinstance(table, dict) or not any(k in table for k in TOML_CAMERA_KEYS):
            continue
        fisheye = table.get("fisheye", False)
        if not isinstance(fisheye, bool):
            raise InputError(src, f"{key}.fisheye", f"expected true or false, got {fisheye!r}")
        if fisheye:
            raise InputError(src, f"{key}.fisheye", "fisheye lenses are not supported (only OpenCV's pinhole "
                                                    "radial-tangential model)")
        for field in ("size", "matrix", "distortions", "rotation", "translation"):
            if field not in table:
                raise InputError(src, f"{key}.{field}", "missing field")
        name = _check_name(table.get("name", key), src, f"{key}.name")
        if name in seen:
            raise InputError(src, f"{key}.name", f"duplicate camera name {name!r} (also table [{seen[name]}])")
        seen[name] = key
        size = table["size"]
        if not isinstance(size, list) or len(size) != 2:
            raise InputError(src, f"{key}.size", f"expected [width, height], got {size!r}")
        width, height = (_size_value(v, src, f"{key}.size") for v in size)
        rvec = _numbers(table["rotation"], (3,), src, f"{key}.rotation", "a Rodrigues rotation vector of 3 numbers")
        dist = check_distortion(table["distortions"], src, f"{key}.distortions")
        K, R, t = _check_KRt(table["matrix"], rodrigues(rvec), table["translation"], width, height,
                             {"K": (src, f"{key}.matrix"), "R": (src, f"{key}.rotation"),
                              "t": (src, f"{key}.translation"), "width": (src, f"{key}.size"),
                              "height": (src, f"{key}.size")})
        cameras.append(CalibratedCamera(name, K, dist, R, t, width, height, src))
    if not cameras:
        raise InputError(src, None, "no camera tables (expected tables with name, size, matrix, distortions, "
                                    "rotation, translation)")
    return cameras


# ---------------------------------------------------------------------------------------------- EasyMocap
def _open_filestorage(path: Path):
    import cv2

    src = str(path)
    if not path.is_file():
        raise InputError(src, None, "calibration file not found")
    try:
        fs = cv2.FileStorage(src, cv2.FILE_STORAGE_READ)
        ok = fs.isOpened() and fs.root().isMap()
    except (cv2.error, SystemError) as e:
        cause = e.__cause__ or e
        detail = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        raise InputError(src, None, f"cannot be parsed as OpenCV FileStorage YAML: {detail}") from None
    if not ok:
        raise InputError(src, None, "cannot be parsed as OpenCV FileStorage YAML (a syntax error, or an "
                                    "!!opencv-matrix whose data does not match rows × cols)")
    return fs


def _fs_get(fs, key: str):
    """(found, value): an !!opencv-matrix as a numpy array, a number as float, a string, or a list of names."""
    import cv2

    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return False, None
    if node.isInt() or node.isReal():
        return True, node.real()
    if node.isString():
        return True, node.string()
    if node.isSeq():
        return True, [node.at(i) for i in range(node.size())]
    try:
        return True, node.mat()
    except cv2.error:
        return True, None


def _fs_matrix(fs, key: str, shape: tuple, source: str, what: str, required: bool = True):
    found, value = _fs_get(fs, key)
    if not found:
        if required:
            raise InputError(source, key, f"missing field ({what})")
        return None
    if value is None or isinstance(value, (float, str, list)):
        raise InputError(source, key, f"expected an !!opencv-matrix ({what}) whose data fits its rows × cols")
    return _numbers(value, shape, source, key, what)


def _fs_names(fs, source: str):
    found, value = _fs_get(fs, "names")
    if not found:
        return None
    if not isinstance(value, list) or not value:
        raise InputError(source, "names", "expected a non-empty list of camera names")
    names = []
    for i, node in enumerate(value):
        if node.isString():
            names.append(node.string())
        elif (node.isInt() or node.isReal()) and math.isfinite(node.real()) and node.real() == int(node.real()):
            names.append(str(int(node.real())))     # an unquoted number: quote it in the file to keep "01"
        else:
            raise InputError(source, f"names[{i}]", "expected a camera name (a string)")
        _check_name(names[-1], source, f"names[{i}]")
    return names


def read_easymocap_calibration(intri: str | os.PathLike,
                               extri: str | os.PathLike | None = None) -> list[CalibratedCamera]:
    """Read an EasyMocap calibration (OpenCV FileStorage YAML, ``%YAML:1.0`` header optional).

    ``intri.yml``: ``names`` (the list of camera names), ``K_<name>`` (3×3), ``dist_<name>`` (1×5; ``D_<name>``
    accepted; 4, 5 or 8 coefficients), optionally ``H_<name>`` / ``W_<name>`` (image size; when absent width and
    height are None: fill them from the video with ``CalibratedCamera.with_size``). ``extri.yml`` (default: beside
    intri): ``R_<name>`` (3×1 Rodrigues) and/or ``Rot_<name>`` (3×3; when both are given they must agree),
    ``T_<name>`` (3×1, metres). ``intri`` may also be the folder holding both files.
    """
    intri = Path(intri)
    if intri.is_dir():
        intri, extri = intri / "intri.yml", intri / "extri.yml"
    extri = intri.with_name("extri" + (intri.suffix or ".yml")) if extri is None else Path(extri)
    isrc, esrc = str(intri), str(extri)
    fi, fe = _open_filestorage(intri), _open_filestorage(extri)
    names, nsrc = _fs_names(fi, isrc), isrc
    if names is None:
        names, nsrc = _fs_names(fe, esrc), esrc
    if names is None:
        raise InputError(isrc, "names", "missing field (the list of camera names)")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(nsrc, "names", f"duplicate camera names {dup}")
    cameras = []
    for n in names:
        K = _fs_matrix(fi, f"K_{n}", (3, 3), isrc, "the 3×3 intrinsic matrix")
        dkey = f"D_{n}" if _fs_get(fi, f"D_{n}")[0] and not _fs_get(fi, f"dist_{n}")[0] else f"dist_{n}"
        found, dval = _fs_get(fi, dkey)
        if not found:
            raise InputError(isrc, dkey, "missing field (the 1×5 distortion coefficients k1, k2, p1, p2, k3)")
        if dval is None or isinstance(dval, (float, str, list)):
            raise InputError(isrc, dkey, "expected an !!opencv-matrix of 4, 5 or 8 distortion coefficients whose "
                                         "data fits its rows × cols")
        dist = check_distortion(dval, isrc, dkey)
        width, height = _fs_size(fi, n, isrc)
        rvec = _fs_matrix(fe, f"R_{n}", (3,), esrc, "the 3×1 Rodrigues rotation vector", required=False)
        Rot = _fs_matrix(fe, f"Rot_{n}", (3, 3), esrc, "the 3×3 rotation matrix", required=False)
        if rvec is None and Rot is None:
            raise InputError(esrc, f"R_{n}", f"missing field (the 3×1 Rodrigues vector R_{n} or the 3×3 rotation "
                                             f"Rot_{n})")
        T = _fs_matrix(fe, f"T_{n}", (3,), esrc, "the 3×1 translation")
        if rvec is not None and Rot is not None:
            # validate Rot_ as a rotation first, then require both to say the same
            _check_KRt(K, Rot, T, width, height, {"K": (isrc, f"K_{n}"), "R": (esrc, f"Rot_{n}"),
                                                  "t": (esrc, f"T_{n}"), "width": (isrc, f"W_{n}"),
                                                  "height": (isrc, f"H_{n}")})
            gap = (rodrigues(rvec) - Rot).abs().max().item()
            if gap > ROTATION_AGREEMENT_TOL:
                raise InputError(esrc, f"Rot_{n}", f"disagrees with R_{n} (max difference {gap:.2e} from "
                                                   f"Rodrigues(R_{n}))")
        R = rodrigues(rvec) if rvec is not None else Rot
        rfield = f"R_{n}" if rvec is not None else f"Rot_{n}"
        K, R, t = _check_KRt(K, R, T, width, height, {"K": (isrc, f"K_{n}"), "R": (esrc, rfield),
                                                      "t": (esrc, f"T_{n}"), "width": (isrc, f"W_{n}"),
                                                      "height": (isrc, f"H_{n}")})
        cameras.append(CalibratedCamera(n, K, dist, R, t, width, height, isrc))
    return cameras


def _fs_size(fs, name: str, source: str):
    found_w, w = _fs_get(fs, f"W_{name}")
    found_h, h = _fs_get(fs, f"H_{name}")
    if not found_w and not found_h:
        return None, None
    if found_w != found_h:
        missing = f"W_{name}" if not found_w else f"H_{name}"
        raise InputError(source, missing, "missing field (give both H_ and W_, or neither)")
    return _size_value(w, source, f"W_{name}"), _size_value(h, source, f"H_{name}")


# ---------------------------------------------------------------------------------------------- matching
def _tokens(name: str) -> list[str]:
    return [s for s in re.split(r"[^0-9a-z]+", name.lower()) if s]


def _contains(a: list[str], b: list[str]) -> bool:
    """b is a contiguous run of a's tokens."""
    return bool(b) and any(a[i:i + len(b)] == b for i in range(len(a) - len(b) + 1))


def _one_number(name: str):
    nums = re.findall(r"\d+", name)
    return int(nums[0]) if len(nums) == 1 else None


_RULES = (
    ("exact", lambda c, v: c == v),
    ("name tokens", lambda c, v: _contains(_tokens(c), _tokens(v)) or _contains(_tokens(v), _tokens(c))),
    ("camera number", lambda c, v: _one_number(c) is not None and _one_number(c) == _one_number(v)),
)


def match_cameras(calibration_names: Sequence[str], video_names: Sequence[str],
                  source: str | None = None) -> tuple[list[tuple[int, int]], str]:
    """Pair calibration cameras with videos (e.g. their file stems).

    Tried in order, the first that pairs every camera with exactly one video wins: the same name; the same
    name tokens, case-insensitive (one name's tokens, split at non-alphanumerics, a run of the other's:
    ``int_cam01_img`` ↔ ``cam01``); the same number when each name has exactly one (``camera_1`` ↔ ``cam01``).
    If no rule pairs any name, and the counts agree, by order. Anything else (different counts, names that pair
    only partly or ambiguously, duplicates) is an ``InputError`` naming both lists.

    Returns: (pairs, how): ``pairs`` a list of (cam_index, video_index) sorted by cam_index; ``how`` a sentence
    describing the choice, for the caller to print, e.g. ``"by name: cam01 <- int_cam01_img, ..."``.
    """
    cal, vid = [str(c) for c in calibration_names], [str(v) for v in video_names]
    lists = f"calibration cameras {cal}, videos {vid}"
    for what, names in (("calibration cameras", cal), ("videos", vid)):
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InputError(source, "cameras", f"duplicate names among the {what} {dup} ({lists})")
    if not cal or not vid:
        raise InputError(source, "cameras", f"nothing to match ({lists})")
    best = None
    for rule, same in _RULES:
        M = [[same(c, v) for v in vid] for c in cal]
        rows = [sum(r) for r in M]
        cols = [sum(M[i][j] for i in range(len(cal))) for j in range(len(vid))]
        if len(cal) == len(vid) and all(r == 1 for r in rows) and all(k == 1 for k in cols):
            pairs = [(i, row.index(True)) for i, row in enumerate(M)]
            desc = ", ".join(f"{vid[j]} <- {cal[i]}" for i, j in sorted(pairs, key=lambda p: p[1]))
            return pairs, f"by name ({rule}): {desc}"
        n = sum(rows)
        if n and (best is None or n > best[0]):
            best = (n, rule, rows, cols, M)
    if best is not None:
        _, rule, rows, cols, M = best
        lone_c = [c for c, r in zip(cal, rows) if r != 1]
        lone_v = [v for v, k in zip(vid, cols) if k != 1]
        detail = f"unmatched or ambiguous calibration cameras {lone_c}, videos {lone_v}; best rule: {rule}"
        if len(cal) != len(vid):
            raise InputError(source, "cameras", f"{len(cal)} calibration cameras but {len(vid)} videos: every "
                                                f"camera needs exactly one video and every video a camera "
                                                f"({detail}): {lists}")
        raise InputError(source, "cameras", f"camera names match the videos only partly or ambiguously "
                                            f"({detail}): {lists}. Rename the videos after the cameras")
    if len(cal) != len(vid):
        raise InputError(source, "cameras", f"{len(cal)} calibration cameras but {len(vid)} videos, and no names "
                                            f"match: {lists}")
    pairs = [(i, i) for i in range(len(cal))]
    desc = ", ".join(f"{v} <- {c}" for c, v in zip(cal, vid))
    return pairs, f"by order (no camera name matches a video name): {desc}"
