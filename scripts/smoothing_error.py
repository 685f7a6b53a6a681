"""What the export's smoothing over time does to finished runs on data sets with ground truth: per run, iteration
and Gaussian σ (seconds), the mean / max marker error (mm), the mean per segment (walk, walk2jog, jog, balance)
and the markers' jitter (mean second difference, mm per frame²), as Markdown and JSON.

    python scripts/smoothing_error.py RUN [RUN ...] [--sigmas 0,0.01,0.015,0.02,0.025] [--iterations 0,last]
        [--out smoothing.json]

Reads RUN/metrics.json (its data set's groundtruth.npz, for scoring only) and RUN/iter<k>/poses.npz; smooths with
``torchtrack.motion.smoothing.smooth_poses`` as ``torchtrack track`` exports (configs/track.toml ``[export]
smooth_s``). σ = 0 is the run as tracked.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from torchtrack.core import atomic_write_json
from torchtrack.data import load_groundtruth
from torchtrack.export import load_run_poses, run_iterations, run_rig
from torchtrack.pipeline import smoothing_summary
from torchtrack.report.metrics import error_by_segment, per_frame_error_mm, summarize
from torchtrack.motion.smoothing import jitter_mm

SEGMENTS = ("walk", "walk2jog", "jog", "balance")


def score(run: Path, iteration: int, sigmas: list[float]) -> list[dict]:
    """One row per σ for ``run``'s ``iteration``."""
    doc = json.loads((run / "metrics.json").read_text())
    rig, _ = run_rig(run)
    data = load_run_poses(run, iteration, rig)
    gt = load_groundtruth(doc["dataset"])
    names = list(gt.marker_names)
    frames = data.frames
    gt_markers = gt.markers[frames][:, [names.index(n) for n in rig.marker_names]]
    labels = [gt.labels[t] for t in frames]
    first, stop = doc["iterations"][0].get("frames", [0, len(frames)]) if doc["iterations"] else (0, len(frames))
    rows = []
    for s in sigmas:
        if s > 0:
            r = smoothing_summary(rig, data.pose, data.fps, s, iteration, gt_markers, labels, first, stop)
        else:
            m = rig.markers(data.pose.float()).double()
            err = per_frame_error_mm(m, gt_markers)[first:stop]
            r = {"iteration": iteration, "sigma_s": 0.0, "frames": [first, stop], **summarize(err),
                 "by_segment": error_by_segment(err, labels[first:stop]),
                 "jitter_mm": {"tracked": jitter_mm(m[first:stop]), "smoothed": jitter_mm(m[first:stop])}}
        r.pop("per_frame_mm", None)
        rows.append({"run": str(run), **r})
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| run | iteration | σ (ms) | mean / max (mm) | jitter (mm/frame²) | " + " | ".join(SEGMENTS) + " |",
             "|---|---|---|---|---|" + "---|" * len(SEGMENTS)]
    for r in rows:
        seg = [f"{r['by_segment'][s]['mean_mm']:.2f}" if s in r["by_segment"] else "–" for s in SEGMENTS]
        lines.append(f"| {Path(r['run']).name} | {r['iteration']} | {1000 * r['sigma_s']:.0f} | "
                     f"{r['mean_mm']:.2f} / {r['max_mm']:.1f} | {r['jitter_mm']['smoothed']:.2f} | "
                     + " | ".join(seg) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--sigmas", default="0,0.01,0.015,0.02,0.025", help="comma-separated seconds (0 = as tracked)")
    ap.add_argument("--iterations", default="0,last", help="comma-separated iterations, or 'last'")
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args()
    sigmas = [float(x) for x in args.sigmas.split(",")]
    rows = []
    for run in tqdm(args.runs, desc="runs", unit="run"):
        ks = run_iterations(run)
        want = [ks[-1] if k == "last" else int(k) for k in args.iterations.split(",")]
        for k in dict.fromkeys(want):
            rows += score(run, k, sigmas)
    print(markdown(rows))
    if args.out:
        atomic_write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    np.set_printoptions(precision=3)
    raise SystemExit(main())
