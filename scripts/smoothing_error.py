"""What the export's smoothing over time does to finished runs: per run, iteration and Gaussian σ (seconds), the
markers' jitter (mean second difference, mm per frame²) and, on data sets with ground truth, the mean / max marker
error (mm) and the mean per segment (walk, walk2jog, jog, balance), as Markdown and JSON; optionally a figure of
some markers' height over time, as tracked and smoothed (and the truth where there is one).

    python scripts/smoothing_error.py RUN [RUN ...] [--sigmas 0,0.01,0.015,0.02,0.025] [--iterations 0,last]
        [--out smoothing.json] [--figure fig.png --figure-sigma 0.015 --markers lankle,rankle --frames A:B]

Reads RUN/metrics.json (its data set's groundtruth.npz where there is one, for scoring only) and
RUN/iter<k>/poses.npz; smooths with ``torchtrack.motion.smoothing.smooth_poses`` as ``torchtrack track`` exports
(configs/track.toml ``[export] smooth_s``). σ = 0 is the run as tracked. The figure shows the first run's last
listed iteration.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from torchtrack.core import atomic_write_json
from torchtrack.data import GROUNDTRUTH_FILE, load_groundtruth
from torchtrack.export import load_run_poses, run_iterations, run_rig
from torchtrack.pipeline import smoothing_summary

SEGMENTS = ("walk", "walk2jog", "jog", "balance")


def load(run: Path, iteration: int):
    """(rig, RunPoses, ground-truth markers (T, 15, 3) or None, labels or None, first, stop) of a run's iteration."""
    doc = json.loads((run / "metrics.json").read_text())
    rig, _ = run_rig(run)
    data = load_run_poses(run, iteration, rig)
    frames = data.frames
    gt_markers, labels = None, None
    if (Path(doc["dataset"]) / GROUNDTRUTH_FILE).is_file():
        gt = load_groundtruth(doc["dataset"])
        names = list(gt.marker_names)
        gt_markers = gt.markers[frames][:, [names.index(n) for n in rig.marker_names]]
        labels = [gt.labels[t] for t in frames]
    first, stop = doc["iterations"][0].get("frames", [0, len(frames)]) if doc["iterations"] else (0, len(frames))
    return rig, data, gt_markers, labels, first, stop


def score(run: Path, iteration: int, sigmas: list[float]) -> list[dict]:
    """One row per σ for ``run``'s ``iteration``."""
    rig, data, gt_markers, labels, first, stop = load(run, iteration)
    rows = []
    for s in sigmas:                       # σ = 0: smooth_poses returns the poses as tracked
        r = smoothing_summary(rig, data.pose, data.fps, s, iteration, gt_markers, labels, first, stop)
        r.pop("per_frame_mm", None)
        rows.append({"run": str(run), **r})
    return rows


def figure(run: Path, iteration: int, sigma: float, markers: list[str], frames: tuple[int, int] | None,
           path: Path) -> Path:
    """Each marker's height (the tracker's up axis) over time, as tracked, smoothed by ``sigma`` s and true."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchtrack.core import atomic_write_bytes
    from torchtrack.motion.smoothing import smooth_poses

    rig, data, gt_markers, _, _, _ = load(run, iteration)
    smooth = smooth_poses(data.pose, data.fps, sigma, rig.lower, rig.upper)
    raw_m, smooth_m = rig.markers(data.pose.float()), rig.markers(smooth.float())
    a, b = frames or (0, len(data.frames))
    t = data.frames[a:b]
    fig, axes = plt.subplots(len(markers), 1, figsize=(9, 2.2 * len(markers)), sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], markers):
        j = list(rig.marker_names).index(name)
        if gt_markers is not None:
            ax.plot(t, 1000 * gt_markers[a:b, j, 2].numpy(), color="0.6", lw=2.5, label="truth")
        ax.plot(t, 1000 * raw_m[a:b, j, 2].numpy(), color="tab:red", lw=0.9, label="as tracked")
        ax.plot(t, 1000 * smooth_m[a:b, j, 2].numpy(), color="tab:blue", lw=1.2,
                label=f"smoothed, σ = {1000 * sigma:.0f} ms")
        ax.set_ylabel(f"{name} height (mm)")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel(f"frame ({data.fps:g} fps)")
    axes[0, 0].set_title(f"{run.name}, iteration {iteration}")
    fig.tight_layout()
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def markdown(rows: list[dict]) -> str:
    lines = ["| run | iteration | σ (ms) | mean / max (mm) | jitter (mm/frame²) | " + " | ".join(SEGMENTS) + " |",
             "|---|---|---|---|---|" + "---|" * len(SEGMENTS)]
    for r in rows:
        by = r.get("by_segment", {})
        seg = [f"{by[s]['mean_mm']:.2f}" if s in by else "–" for s in SEGMENTS]
        err = f"{r['mean_mm']:.2f} / {r['max_mm']:.1f}" if "mean_mm" in r else "–"
        lines.append(f"| {Path(r['run']).name} | {r['iteration']} | {1000 * r['sigma_s']:.0f} | {err} | "
                     f"{r['jitter_mm']['smoothed']:.2f} | " + " | ".join(seg) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--sigmas", default="0,0.01,0.015,0.02,0.025", help="comma-separated seconds (0 = as tracked)")
    ap.add_argument("--iterations", default="0,last", help="comma-separated iterations, or 'last'")
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON")
    ap.add_argument("--figure", type=Path, default=None, help="PNG: markers' height over time (the first run)")
    ap.add_argument("--figure-sigma", type=float, default=0.015, help="the figure's σ (s)")
    ap.add_argument("--markers", default="lankle,rankle", help="the figure's markers (Rig.marker_names)")
    ap.add_argument("--frames", default=None, help="the figure's frames A:B (default all)")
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
    if args.figure:
        span = tuple(int(x) for x in args.frames.split(":")) if args.frames else None
        last = args.iterations.split(",")[-1]
        k = run_iterations(args.runs[0])[-1] if last == "last" else int(last)
        path = figure(args.runs[0], k, args.figure_sigma, args.markers.split(","), span, args.figure)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    np.set_printoptions(precision=3)
    raise SystemExit(main())
