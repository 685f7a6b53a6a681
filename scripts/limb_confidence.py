#!/usr/bin/env python3
"""Does a limb's own confidence tell where that limb is lost? Per limb and frame of one run of an S4-synth data set:
the limb confidence c_j(t) of ``torchtrack.tracking.confidence.limb_confidence`` (from the images alone) against
the error of the limb's markers (from the ground truth), and, for the pose prior's gates, how often a gate open
on a limb finds it lost.

    .venv/bin/python scripts/limb_confidence.py RUN [--iteration 0] [--data DATA] --out fig.png --json out.json

RUN is a ``torchtrack track DATA --out RUN`` run (DATA from its metrics.json unless ``--data``). For each limb and
each threshold in ``--thresholds``, the JSON holds the limb-frames below it, the share of those where the limb's
markers are off by more than ``--lost-mm`` (precision), and the share of such lost limb-frames it finds (recall);
and, for comparison, the same for the body's confidence c(t) below ``--body-gate`` (the pose prior's gate,
``[pose_model] gate``), which opens on every limb at once.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchtrack.core import atomic_write_json  # noqa: E402
from torchtrack.data import load_groundtruth  # noqa: E402
from torchtrack.motion.posemodel import joint_indices  # noqa: E402
from torchtrack.pipeline import limb_groups, pose_model_limbs  # noqa: E402
from torchtrack.rig import Rig  # noqa: E402
from torchtrack.tracking.confidence import (REFERENCE_FRAMES, confidence_at, limb_confidence,  # noqa: E402
                                            reference_agreement)

LIMB_NAMES = {"hip": "leg", "shoulder": "arm", "chest": "upper body", "neck": "head"}
SEGMENT_COLOURS = {"walk": "C0", "walk2jog": "C2", "jog": "C1", "balance": "C3"}


def gate_stats(low: np.ndarray, lost: np.ndarray) -> dict:
    """low, lost: (N,) bool over limb-frames."""
    n = int(low.sum())
    return {"below": n, "lost_among_below": float((low & lost).sum() / n) if n else None,
            "lost_found": float((low & lost).sum() / lost.sum()) if lost.any() else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--iteration", type=int, default=0)
    ap.add_argument("--data", type=Path, default=None, help="the data set (default: the one metrics.json names)")
    ap.add_argument("--thresholds", default="0.8,0.9,0.95", help="limb-confidence thresholds to report")
    ap.add_argument("--body-gate", type=float, default=0.95, help="the body-confidence gate to compare with")
    ap.add_argument("--lost-mm", type=float, default=60.0, help="a limb is lost where its markers' mean error exceeds this")
    ap.add_argument("--title", default=None, help="figure title (default: RUN's folder name and the iteration)")
    ap.add_argument("--out", type=Path, required=True, help="figure (PNG)")
    ap.add_argument("--json", type=Path, required=True, help="figures (JSON)")
    args = ap.parse_args()

    it_dir = args.run / f"iter{args.iteration}"
    for f in ("agreement.npz", "markers.npz"):
        if not (it_dir / f).is_file():
            sys.exit(f"{it_dir / f}: not found (a run of torchtrack track, iteration {args.iteration})")
    data = args.data or Path(json.loads((args.run / "metrics.json").read_text())["dataset"])
    gt = load_groundtruth(data)
    rig = Rig.load()
    with np.load(it_dir / "agreement.npz") as z:
        agree, pixels, names = z["agreement"], z["pixels"], [str(x) for x in z["link_names"]]
    with np.load(it_dir / "markers.npz") as z:
        markers = z["markers"]
    idx = joint_indices()
    limbs = pose_model_limbs(rig, names, idx)
    members, limb_markers = limb_groups(rig, limbs, idx)
    ref = reference_agreement(agree[:REFERENCE_FRAMES + 1])
    c_joint = limb_confidence(agree, ref, pixels[0], limbs)                          # (T, J)
    c_body = confidence_at(agree, ref, pixels[0])                                    # (T,)
    err = np.linalg.norm(markers - np.asarray(gt.markers), axis=-1) * 1000.0        # (T, M)
    labels = np.asarray([str(x) for x in gt.labels])
    past = np.arange(len(err)) > REFERENCE_FRAMES
    thresholds = [float(x) for x in args.thresholds.split(",")]

    order = sorted(range(len(members)), key=lambda g: rig.param_names[int(idx[members[g]][0])])
    fig, axes = plt.subplots(2, (len(order) + 1) // 2, figsize=(4 * ((len(order) + 1) // 2), 7), dpi=100,
                             squeeze=False)
    out = {"run": str(args.run), "iteration": args.iteration, "data": str(data), "lost_mm": args.lost_mm,
           "body_gate": args.body_gate, "limbs": {}}
    for ax, g in zip(axes.ravel(), order):
        top = rig.param_names[int(idx[members[g]][0])].rsplit("_", 1)[0]             # e.g. left_hip
        side, _, joint = top.rpartition("_")
        name = f"{side} {LIMB_NAMES.get(joint, joint)}".strip()
        c = c_joint[past][:, np.flatnonzero(members[g])[0]]
        e = err[past][:, limb_markers[g]].mean(1)
        lost = e > args.lost_mm
        out["limbs"][name] = {
            "markers": [rig.marker_names[m] for m in np.flatnonzero(limb_markers[g])],
            "lost_frames": int(lost.sum()), "correlation": float(np.corrcoef(c, e)[0, 1]) if c.std() > 0 else None,
            "limb_gate": {f"{t:g}": gate_stats(c < t, lost) for t in thresholds},
            "body_gate": gate_stats(c_body[past] < args.body_gate, lost)}
        for lab, col in SEGMENT_COLOURS.items():
            m = labels[past] == lab
            ax.scatter(c[m], e[m], s=3, color=col, alpha=0.5, label=lab, rasterized=True)
        for t in thresholds:
            ax.axvline(t, color="k", lw=0.5, ls=":")
        ax.axhline(args.lost_mm, color="k", lw=0.5, ls="--")
        ax.set_title(f"{name} (r = {out['limbs'][name]['correlation']:.2f})", fontsize=9)
        ax.set_xlabel("limb confidence")
        ax.set_ylabel("limb marker error (mm)")
    for ax in axes.ravel()[len(order):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7, markerscale=3)
    title = args.title or f"{args.run.name}, iteration {args.iteration}"
    fig.suptitle(f"{title}: limb confidence against limb error", fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.stem + ".tmp" + args.out.suffix)
    fig.savefig(tmp)
    tmp.replace(args.out)
    atomic_write_json(args.json, out)
    for name, v in out["limbs"].items():
        cells = "  ".join(f"<{t}: {s['below']} ({s['lost_among_below'] or 0:.0%} lost)" for t, s in v["limb_gate"].items())
        b = v["body_gate"]
        print(f"{name:15s} lost {v['lost_frames']:4d}  {cells}  body<{args.body_gate:g}: {b['below']} "
              f"({b['lost_among_below'] or 0:.0%} lost)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
