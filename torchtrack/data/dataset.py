"""Reading a multi-view data set (observations only) with validation, and a small prefetching frame cache.

Layout of a data set folder::

    cameras.json                     {"fps": f, "cameras": [{"name","K","R","t","width","height"}, ...]}
    images/<camera>/<frame:06d>.png  frames 0 … T−1 for every camera, 8-bit RGB(A) or grey
    init_pose.json                   {"param_names": [...], "pose": [...]}  (frame 0 only)

``load_dataset`` checks everything it can without decoding images (every PNG's signature and header size,
the frame numbering, the frame counts); a PNG whose data is corrupt is reported when it is read. Every problem
is one ``InputError`` naming the file and the field. Ground truth is never read here (see ``groundtruth``).
"""

from __future__ import annotations

import math
import os
import re
import struct
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from PIL import Image

from torchtrack.camera import CameraSet, load_cameras
from torchtrack.core import InputError, read_json_object
from torchtrack.core.threads import lower_priority

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FRAME_FILE = re.compile(r"^(\d{6})\.png$")


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR header; InputError if the file is not an 8-bit PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(29)
    except OSError as e:
        raise InputError(str(path), None, f"unreadable PNG: {e.strerror}") from None
    if len(head) < 29 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise InputError(str(path), None, "unreadable PNG: not a PNG file (bad signature or header)")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    if bit_depth != 8 or colour_type not in (0, 2, 3, 4, 6):
        raise InputError(str(path), "bit depth", f"expected an 8-bit PNG, got bit depth {bit_depth}, "
                                                 f"colour type {colour_type}")
    return width, height


