"""Ground truth of a synthetic data set (``groundtruth.npz``): for synth, report and tests only — never the
tracker.

Arrays: ``markers (T, 15, 3)`` metres, ``marker_names (15,)``, ``pose (T, P)``, ``param_names (P,)``,
``labels (T,)`` segment labels (e.g. walk, walk2jog, jog, balance), ``fps`` scalar. Names and labels are
stored as numpy unicode arrays, so the file loads without pickle.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from torchtrack.core import InputError, atomic_save_npz

GROUNDTRUTH_FILE = "groundtruth.npz"
_FIELDS = ("markers", "marker_names", "pose", "param_names", "labels", "fps")


@dataclass(frozen=True)
class GroundTruth:
    """markers (T, M, 3) float32 metres, pose (T, P) float32, labels list of T strings."""
    markers: torch.Tensor
    marker_names: list[str]
    pose: torch.Tensor
    param_names: list[str]
    labels: list[str]
    fps: float

    @property
    def n_frames(self) -> int:
        return self.markers.shape[0]

    def __getitem__(self, key: str):
        """Mapping-style access, ``gt["markers"]``, as for the npz file's arrays."""
        if key not in _FIELDS:
            raise KeyError(key)
        return getattr(self, key)

    def keys(self) -> tuple[str, ...]:
        return _FIELDS


def save_groundtruth(path: str | os.PathLike, markers, marker_names: Sequence[str], pose,
                     param_names: Sequence[str], labels: Sequence[str], fps: float) -> Path:
    """Validate and write ``groundtruth.npz`` atomically (a folder is given → ``<folder>/groundtruth.npz``)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path / GROUNDTRUTH_FILE
    arrays = {"markers": np.asarray(torch.as_tensor(markers, dtype=torch.float64).numpy()),
              "marker_names": np.asarray(list(marker_names), dtype=str),
              "pose": np.asarray(torch.as_tensor(pose, dtype=torch.float64).numpy()),
              "param_names": np.asarray(list(param_names), dtype=str),
              "labels": np.asarray(list(labels), dtype=str),
              "fps": np.asarray(float(fps))}
    _validate(arrays, str(path))
    return atomic_save_npz(path, **arrays)


def load_groundtruth(root: str | os.PathLike) -> GroundTruth:
    """Read and validate ``<root>/groundtruth.npz`` (or the .npz path itself)."""
    path = Path(root)
    if path.suffix != ".npz":
        path = path / GROUNDTRUTH_FILE
    src = str(path)
    if not path.is_file():
        raise InputError(src, None, "file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _FIELDS if k not in z.files]
            if missing:
                raise InputError(src, missing[0], "missing field")
            arrays = {k: z[k] for k in _FIELDS}
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise InputError(src, None, f"not a readable .npz file: {e}") from None
    _validate(arrays, src)
    return GroundTruth(markers=torch.from_numpy(arrays["markers"].astype(np.float32)),
                       marker_names=[str(s) for s in arrays["marker_names"]],
                       pose=torch.from_numpy(arrays["pose"].astype(np.float32)),
                       param_names=[str(s) for s in arrays["param_names"]],
                       labels=[str(s) for s in arrays["labels"]], fps=float(arrays["fps"]))


def _validate(a: dict, src: str) -> None:
    def names(key, n=None):
        x = a[key]
        if x.dtype.kind != "U" or x.ndim != 1 or (n is not None and len(x) != n):
            want = f"({n},)" if n is not None else "(N,)"
            raise InputError(src, key, f"expected a {want} array of strings, got {x.dtype} {x.shape}")
        if key != "labels" and len(set(x.tolist())) != len(x):
            raise InputError(src, key, "duplicate names")

    def numeric(key, shape):
        x = a[key]
        if x.dtype.kind not in "fiu":
            raise InputError(src, key, f"expected numbers, got dtype {x.dtype}")
        if x.ndim != len(shape) or any(w is not None and g != w for g, w in zip(x.shape, shape)):
            raise InputError(src, key, f"expected shape {tuple('*' if w is None else w for w in shape)}, got "
                                       f"{x.shape}")
        if not np.isfinite(x).all():
            raise InputError(src, key, "contains NaN or infinite values")

    numeric("markers", (None, None, 3))
    T, M = a["markers"].shape[:2]
    names("marker_names", M)
    numeric("pose", (T, None))
    names("param_names", a["pose"].shape[1])
    names("labels", T)
    if any(not s for s in a["labels"].tolist()):
        raise InputError(src, "labels", "empty label")
    fps = a["fps"]
    if fps.shape != () or fps.dtype.kind not in "fiu" or not math.isfinite(float(fps)) or float(fps) <= 0:
        raise InputError(src, "fps", f"expected a positive number, got {fps!r}")
