"""A user's recording as Pose2Sim lays out a trial, read as a data set the tracker can use.

Layout of a recording folder::

    calibration/*.toml              Pose2Sim / anipose / FreeMoCap calibration (one file), or
    calibration/intri.yml, extri.yml   EasyMocap / OpenCV calibration
    videos/<camera>.mp4|avi|mov|mkv one synchronised video per camera, or
    images/<camera>/<frame>.png|jpg frames per camera (then ``fps`` comes from configs/recording.toml)
    pose/<camera>_json/*.json       optional: 2D keypoints (OpenPose JSON) of the first frames, for ``init``
    init_pose.json, body.json       written by ``torchtrack init`` (the first pose and the subject's body)

Cameras are matched to videos by name, else by order (``match_cameras``; the choice is printed). Frames are
decoded on demand (PyAV, streaming, seeking when needed), never converted to files: each frame of each camera
is reduced by area averaging to about the working scale, then undistorted into the ideal pinhole camera of the
working images (``CalibratedCamera.pinhole``) by one bilinear remap with a map computed once. The tracker
then sees a data set of pinhole cameras, exactly as for S4-synth.

World frame: the calibration's, turned so that the configured up axis is +z (identity for z-up calibrations);
``world_from_internal`` (3, 3) maps the tracker's frame back, and the run's markers are written in the
calibration's frame.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from torchtrack.camera import CameraSet
from torchtrack.camera.calibration import CalibratedCamera, load_calibration, match_cameras
from torchtrack.camera.distortion import remap_bilinear
from torchtrack.core import InputError
from torchtrack.data.dataset import Dataset, load_init_pose
from torchtrack.data.video import check_synchronised, open_frames

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
SIZE_TOLERANCE = 0.02     # a calibration's image size may differ from its video's by this share (cropped sensor)


def is_recording(root: str | os.PathLike) -> bool:
    """True for a recording folder (``calibration/`` and ``videos/`` or ``images/``, no ``cameras.json``)."""
    root = Path(root)
    return (root / "calibration").is_dir() and not (root / "cameras.json").is_file() and (
        (root / "videos").is_dir() or (root / "images").is_dir())


def up_rotation(up_axis: str) -> np.ndarray:
    """(3, 3) rotation Q taking the calibration's world into the tracker's z-up frame (X_int = Q X_world) for
    ``up_axis`` in "z", "-z", "y", "-y", "x", "-x" (the calibration's axis that points up)."""
    axes = {"x": 0, "y": 1, "z": 2}
    if not isinstance(up_axis, str):
        raise InputError("configs/recording.toml", "recording.up_axis",
                         f"expected one of x, y, z (optionally signed), got {up_axis!r}")
    a = up_axis.strip().lower()
    sign = -1.0 if a.startswith("-") else 1.0
    a = a.lstrip("+-")
    if a not in axes:
        raise InputError("configs/recording.toml", "recording.up_axis",
                         f"expected one of x, y, z (optionally signed), got {up_axis!r}")
    up = np.zeros(3)
    up[axes[a]] = sign
    if a == "z":
        return np.diag([1.0, sign, sign])
    # a right-handed frame whose third row is ``up``
    first = np.zeros(3)
    first[(axes[a] + 1) % 3] = 1.0
    second = np.cross(up, first)
    return np.stack([first, second, up])


@dataclass
class RecordingSource:
    """What a recording folder holds, validated: the calibrated cameras (in the tracker's frame, full
    resolution, with distortion), their frame readers, the frame count and rate, the keypoint folders."""

    root: Path
    cameras: list[CalibratedCamera]
    readers: list
    n_frames: int
    fps: float
    keypoint_dirs: list[Optional[Path]]
    world_from_internal: np.ndarray
    matching: str

    def close(self) -> None:
        for r in self.readers:
            r.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _find_calibration(root: Path) -> Path:
    cal = root / "calibration"
    tomls = sorted(cal.glob("*.toml"))
    if len(tomls) > 1:
        raise InputError(str(cal), None, f"several calibration files {[p.name for p in tomls]}: keep one")
    if tomls:
        return tomls[0]
    if (cal / "intri.yml").is_file():
        return cal
    raise InputError(str(cal), None, "no calibration: expected one .toml (Pose2Sim / anipose / FreeMoCap) or "
                                     "intri.yml + extri.yml (EasyMocap)")


def _camera_inputs(root: Path) -> tuple[list[Path], list[str]]:
    vids = root / "videos"
    if vids.is_dir():
        files = sorted(p for p in vids.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
        if files:
            return files, [p.stem for p in files]
    imgs = root / "images"
    if imgs.is_dir():
        folders = sorted(p for p in imgs.iterdir() if p.is_dir())
        if folders:
            return folders, [p.name for p in folders]
    raise InputError(str(root), "videos", f"no videos ({', '.join(VIDEO_SUFFIXES)}) in videos/ and no camera "
                                          f"folders in images/")


def open_source(root: str | os.PathLike, up_axis: str = "z", fps: Optional[float] = None,
                log=print) -> RecordingSource:
    """Validate and open a recording folder (module docstring). ``fps`` is needed for image folders."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(str(root), None, "recording folder not found")
    cal_path = _find_calibration(root)
    cams = load_calibration(cal_path)
    inputs, stems = _camera_inputs(root)
    pairs, how = match_cameras([c.name for c in cams], stems, str(cal_path))
    log(f"cameras matched {how}")
    Q = up_rotation(up_axis)
    readers, ordered, kdirs = [], [], []
    try:
        for ci, vi in pairs:
            reader = open_frames(inputs[vi], fps=fps if inputs[vi].is_dir() else None)
            readers.append(reader)
            cam = cams[ci]
            if cam.width is None or cam.height is None:
                cam = cam.with_size(reader.width, reader.height)
            elif (cam.width, cam.height) != (reader.width, reader.height):
                dw = abs(cam.width - reader.width) / cam.width
                dh = abs(cam.height - reader.height) / cam.height
                if max(dw, dh) > SIZE_TOLERANCE:
                    raise InputError(str(inputs[vi]), "size",
                                     f"frames are {reader.width}×{reader.height} but {cal_path.name} calibrates "
                                     f"{cam.name!r} for {cam.width}×{cam.height}")
                log(f"note: {inputs[vi].name} is {reader.width}×{reader.height}, its calibration "
                    f"{cam.width}×{cam.height}; the calibration's intrinsics are used as they are")
                cam = cam.with_size(reader.width, reader.height)
            if up_axis.strip().lower() != "z":
                Qt = torch.from_numpy(Q.T.copy())
                cam = CalibratedCamera(cam.name, cam.K, cam.dist, cam.R @ Qt, cam.t, cam.width, cam.height,
                                       cam.source)
            ordered.append(cam)
            kdirs.append(_keypoint_dir(root, cam.name, stems[vi]))
        n_frames, rate = check_synchronised(readers, [stems[vi] for _, vi in pairs])
    except BaseException:
        for r in readers:
            r.close()
        raise
    return RecordingSource(root, ordered, readers, n_frames, rate, kdirs, Q.T.copy(), how)


def _keypoint_dir(root: Path, camera: str, stem: str) -> Optional[Path]:
    from torchtrack.data.keypoints import find_keypoint_folder

    pose = root / "pose"
    return find_keypoint_folder(pose, camera, stem) if pose.is_dir() else None


def undistort_keypoints(cameras: Sequence[CalibratedCamera], uv: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """Keypoints (F, C, N, 2) in the original (distorted) pixels of each camera → the pixels of its pinhole camera
    at ``scale`` (``CalibratedCamera.undistort_pixels``); NaN (missing) stays NaN."""
    out = torch.full_like(uv, float("nan"))
    for c, cam in enumerate(cameras):
        ok = torch.isfinite(uv[:, c]).all(-1)
        out[:, c][ok] = cam.undistort_pixels(uv[:, c][ok], scale)
    return out


def working_size(cameras: Sequence[CalibratedCamera], scale: float) -> tuple[int, int]:
    """(W, H) shared by all working images: the largest original size times ``scale``, rounded."""
    return (max(1, round(max(c.width for c in cameras) * scale)),
            max(1, round(max(c.height for c in cameras) * scale)))


class Recording(Dataset):
    """A recording as a ``Dataset``: pinhole working cameras, undistorted frames at the working scale.

    Extra attributes: ``source`` (``RecordingSource``), ``scale`` (working scale), ``world_from_internal``,
    ``floor_height`` (metres along the up axis in the tracker's frame, or None), ``body_path``.
    """

    def __init__(self, source: RecordingSource, scale: float, init_pose: torch.Tensor, param_names: list[str],
                 floor_height: Optional[float] = None, body_path: Optional[Path] = None, **kw):
        W, H = working_size(source.cameras, scale)
        cams = CameraSet([c.pinhole(scale, W, H, name=_safe_name(c.name)) for c in source.cameras])
        super().__init__(source.root, cams, source.fps, source.n_frames, init_pose, param_names, **kw)
        self.source, self.scale = source, float(scale)
        self.world_from_internal = source.world_from_internal
        self.floor_height, self.body_path = floor_height, body_path
        self._keypoint_index: Optional[list] = None
        # per camera: integer area-reduction factor, then the undistortion map into the reduced frame
        self._reduce = max(1, int(math.floor(1.0 / scale + 1e-9)))
        k = self._reduce
        self._maps = [(c.undistort_map(scale, W, H) + 0.5) / k - 0.5 for c in source.cameras]

    def image_path(self, cam_idx: int, frame: int) -> Path:
        return self.source.readers[cam_idx].path

    def keypoints(self, frame: int, keypoint_set: str = "auto"):
        """The 2D keypoints of ``frame`` in every view, in the working images' pixels (undistorted, scaled):
        (sites, uv (C, N, 2) float64, conf (C, N)), or None when no view has a keypoint file for that frame."""
        from torchtrack.data.keypoints import keypoint_files, load_keypoints

        if self._keypoint_index is None:
            self._keypoint_index = [keypoint_files(d) if d is not None else {} for d in self.source.keypoint_dirs]
        if not any(frame in idx for idx in self._keypoint_index):
            return None
        if any(d is None for d in self.source.keypoint_dirs):
            return None
        kp = load_keypoints(self.source.keypoint_dirs, [frame], keypoint_set, missing_ok=True)
        uv = undistort_keypoints(self.source.cameras, torch.from_numpy(kp.uv), self.scale)[0]
        return kp.sites, uv, torch.from_numpy(kp.conf[0])

    def image(self, cam_idx: int, frame: int) -> torch.Tensor:
        self._check_index(cam_idx, frame)
        return self._working(cam_idx, frame)

    def original(self, cam_idx: int, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 original (distorted, full-resolution) frame."""
        self._check_index(cam_idx, frame)
        return self.source.readers[cam_idx].read(frame)

    def _working(self, c: int, frame: int) -> torch.Tensor:
        img = torch.from_numpy(self.source.readers[c].read(frame))
        k = self._reduce
        if k > 1:
            H, W = img.shape[0] // k * k, img.shape[1] // k * k
            x = img[:H, :W].permute(2, 0, 1)[None].float()
            img = torch.nn.functional.avg_pool2d(x, k)[0].permute(1, 2, 0)
        return remap_bilinear(img, self._maps[c]).round().clamp(0, 255).to(torch.uint8) \
            if img.is_floating_point() else remap_bilinear(img, self._maps[c])

    def _read_frame(self, frame: int) -> torch.Tensor:
        return torch.stack([self._working(c, frame) for c in range(len(self.cameras))])

    def close(self) -> None:
        super().close()
        self.source.close()

    def __repr__(self) -> str:
        return (f"Recording({str(self.root)!r}, cameras={self.cameras.names}, n_frames={self.n_frames}, "
                f"fps={self.fps:g}, scale={self.scale:.3f}, working size={self.cameras.image_size})")


def _config_number(v, field: str, want: str, allow_zero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or \
            (v == 0 and not allow_zero):
        raise InputError("configs/recording.toml", field, f"expected {want}, got {v!r}")
    return float(v)


def _safe_name(name: str) -> str:
    return name.replace("/", "_").replace(os.sep, "_") or "camera"


def subject_height_px(rig, pose: torch.Tensor, cameras: Sequence[CalibratedCamera]) -> list[float]:
    """Per camera, the subject's height in original pixels: the vertical extent of the posed mesh."""
    V = rig.mesh_vertices(pose.double()[None])[0]
    out = []
    for cam in cameras:
        uv = cam.project(V)
        out.append(float(uv[:, 1].max() - uv[:, 1].min()))
    return out


def appearance_groups(rig, how: str):
    """The rig with the appearance groups of a recording's subject: "rig" keeps the rig's (skin, shirt,
    trousers, shoes), "per_link" gives every body link a colour model of its own (``Rig.with_groups``): a
    user's subject wears what it wears, so no two parts are assumed to look alike."""
    from torchtrack.rig import BODY_LINKS

    if how == "rig":
        return rig
    if how == "per_link":
        return rig.with_groups({link: link for link in BODY_LINKS})
    raise InputError("configs/recording.toml", "recording.appearance_groups",
                     f"expected \"rig\" or \"per_link\", got {how!r}")


def choose_scale(rig, pose: torch.Tensor, cameras: Sequence[CalibratedCamera], cfg: dict, log=print) -> float:
    """The working scale: ``working_scale`` when > 0, else the scale at which the subject (the rig at
    ``pose``, median over the views) is ``target_subject_px`` tall (at most 1); printed."""
    scale = _config_number(cfg.get("working_scale", 0.0), "recording.working_scale", "a scale > 0, or 0 (auto)",
                           allow_zero=True)
    if scale > 0:
        return scale
    target = _config_number(cfg.get("target_subject_px", 215.0), "recording.target_subject_px",
                            "a positive number of pixels")
    heights = float(np.median(subject_height_px(rig, pose, cameras)))
    scale = min(1.0, target / heights)
    log(f"working scale {scale:.3f}: the subject is {heights:.0f} px tall in the original frames (median over "
        f"views), {heights * scale:.0f} px at this scale")
    return scale


def load_recording(root: str | os.PathLike, cfg: dict, param_names: Sequence[str], rig=None, log=print,
                   **kw) -> Recording:
    """Open a recording for tracking: ``init_pose.json`` (and ``body.json`` if present) must exist (``torchtrack
    init`` writes them). ``cfg`` is the ``[recording]`` section of configs/recording.toml. The working scale is
    ``working_scale`` when > 0, else chosen so that the subject (the rig at the first pose, median over the
    views) is ``target_subject_px`` tall; it is printed."""
    root = Path(root)
    source = open_source(root, cfg.get("up_axis", "z"), cfg.get("fps") or None, log=log)
    try:
        init_path = root / "init_pose.json"
        if not init_path.is_file():
            raise InputError(str(init_path), None, "missing: run `torchtrack init REC` first (it fits the first "
                                                   "pose and the body to the keypoints in pose/)")
        pose, names = load_init_pose(init_path, param_names)
        import json
        extra = json.loads(init_path.read_text())
        floor = cfg.get("floor_height", "auto")
        if floor == "auto":
            floor = extra.get("floor_height")
            if floor is not None and (isinstance(floor, bool) or not isinstance(floor, (int, float))
                                      or not math.isfinite(floor)):
                raise InputError(str(init_path), "floor_height", f"expected a number of metres, got {floor!r}")
        elif isinstance(floor, bool) or not isinstance(floor, (int, float)) or not math.isfinite(floor):
            raise InputError("configs/recording.toml", "recording.floor_height",
                             f"expected \"auto\" or a number of metres, got {floor!r}")
        body_path = root / "body.json"
        body_path = body_path if body_path.is_file() else None
        if rig is None:
            from torchtrack.rig import Rig
            rig = Rig.load(body_path) if body_path else Rig.load()
        scale = choose_scale(rig, pose, source.cameras, cfg, log)
        rec = Recording(source, scale, pose, names, floor_height=None if floor is None else float(floor),
                        body_path=body_path, **kw)
    except BaseException:
        source.close()
        raise
    log(f"working images {rec.cameras.image_size[0]}×{rec.cameras.image_size[1]} "
        f"(scale {rec.scale:.3f}), {rec.n_frames} frames at {rec.fps:g} fps")
    return rec