def read_png(path: Path, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Decode a PNG into an (H, W, 3) uint8 tensor (grey/palette/alpha converted to RGB); InputError if it is
    unreadable or (when given) its (width, height) differs from ``size``."""
    try:
        with Image.open(path) as im:
            im.load()
            if size is not None and im.size != tuple(size):
                raise InputError(str(path), "size", f"image is {im.size[0]}×{im.size[1]} but its calibration says "
                                                    f"{size[0]}×{size[1]}")
            arr = np.asarray(im if im.mode == "RGB" else im.convert("RGB"))
    except InputError:
        raise
    except (OSError, SyntaxError, ValueError) as e:        # PIL's errors for truncated / corrupt data
        raise InputError(str(path), None, f"unreadable PNG: {e}") from None
    return torch.from_numpy(arr.copy())


class Dataset:
    """A validated data set: calibrated cameras, T frames per camera, the initial pose.

    Attributes: ``root`` (Path), ``cameras`` (CameraSet, C cameras), ``fps``, ``n_frames`` (T), ``init_pose``
    (P,) float32, ``param_names`` (P names), ``image_size`` (W, H) when all cameras share it.

    ``frames(t)`` keeps the last ``cache_frames`` frames and reads the next ``prefetch`` frames in background
    threads, so a tracker going forwards through the sequence rarely waits for PNG decoding.
    """

    def __init__(self, root: Path, cameras: CameraSet, fps: float, n_frames: int, init_pose: torch.Tensor,
                 param_names: list[str], cache_frames: int = 4, prefetch: int = 2):
        self.root, self.cameras, self.fps, self.n_frames = Path(root), cameras, float(fps), int(n_frames)
        self.init_pose, self.param_names = init_pose, list(param_names)
        self.cache_frames, self.prefetch = max(1, int(cache_frames)), max(0, int(prefetch))
        self._cache: OrderedDict[int, torch.Tensor] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._executor: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return self.n_frames

    @property
    def image_size(self) -> tuple[int, int]:
        return self.cameras.image_size

    def image_path(self, cam_idx: int, frame: int) -> Path:
        return self.root / "images" / self.cameras[cam_idx].name / f"{frame:06d}.png"

    def image(self, cam_idx: int, frame: int) -> torch.Tensor:
        """(H, W, 3) uint8 image of camera ``cam_idx`` at ``frame``."""
        self._check_index(cam_idx, frame)
        with self._lock:
            cached = self._cache.get(frame)
        if cached is not None:
            return cached[cam_idx].clone()
        cam = self.cameras[cam_idx]
        return read_png(self.image_path(cam_idx, frame), (cam.width, cam.height))

    def frames(self, frame: int) -> torch.Tensor:
        """(C, H, W, 3) uint8 images of all cameras at ``frame`` (needs one image size for all cameras)."""
        self._check_index(0, frame)
        self.image_size                                            # InputError when camera sizes differ
        with self._lock:
            imgs = self._cache.get(frame)
            if imgs is not None:
                self._cache.move_to_end(frame)
            fut = self._pending.pop(frame, None)
        if imgs is None:
            imgs = fut.result() if fut is not None else self._read_frame(frame)
            with self._lock:
                self._cache[frame] = imgs
                while len(self._cache) > self.cache_frames:
                    self._cache.popitem(last=False)
        self._schedule(frame)
        return imgs.clone()

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, torch.Tensor]]:
        """Yield ``(frame, (C, H, W, 3) uint8)`` for start ≤ frame < stop, prefetching ahead."""
        stop = self.n_frames if stop is None else stop
        for t in range(start, stop):
            yield t, self.frames(t)

    def close(self) -> None:
        """Stop the prefetching threads and drop the cache."""
        with self._lock:
            for fut in self._pending.values():
                fut.cancel()
            self._pending.clear()
            self._cache.clear()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return (f"Dataset({str(self.root)!r}, cameras={self.cameras.names}, n_frames={self.n_frames}, "
                f"fps={self.fps:g})")

    # ------------------------------------------------------------------ internals
    def _check_index(self, cam_idx: int, frame: int) -> None:
        if not 0 <= cam_idx < len(self.cameras):
            raise IndexError(f"camera index {cam_idx} out of range [0, {len(self.cameras)})")
        if not 0 <= frame < self.n_frames:
            raise IndexError(f"frame {frame} out of range [0, {self.n_frames})")

    def _read_frame(self, frame: int) -> torch.Tensor:
        return torch.stack([read_png(self.image_path(c, frame), (cam.width, cam.height))
                            for c, cam in enumerate(self.cameras)])

    def _schedule(self, frame: int) -> None:
        """Start reading frame+1 … frame+prefetch; cancel prefetches outside that window."""
        if self.prefetch == 0:
            return
        window = set(range(frame + 1, min(frame + 1 + self.prefetch, self.n_frames)))
        with self._lock:
            for f in [f for f in self._pending if f not in window]:
                self._pending.pop(f).cancel()
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="torchtrack-frames",
                                                    initializer=lower_priority)
            for f in sorted(window):
                if f not in self._cache and f not in self._pending:
                    self._pending[f] = self._executor.submit(self._read_frame, f)


def load_dataset(root: str | os.PathLike, param_names: Sequence[str] | None = None, cache_frames: int = 4,
                 prefetch: int = 2) -> Dataset:
    """Open and validate a data set folder (see the module docstring).

    Args:
        root: the data set folder.
        param_names: the pose parameter names the caller expects (e.g. ``Rig.param_names``); when given,
            ``init_pose.json`` must list exactly these, in this order.
        cache_frames, prefetch: see ``Dataset``.
    Raises: InputError naming the file and the field for any problem.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(str(root), None, "data set folder not found")
    cameras, fps = load_cameras(root / "cameras.json")
    cams = CameraSet(cameras)
    n_frames = _check_images(root, cams)
    init_pose, names = load_init_pose(root / "init_pose.json", param_names)
    return Dataset(root, cams, fps, n_frames, init_pose, names, cache_frames=cache_frames, prefetch=prefetch)


def _check_images(root: Path, cams: CameraSet) -> int:
    """Check images/<camera>/ for every camera: frames 0 … T−1, equal T, PNG headers of the calibrated size."""
    counts = {}
    for i, cam in enumerate(cams):
        folder = root / "images" / cam.name
        if not folder.is_dir():
            raise InputError(str(folder), f"cameras[{i}].name",
                             f"image folder for camera {cam.name!r} is missing")
        numbers = sorted(int(m.group(1)) for m in map(_FRAME_FILE.match, os.listdir(folder)) if m)
        if not numbers:
            raise InputError(str(folder), None, "no frames (expected files 000000.png, 000001.png, ...)")
        present = set(numbers)
        gap = next((f for f in range(numbers[-1] + 1) if f not in present), None)
        if gap is not None:
            raise InputError(str(folder / f"{gap:06d}.png"), "frame",
                             f"missing frame {gap} of camera {cam.name!r} (frames 0…{numbers[-1]} expected, "
                             f"{len(numbers)} present)")
        for f in numbers:
            path = folder / f"{f:06d}.png"
            size = png_size(path)
            if size != (cam.width, cam.height):
                raise InputError(str(path), "size", f"image is {size[0]}×{size[1]} but cameras.json gives "
                                                    f"cameras[{i}] ({cam.name!r}) {cam.width}×{cam.height}")
        counts[cam.name] = len(numbers)
    if len(set(counts.values())) > 1:
        most = max(counts.values())
        short = min(counts, key=counts.get)
        raise InputError(str(root / "images" / short / f"{counts[short]:06d}.png"), "frame count",
                         f"cameras have different frame counts {counts}: camera {short!r} stops at frame "
                         f"{counts[short] - 1}, others reach {most - 1}")
    return next(iter(counts.values()))


def load_init_pose(path: str | os.PathLike, param_names: Sequence[str] | None = None) -> tuple[torch.Tensor,
                                                                                             list[str]]:
    """Read ``init_pose.json`` → (pose (P,) float32, param_names). Checks the names (strings, unique, equal
    to ``param_names`` when given) and the values (P finite numbers)."""
    path = Path(path)
    src = str(path)
    doc = read_json_object(path, "'param_names' and 'pose'")
    for key in ("param_names", "pose"):
        if key not in doc:
            raise InputError(src, key, "missing field")
    names, pose = doc["param_names"], doc["pose"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise InputError(src, "param_names", "expected a non-empty list of names")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(src, "param_names", f"duplicate names {dup}")
    if not isinstance(pose, list) or len(pose) != len(names):
        raise InputError(src, "pose", f"expected a list of {len(names)} numbers (one per param_names entry), "
                                      f"got {len(pose) if isinstance(pose, list) else type(pose).__name__}")
    for j, x in enumerate(pose):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise InputError(src, f"pose[{j}]", f"expected a number, got {x!r}")
        if not math.isfinite(x):
            raise InputError(src, f"pose[{j}]", f"{names[j]} is {x} (NaN or infinite)")
    if param_names is not None and list(param_names) != names:
        expected = list(param_names)
        if len(expected) != len(names):
            problem = f"{len(names)} parameters, expected {len(expected)}"
        else:
            j = next(k for k, (a, b) in enumerate(zip(names, expected)) if a != b)
            problem = f"param_names[{j}] is {names[j]!r}, expected {expected[j]!r}"
        raise InputError(src, "param_names", f"do not match the expected parameters: {problem}")
    return torch.tensor(pose, dtype=torch.float32), names
