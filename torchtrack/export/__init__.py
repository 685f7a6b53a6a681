"""Exports of a tracking run for other tools: BVH (Blender), TRC (OpenSim, Pose2Sim), C3D (lab software) and
CSV (spreadsheets, pandas).

``export_run(RUN, fmt)`` reads ``RUN/iter<k>/poses.npz`` (the last iteration by default), poses the run's rig
(the data set's ``body.json`` where the run's metrics.json names a data set folder that has one, else the
bundled rig), maps everything into the calibration's frame with the run's ``world_from_internal`` and then into
the format's axis convention, and writes ``RUN/export/<run name>_iter<k>.<ext>`` atomically. With ``smooth_s``
> 0 the poses are first smoothed over time (``motion/smoothing.py``: a zero-phase Gaussian of that many seconds,
rotations as quaternions); ``track`` exports with configs/track.toml's ``[export] smooth_s``.

===========  =====================  =======  ==============================================================
format       what                   units    axes
===========  =====================  =======  ==============================================================
``bvh``      skeleton + rotations   metres   Y-up: (X, Y, Z) = (x, z, −y) of the calibration's z-up frame
``trc``      points                 metres   Y-up, as BVH (OpenSim: X forward, Y up, Z right)
``c3d``      points                 mm       z-up: the calibration's frame
``csv``      points + joint angles  m, rad   the calibration's frame as it is
===========  =====================  =======  ==============================================================

The points (``EXPORT_POINTS``) are the 15 HumanEva markers (``Rig.marker_names``: pelvis = root joint centre,
thorax = neck joint, head = head top) and six more joint centres and ends: chest (the spine joint),
head_centre, ltoes, rtoes, lfingers, rfingers.

Frames. The tracker works in a z-up frame; ``world_from_internal`` Q (3, 3) maps it to the calibration's
(X_cal = Q X_int; identity for a z-up calibration). A format with up axis u writes X_cal unchanged when the
calibration's up axis (Q e_z) already is u, and otherwise turns it by U_u · Qᵀ: back to the tracker's z-up
frame, then z-up → u (U_z = I, U_y = ``Y_UP_FROM_Z_UP``). For a z-up calibration that is simply U_u.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchtrack.core import InputError, atomic_write_bytes, read_json_object

FORMATS: tuple[str, ...] = ("bvh", "trc", "c3d", "csv")
# (x, y, z) z-up -> (x, z, -y) Y-up: up stays up, forward stays +X, the left axis +y becomes -Z (right = +Z)
Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# exported name -> rig point, after the 15 markers
EXTRA_POINTS: tuple[tuple[str, str], ...] = (("chest", "chest"), ("head_centre", "head"), ("ltoes", "ltoes"),
                                             ("rtoes", "rtoes"), ("lfingers", "lfingers"), ("rfingers", "rfingers"))
# the format's up axis (None: the calibration's frame as it is)
FORMAT_UP = {"bvh": "y", "trc": "y", "c3d": "z", "csv": None}
FORMAT_NOTES = {
    "bvh": "BVH, metres, Y-up: (x, z, -y) of a z-up calibration's frame (Blender's default import axes)",
    "trc": "TRC, metres, Y-up: (x, z, -y) of a z-up calibration's frame (OpenSim's convention)",
    "c3d": "C3D, millimetres, z-up (the calibration's frame)",
    "csv": "CSV, metres in the calibration's frame, joint angles in radians",
}
MARKER_TOLERANCE_M = 1e-3     # poses.npz's rig markers vs markers.npz: more says it is not the run's rig


@dataclass
class RunPoses:
    """One iteration of a run, read and checked by ``load_run_poses``.

    Attributes:
        path: the poses.npz.  iteration: k.  pose: (T, P) float64, the tracker's z-up frame.
        param_names: (P,).  fps: frame rate.  frames: (T,) 0-based frame numbers.
        world_from_internal: (3, 3) rotation, tracker frame -> calibration frame.
    """

    path: Path
    iteration: int
    pose: torch.Tensor
    param_names: tuple[str, ...]
    fps: float
    frames: np.ndarray
    world_from_internal: np.ndarray


def check_format(fmt) -> str:
    """The lower-cased format name; InputError for one not in ``FORMATS``."""
    f = str(fmt).strip().lower().lstrip(".") if isinstance(fmt, str) else None
    if f not in FORMATS:
        raise InputError(None, "format", f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    return f


def run_iterations(run_dir: str | Path) -> list[int]:
    """The iterations k of a run that have ``iter<k>/poses.npz``, ascending."""
    run = Path(run_dir)
    return sorted(int(p.name[4:]) for p in run.glob("iter*")
                  if p.name[4:].isdigit() and (p / "poses.npz").is_file())


def run_surface_offset(doc: dict, source: str) -> float:
    """The surface offset (m) a run tracked with, from its metrics.json document ``doc`` (``"surface"``, written by
    ``run_pipeline``; 0 for runs before it); an InputError naming ``source`` for a malformed one."""
    from torchtrack.rig.rig import is_surface_offset

    surface = doc.get("surface")
    if surface is None:
        return 0.0
    d = surface.get("offset_m") if isinstance(surface, dict) else None
    if not is_surface_offset(d):
        raise InputError(source, "surface.offset_m", f"expected metres in [-0.05, 0.1], got {d!r}")
    return float(d)


def run_rig(run_dir: str | Path):
    """(rig, description) of a run: ``Rig.load(<data set>/body.json)`` when ``RUN/metrics.json`` names a data set
    folder (``"dataset"``) that has one, else the bundled ``Rig.load()``, with the surface the run tracked with
    (``run_surface_offset``); the description says which and why."""
    from torchtrack.rig import Rig

    metrics = Path(run_dir) / "metrics.json"
    if not metrics.is_file():
        return Rig.load(), "bundled (the run has no metrics.json naming its data set)"
    doc = read_json_object(metrics, "a run's metrics (dataset, iterations)")
    offset = run_surface_offset(doc, str(metrics))
    ds = doc.get("dataset")
    if ds is None:
        rig, text = Rig.load(), "bundled (metrics.json names no data set)"
    elif not isinstance(ds, str) or not ds:
        raise InputError(str(metrics), "dataset", f"expected the data set's folder, got {ds!r}")
    elif (Path(ds) / "body.json").is_file():
        rig, text = Rig.load(Path(ds) / "body.json"), f"body {Path(ds) / 'body.json'}"
    elif not Path(ds).is_dir():
        rig, text = Rig.load(), f"bundled (the run's data set {ds} is not there)"
    else:
        rig, text = Rig.load(), f"bundled (the data set {ds} has no body.json)"
    if offset:
        rig, text = rig.with_surface_offset(offset), f"{text}, surface {1000 * offset:.1f} mm out"
    return rig, text


def load_run_poses(run_dir: str | Path, iteration: int | None = None, rig=None) -> RunPoses:
    """Read and check ``RUN/iter<k>/poses.npz`` (k: the last iteration by default). Every problem — no such run
    or iteration, a missing or malformed field, param_names other than ``rig``'s, NaN poses — is one InputError
    naming the file and the field."""
    run = Path(run_dir)
    if not run.is_dir():
        raise InputError(str(run), None, "not a folder (a run written by `torchtrack track`)")
    ks = run_iterations(run)
    if iteration is None:
        if not ks:
            raise InputError(str(run), None, "no iter<k>/poses.npz: not a tracking run")
        iteration = ks[-1]
    if isinstance(iteration, bool) or not isinstance(iteration, (int, np.integer)) or iteration < 0:
        raise InputError(str(run), "iteration", f"expected a non-negative integer, got {iteration!r}")
    k = int(iteration)
    path = run / f"iter{k}" / "poses.npz"
    if not path.is_file():
        raise InputError(str(path), "iteration", f"iteration {k} not found; the run has iterations {ks or 'none'}")
    src = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {key: np.asarray(z[key]) for key in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise InputError(src, None, f"not a poses file: {e}") from None
    for key in ("pose", "param_names", "fps"):
        if key not in arrays:
            raise InputError(src, key, "missing")
    pose = arrays["pose"]
    if pose.ndim != 2 or pose.shape[0] == 0 or not np.issubdtype(pose.dtype, np.number):
        raise InputError(src, "pose", f"expected a numeric (T ≥ 1, P) array, got shape {pose.shape}")
    names = tuple(str(n) for n in arrays["param_names"].reshape(-1))
    if len(names) != pose.shape[1]:
        raise InputError(src, "param_names", f"{len(names)} names for {pose.shape[1]} pose columns")
    if rig is not None and names != tuple(rig.param_names):
        diff = next((i for i, (a, b) in enumerate(zip(names, rig.param_names)) if a != b),
                    min(len(names), len(rig.param_names)))
        got = names[diff] if diff < len(names) else "(end)"
        want = rig.param_names[diff] if diff < len(rig.param_names) else "(end)"
        raise InputError(src, "param_names", f"do not match the rig's: entry {diff} is {got!r}, the rig's {want!r} "
                                             f"({len(names)} vs {len(rig.param_names)} names)")
    bad = ~np.isfinite(pose.astype(np.float64)).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise InputError(src, "pose", f"NaN or infinite values in {len(rows)} frame(s), first frame {int(rows[0])}")
    try:
        fps = float(arrays["fps"])
    except (TypeError, ValueError):
        fps = float("nan")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(src, "fps", f"expected a positive frame rate, got {arrays['fps']!r}")
    T = pose.shape[0]
    frames = arrays.get("frames", np.arange(T))
    if frames.shape != (T,) or not np.issubdtype(frames.dtype, np.integer) or (frames < 0).any():
        raise InputError(src, "frames", f"expected ({T},) non-negative frame numbers, got shape {frames.shape}")
    Q = arrays.get("world_from_internal", np.eye(3)).astype(np.float64)
    if Q.shape != (3, 3) or not np.isfinite(Q).all() or np.abs(Q.T @ Q - np.eye(3)).max() > 1e-6 \
            or np.linalg.det(Q) < 0:
        raise InputError(src, "world_from_internal", f"expected a (3, 3) rotation, got {Q.tolist()}")
    return RunPoses(path=path, iteration=k, pose=torch.as_tensor(pose, dtype=torch.float64), param_names=names,
                    fps=fps, frames=frames.astype(np.int64), world_from_internal=Q)


def check_markers(data: RunPoses, rig) -> None:
    """Raise an InputError when the iteration's markers.npz (the tracker's markers, calibration frame) differs by
    more than ``MARKER_TOLERANCE_M`` from ``rig``'s markers of the poses: then ``rig`` is not the body the run
    tracked with (e.g. the data set's body.json was fitted again since). Nothing to check without markers.npz."""
    path = data.path.with_name("markers.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            tracked, names = np.asarray(z["markers"], dtype=np.float64), [str(n) for n in z["marker_names"]]
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError):
        return
    if tracked.shape != (len(data.pose), len(rig.marker_names), 3) or names != list(rig.marker_names):
        return
    ours = rig.markers(data.pose).numpy() @ data.world_from_internal.T
    err = float(np.abs(ours - tracked).max())
    if not err <= MARKER_TOLERANCE_M:
        raise InputError(str(path), "markers", f"differ by up to {err * 1000:.0f} mm from the markers of this rig "
                                               f"at {data.path.name}'s poses: the rig is not the body the run "
                                               "tracked with (was the data set's body.json fitted again since?); "
                                               "pass the run's body (`torchtrack export --body BODY.json`)")


def output_from_internal(world_from_internal, up: str | None) -> np.ndarray:
    """(3, 3) rotation from the tracker's frame to a format's frame: the calibration's frame (``up`` None), or
    the calibration's frame with its up axis turned to ``up`` ("y" or "z"; module docstring)."""
    Q = np.asarray(world_from_internal, dtype=np.float64)
    if up is None:
        return Q
    e_up = {"y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}[up]
    if np.allclose(Q[:, 2], e_up, atol=1e-9):
        return Q                                                # the calibration already has that up axis
    U = Y_UP_FROM_Z_UP if up == "y" else np.eye(3)
    return (U @ Q.T) @ Q


def export_points(rig, pose) -> tuple[tuple[str, ...], torch.Tensor]:
    """(names (N,), X (T, N, 3) float64 in the tracker's frame) of the exported points: the 15 markers then
    ``EXTRA_POINTS``. pose: (T, P)."""
    pose = torch.as_tensor(pose, dtype=torch.float64)
    X = torch.cat([rig.markers(pose), rig.points(pose, [p for _, p in EXTRA_POINTS])], dim=-2)
    return tuple(rig.marker_names) + tuple(n for n, _ in EXTRA_POINTS), X


def default_export_path(run_dir: str | Path, fmt: str, iteration: int) -> Path:
    """``RUN/export/<run folder name>_iter<k>.<fmt>``."""
    run = Path(run_dir)
    return run / "export" / f"{run.resolve().name}_iter{iteration}.{fmt}"


def render(fmt: str, rig, data: RunPoses, filename: str) -> bytes:
    """The bytes of the export of ``data`` (posed with ``rig``) in ``fmt``; ``filename`` goes into the TRC."""
    from torchtrack.export.bvh import bvh_text
    from torchtrack.export.c3d import c3d_bytes
    from torchtrack.export.csv import csv_text
    from torchtrack.export.trc import trc_text

    A = output_from_internal(data.world_from_internal, FORMAT_UP[fmt])
    if fmt == "bvh":
        return bvh_text(rig, data.pose, data.fps, A).encode()
    names, X = export_points(rig, data.pose)
    X = X.numpy() @ A.T
    if fmt == "trc":
        return trc_text(names, X, data.fps, data.frames, units="m", filename=filename).encode()
    if fmt == "c3d":
        return c3d_bytes(names, X * 1000.0, data.fps, first_frame=int(data.frames[0]) + 1,
                         note="(mm, z-up: the calibration's frame)")
    angle = [i for i, n in enumerate(data.param_names) if n not in ("root_tx", "root_ty", "root_tz")]
    return csv_text(names, X, [data.param_names[i] for i in angle], data.pose[:, angle].numpy(), data.fps,
                    data.frames).encode()


def export_smoothing(track_cfg: dict, source: str = "configs/track.toml") -> float:
    """``[export] smooth_s`` of a parsed configs/track.toml (seconds, ≥ 0; 0 where the table is absent); an
    InputError naming ``source`` and the key for an unknown key or a bad value."""
    from torchtrack.core import known_keys

    sec = known_keys(track_cfg.get("export", {}), ("smooth_s",), source, "export")
    return check_smoothing(sec.get("smooth_s", 0.0), source, "export.smooth_s")


def check_smoothing(value, source: str | None, field: str) -> float:
    """``value`` as seconds of smoothing (a finite number ≥ 0), else an InputError naming ``source`` and ``field``."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and np.isfinite(value) and value >= 0
    if not ok:
        raise InputError(source, field, f"expected seconds >= 0 (0 = no smoothing), got {value!r}")
    return float(value)


def smoothed(data: RunPoses, rig, smooth_s: float) -> RunPoses:
    """``data`` with its poses smoothed over time by a Gaussian of ``smooth_s`` seconds (checked by
    ``check_smoothing``; ``motion.smoothing.smooth_poses``, within ``rig``'s joint limits); ``data`` itself for 0."""
    from dataclasses import replace

    from torchtrack.motion.smoothing import smooth_poses
    from torchtrack.rig import PARAM_NAMES

    if smooth_s == 0:
        return data
    if tuple(data.param_names) != tuple(PARAM_NAMES):
        raise InputError(str(data.path), "param_names", "smoothing needs the bundled rig's pose parameters "
                                                        "(motion/rotations.py); export with smoothing 0")
    return replace(data, pose=smooth_poses(data.pose, data.fps, smooth_s, rig.lower, rig.upper))


def export_run(run_dir: str | Path, fmt: str, iteration: int | None = None, rig=None,
               out: str | Path | None = None, smooth_s: float = 0.0) -> Path:
    """Export one iteration of a tracking run.

    Args:
        run_dir: the run folder (``RUN/iter<k>/poses.npz``, ``RUN/metrics.json``).
        fmt: one of ``FORMATS``.
        iteration: k (default: the last one with poses.npz).
        rig: the run's ``Rig`` (default ``run_rig(run_dir)``); checked against the iteration's markers.npz.
        out: the file to write, or a folder for the default name (default ``default_export_path``).
        smooth_s: Gaussian σ over time (seconds) of the exported poses (``smoothed``; 0 = as tracked;
            ``track`` passes configs/track.toml's ``[export] smooth_s``).
    Returns:
        the path written (atomically: a temporary file renamed).
    Raises:
        InputError naming the file and field for every bad input (``load_run_poses``, ``check_markers``,
        unknown format, a negative ``smooth_s``).
    """
    fmt = check_format(fmt)
    smooth_s = check_smoothing(smooth_s, None, "smooth_s")
    if rig is None:
        rig, _ = run_rig(run_dir)
    data = load_run_poses(run_dir, iteration, rig)
    check_markers(data, rig)
    data = smoothed(data, rig, smooth_s)
    path = default_export_path(run_dir, fmt, data.iteration)
    if out is not None:
        path = Path(out) / path.name if Path(out).is_dir() else Path(out)
    return atomic_write_bytes(path, render(fmt, rig, data, path.name))


__all__ = ["FORMATS", "FORMAT_NOTES", "FORMAT_UP", "EXTRA_POINTS", "Y_UP_FROM_Z_UP", "RunPoses", "check_format",
           "run_iterations", "run_rig", "load_run_poses", "check_markers", "output_from_internal", "export_points",
           "default_export_path", "render", "export_run", "export_smoothing", "check_smoothing", "smoothed"]
