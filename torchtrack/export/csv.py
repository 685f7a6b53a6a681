"""CSV of a run: one header row, then one row per frame::

    frame,time,pelvis_x,pelvis_y,pelvis_z,...,root_rz,root_ry,root_rx,chest_z,...,left_elbow

``frame`` is the run's 0-based frame number, ``time`` = frame / fps in seconds, the point coordinates are in
metres in the calibration's frame (``world_from_internal`` applied), and the joint angles are the pose
vector's rotation entries (``Rig.param_names`` without root_tx/ty/tz) in radians: root_rz/ry/rx the root's
orientation in the tracker's z-up frame (R_root = Rz·Ry·Rx), then per spherical joint z, x, y in its
DeepMimic link frame (R = Rz·Rx·Ry) and one angle per knee and elbow.
"""

from __future__ import annotations

import numpy as np

from torchtrack.core import InputError


def csv_text(point_names, X, angle_names, angles, fps: float, frames=None) -> str:
    """The CSV text.

    Args:
        point_names: (N,).  X: (T, N, 3) metres.  angle_names: (A,).  angles: (T, A) radians.  fps: frame rate.
        frames: (T,) 0-based frame numbers (default 0..T−1).
    Returns:
        the text, comma-separated, "\\n" line ends.
    """
    X = np.asarray(X, dtype=np.float64)
    angles = np.asarray(angles, dtype=np.float64)
    T = X.shape[0]
    if X.ndim != 3 or X.shape[1:] != (len(point_names), 3):
        raise InputError(None, "X", f"expected shape (T, {len(point_names)}, 3), got {X.shape}")
    if angles.shape != (T, len(angle_names)):
        raise InputError(None, "angles", f"expected shape ({T}, {len(angle_names)}), got {angles.shape}")
    frames = np.arange(T) if frames is None else np.asarray(frames, dtype=np.int64)
    header = ["frame", "time"] + [f"{n}_{a}" for n in point_names for a in "xyz"] + [str(n) for n in angle_names]
    if any("," in h or '"' in h for h in header):
        raise InputError(None, "names", "column names must not contain commas or quotes")
    fmt = ",".join(["%.6f"] * (3 * len(point_names)) + ["%.8f"] * len(angle_names))
    rows = [",".join(header)]
    for f, x, a in zip(frames, X.reshape(T, -1), angles):
        rows.append(f"{int(f)},{f / fps:.6f}," + fmt % (tuple(x) + tuple(a)))
    return "\n".join(rows) + "\n"
