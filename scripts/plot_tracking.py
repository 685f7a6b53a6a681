"""Figures of a tracking run: the per-frame HumanEva error (paper Fig. 11 style, segments shaded) and overlay
images of the estimated skeleton (green) against the ground truth (red) in all views.

    python scripts/plot_tracking.py error RUN DIR --out docs/figures/s4_error.png [--run2 RUN2 --label2 ...] [--iteration K]
        [--iteration2 K2] [--frames A:B]
    python scripts/plot_tracking.py overlay RUN DIR --frames 500,620 --out docs/figures/s4_overlay.png

``error`` draws RUN's iteration K and RUN2's iteration K2 (default K; RUN2 may be RUN itself, e.g. the initial step
against the last iteration), over frames A..B−1 only with ``--frames`` (the means in the legend are then those of
the window). The ground truth is used here for display only (the tracker never reads it). PNGs are written at a size that
keeps each file well under 1 MB (overlays are downscaled by ``--scale``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

SEGMENT_COLOURS = {"walk": "#d8e8f8", "walk2jog": "#f8e8c8", "jog": "#f8d8d8", "balance": "#e0f0d8"}
# marker pairs drawn as the skeleton (HumanEva's 15 markers)
BONES = [("pelvis", "thorax"), ("thorax", "head"), ("thorax", "lshoulder"), ("lshoulder", "lelbow"),
         ("lelbow", "lwrist"), ("thorax", "rshoulder"), ("rshoulder", "relbow"), ("relbow", "rwrist"),
         ("pelvis", "lhip"), ("lhip", "lknee"), ("lknee", "lankle"), ("pelvis", "rhip"),
         ("rhip", "rknee"), ("rknee", "rankle")]


def segments(labels: list[str]) -> list[tuple[str, int, int]]:
    """Runs of equal labels: (label, first frame, last frame + 1)."""
    out, start = [], 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            out.append((labels[start], start, t))
            start = t
    return out


def per_frame(run: Path, iteration: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """(frames, per-frame error mm, the iteration's entry) from RUN/metrics.json."""
    m = json.loads((run / "metrics.json").read_text())
    it = next((e for e in m["iterations"] if e["iteration"] == iteration), None)
    if it is None:
        raise SystemExit(f"{run}/metrics.json: no iteration {iteration}")
    a, b = it.get("frames", [0, len(it["per_frame_mm"])])
    return np.arange(a, b), np.asarray(it["per_frame_mm"]), it


def plot_error(args) -> dict:
    """Draw the figure; returns {label: (frames, error mm)} of the curves drawn (inside the window)."""
    from torchtrack.commands.track import parse_frames
    from torchtrack.data import load_groundtruth

    labels = load_groundtruth(args.dataset).labels
    lo, hi = parse_frames(args.frames, len(labels))
    whole = (lo, hi) == (0, len(labels))
    fig, ax = plt.subplots(figsize=(11, 3.6), dpi=100)
    for lab, a, b in segments(labels):
        a, b = max(a, lo), min(b, hi)
        if a >= b:
            continue
        ax.axvspan(a, b, color=SEGMENT_COLOURS.get(lab, "#eeeeee"), lw=0)
        ax.text((a + b) / 2, 0.02, lab, transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=8)
    it2 = args.iteration if args.iteration2 is None else args.iteration2
    runs = [(Path(args.run), args.label, args.iteration)]
    if args.run2:
        runs.append((Path(args.run2), args.label2, it2))
    drawn = {}
    for (run, label, k), col in zip(runs, ("C0", "C3")):
        f, e, it = per_frame(run, k)
        keep = (f >= lo) & (f < hi)
        f, e = f[keep], e[keep]
        if whole:
            stats = f"mean {it['mean_mm']:.1f} / σ {it['std_mm']:.1f} / max {it['max_mm']:.1f} mm"
        else:
            stats = f"frames {lo}–{hi - 1}: mean {e.mean():.1f} / max {e.max():.1f} mm" if len(e) else "no frames"
        ax.plot(f, e, color=col, lw=0.9, label=f"{label}: {stats}")
        drawn[label] = (f, e)
    if whole:
        ax.axhline(80, color="k", ls="--", lw=0.6)
        ax.axhline(250, color="k", ls=":", lw=0.6)
    ax.set_xlim(lo, hi)
    ax.set_xlabel("frame")
    ax.set_ylabel("HumanEva error (mm)")
    ax.set_title(args.title)
    ax.set_ylim(0, ax.get_ylim()[1] * 1.15)                # room for the legend above the curves
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    plt.close(fig)
    print(f"wrote {args.out}")
    return drawn


def plot_overlay(args) -> None:
    import torch

    from torchtrack.data import load_dataset, load_groundtruth
    from torchtrack.rig import Rig

    rig = Rig.load()
    ds = load_dataset(args.dataset, param_names=rig.param_names)
    gt = load_groundtruth(args.dataset)
    with np.load(Path(args.run) / "iter0" / "markers.npz") as z:
        est, names, frames = z["markers"], [str(n) for n in z["marker_names"]], z["frames"]
    gt_names = list(gt.marker_names)
    gt_m = gt.markers.numpy()[:, [gt_names.index(n) for n in names]]
    errs = None
    if (Path(args.run) / "metrics.json").is_file():
        f, e, _ = per_frame(Path(args.run))
        errs = dict(zip(f.tolist(), e.tolist()))
    want = [int(x) for x in args.frames.split(",")]
    C = len(ds.cameras)
    aspect = 1.25 if args.crop else 0.75                    # height / width of one panel
    fig, axes = plt.subplots(len(want), C, figsize=(C * 6.56 * args.scale, len(want) * 6.56 * aspect * args.scale),
                             dpi=100, squeeze=False)
    for row, t in enumerate(want):
        k = int(np.nonzero(frames == t)[0][0])
        imgs = ds.frames(t).numpy()
        uv_e = ds.cameras.project(torch.as_tensor(est[k], dtype=torch.float64)).numpy()      # (15, C, 2)
        uv_g = ds.cameras.project(torch.as_tensor(gt_m[t], dtype=torch.float64)).numpy()
        for c in range(C):
            ax = axes[row, c]
            ax.imshow(imgs[c])
            if args.crop:                       # window around both skeletons (display only)
                pts = np.concatenate([uv_e[:, c], uv_g[:, c]])
                lo, hi = pts.min(0) - args.crop, pts.max(0) + args.crop
                side = (hi - lo).max()
                mid = (lo + hi) / 2
                ax.set_xlim(mid[0] - side / 2 * 0.8, mid[0] + side / 2 * 0.8)
                ax.set_ylim(mid[1] + side / 2, mid[1] - side / 2)
            for uv, col in ((uv_g, "red"), (uv_e, "lime")):
                for a, b in BONES:
                    i, j = names.index(a), names.index(b)
                    ax.plot(uv[[i, j], c, 0], uv[[i, j], c, 1], color=col, lw=1.2)
            title = f"frame {t} {gt.labels[t]} C{c + 1}"
            if errs is not None and t in errs:
                title += f"  {errs[t]:.0f} mm"
            ax.set_title(title, fontsize=7)
            ax.set_axis_off()
    ds.close()
    fig.suptitle("estimate (green) vs ground truth (red)", fontsize=8)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("error", help="per-frame error curve with the segments shaded")
    e.add_argument("run")
    e.add_argument("dataset")
    e.add_argument("--out", required=True)
    e.add_argument("--label", default="run")
    e.add_argument("--run2")
    e.add_argument("--label2", default="run 2")
    e.add_argument("--title", default="S4-synth, initial step")
    e.add_argument("--iteration", type=int, default=0, help="which iteration of both runs to plot (0 = initial step)")
    e.add_argument("--iteration2", type=int, default=None, help="run 2's iteration instead (default: --iteration)")
    e.add_argument("--frames", default=None, metavar="A:B", help="only frames A..B-1 (default: all)")
    o = sub.add_parser("overlay", help="estimated vs true skeleton in all views at some frames")
    o.add_argument("run")
    o.add_argument("dataset")
    o.add_argument("--frames", required=True, help="comma-separated frame numbers")
    o.add_argument("--out", required=True)
    o.add_argument("--scale", type=float, default=0.5, help="figure size relative to the image size")
    o.add_argument("--crop", type=float, default=40.0,
                   help="crop each view to the skeletons plus this many pixels (0: whole image)")
    args = p.parse_args()
    from torchtrack.core import InputError

    try:
        plot_error(args) if args.cmd == "error" else plot_overlay(args)
    except InputError as e:                        # a bad --frames: one line, no traceback
        raise SystemExit(str(e)) from None


if __name__ == "__main__":
    main()
