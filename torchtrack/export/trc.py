"""TRC (track row column) marker trajectories, the layout OpenSim and Pose2Sim read and write::

    PathFileType  4  (X/Y/Z)  <file>.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    60  60  100  21  m  60  1  100
    Frame#  Time  pelvis      thorax      ...
                  X1  Y1  Z1  X2  Y2  Z2  ...
    1  0.000000  x  y  z  x  y  z  ...

tab-separated, no blank line before the data (Pose2Sim's layout; OpenSim skips one where there is), frame
numbers from 1, time = frame / rate. ``torchtrack.export.export_run`` writes metres in a Y-up frame —
OpenSim's convention (X forward, Y up, Z right for a subject facing +X): the calibration's z-up frame turned
(X, Y, Z) = (x, z, −y). The format has no place for a comment (OpenSim requires exactly the eight header keys
above, and other readers exactly four fields on the first line), so the axes are stated here and by the
``torchtrack export`` command, not in the file.
"""

from __future__ import annotations

import numpy as np

from torchtrack.core import InputError


def _num(v: float) -> str:
    return f"{float(v):.10g}"


def trc_text(names, X, fps: float, frames=None, units: str = "m", filename: str = "markers.trc") -> str:
    """The TRC file of marker trajectories.

    Args:
        names: (N,) marker names.  X: (T, N, 3) positions in the file's frame and ``units`` ("m" or "mm").
        fps: frame rate.  frames: (T,) 0-based frame numbers (default 0..T−1); Frame# = frame + 1, Time =
            frame / fps.  filename: the name on the first line.
    Returns:
        the text (lines end in "\\n").
    """
    X = np.asarray(X, dtype=np.float64)
    names = [str(n) for n in names]
    if X.ndim != 3 or X.shape[1:] != (len(names), 3):
        raise InputError(None, "X", f"expected shape (T, {len(names)}, 3), got {X.shape}")
    if units not in ("m", "mm"):
        raise InputError(None, "units", f"expected 'm' or 'mm', got {units!r}")
    if any(not n or any(c.isspace() for c in n) for n in names):
        raise InputError(None, "names", "marker names must be non-empty and without white space")
    T, N = X.shape[:2]
    frames = np.arange(T) if frames is None else np.asarray(frames, dtype=np.int64)
    if frames.shape != (T,):
        raise InputError(None, "frames", f"expected shape ({T},), got {frames.shape}")
    decimals = 6 if units == "m" else 3                       # 1 µm either way
    start = int(frames[0]) + 1 if T else 1
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{filename}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        "\t".join([_num(fps), _num(fps), str(T), str(N), units, _num(fps), str(start), str(T)]),
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t\t",
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(N)),
    ]
    fmt = "\t".join([f"%.{decimals}f"] * (3 * N))
    flat = X.reshape(T, 3 * N)
    flat = np.where(np.abs(flat) < 0.5 * 10.0 ** -decimals, 0.0, flat)
    for f, row in zip(frames, flat):
        lines.append(f"{int(f) + 1}\t{f / fps:.6f}\t" + fmt % tuple(row))
    return "\n".join(lines) + "\n"
