"""Mean 3D error (mm) of a run's tracked joints against a proxy reference of the demo recording
(``scripts/proxy_reference.py``): the 12 limb joints, on the frames the reference marks reliable.

    python scripts/recording_error.py RUN/iter0 ref/ref3d.npz [--out error.json]

Prints the mean over frames 0–99 and 10–99, per joint and per block of 10 frames; writes them as JSON with --out.
A diagnostic: the tracker never reads the reference.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def recording_error(markers_npz: Path, reference_npz: Path) -> dict:
    """Per-frame and summary errors (mm) of ``markers.npz`` (T, 15, 3) against ``ref3d.npz`` (markers (T, 12, 3))."""
    ref = np.load(reference_npz, allow_pickle=True)
    names = [str(n) for n in ref["marker_names"]]
    R = ref["markers"]
    reliable = ref["markers_reliable"] if "markers_reliable" in ref else np.ones(R.shape[:2], dtype=bool)
    with np.load(markers_npz) as m:
        got = [str(n) for n in m["marker_names"]]
        X = m["markers"][:, [got.index(n) for n in names]]
    T = min(len(X), len(R))
    d = np.linalg.norm(X[:T] - R[:T], axis=-1) * 1000
    d = np.where(reliable[:T], d, np.nan)
    return {"mean_mm": float(np.nanmean(d)), "mean_mm_from_10": float(np.nanmean(d[10:])),
            "per_joint_mm": {n: float(np.nanmean(d[:, j])) for j, n in enumerate(names)},
            "per_10_frames_mm": [float(np.nanmean(d[i:i + 10])) for i in range(0, T, 10)],
            "per_frame_mm": [float(v) for v in np.nanmean(d, axis=1)]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("iteration", type=Path, help="a run's iteration folder (with markers.npz)")
    ap.add_argument("reference", type=Path, help="ref3d.npz of scripts/proxy_reference.py")
    ap.add_argument("--out", type=Path, default=None, help="JSON file to write")
    args = ap.parse_args()
    doc = recording_error(args.iteration / "markers.npz", args.reference)
    print(f"mean {doc['mean_mm']:.1f} mm (frames 10+: {doc['mean_mm_from_10']:.1f} mm)")
    print("per joint: " + ", ".join(f"{k} {v:.0f}" for k, v in doc["per_joint_mm"].items()))
    print("per 10 frames: " + ", ".join(f"{v:.0f}" for v in doc["per_10_frames_mm"]))
    if args.out is not None:
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
