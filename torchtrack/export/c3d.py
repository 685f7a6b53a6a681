"""C3D marker trajectories (the biomechanics lab format Vicon Nexus, Visual3D, Mokka and OpenSim read),
written with the ``c3d`` package: float point data, POINT:UNITS "mm", POINT:RATE = the run's frame rate,
POINT:LABELS the marker names, no analog channels.

Axes: z-up, C3D's usual lab convention; ``torchtrack.export.export_run`` writes the calibration's frame (a
calibration with another up axis turned z-up as the tracker turns it). POINT:X_SCREEN / Y_SCREEN = +X / +Z say
so to viewers, and MANUFACTURER:SOFTWARE names torchtrack with the frame and units.
"""

from __future__ import annotations

import io
import warnings

import numpy as np

from torchtrack.core import InputError


def c3d_bytes(names, X_mm, fps: float, first_frame: int = 1, note: str = "") -> bytes:
    """The C3D file of marker trajectories.

    Args:
        names: (N,) labels.  X_mm: (T, N, 3) positions in millimetres, z-up.  fps: the point rate.
        first_frame: the number of the first frame (C3D counts from 1).  note: stored in MANUFACTURER:SOFTWARE.
    Returns:
        the file's bytes.
    """
    try:
        import c3d
    except ImportError:
        raise InputError(None, "format", "the C3D export needs the `c3d` package (pip install c3d==0.6.0)") from None

    X = np.asarray(X_mm, dtype=np.float64)
    names = [str(n) for n in names]
    if X.ndim != 3 or X.shape[1:] != (len(names), 3) or X.shape[0] == 0:
        raise InputError(None, "X", f"expected shape (T ≥ 1, {len(names)}, 3), got {X.shape}")
    if not np.isfinite(X).all():
        raise InputError(None, "X", "contains NaN or infinite values")
    w = c3d.Writer(point_rate=float(fps), point_units="mm")
    w.set_point_labels(names)
    w.set_screen_axis("+X", "+Z")
    group = w.add_group(w.numeric_key_next, "MANUFACTURER", "the software that wrote the file")
    group.add_str("COMPANY", "company", "torchtrack")
    group.add_str("SOFTWARE", "software", ("torchtrack export " + note).strip())
    frame = np.zeros((len(names), 5))                     # x, y, z, residual (0: valid), camera mask
    no_analog = np.zeros((0, 0))
    for t in range(X.shape[0]):
        frame[:, :3] = X[t]
        w.add_frames((frame.copy(), no_analog))
    w.set_start_frame(int(first_frame))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No analog data")      # none is written, on purpose
        w.write(buf)
    return buf.getvalue()
