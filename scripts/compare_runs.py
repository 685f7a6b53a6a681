#!/usr/bin/env python3
"""Compare two runs of one S4-synth data set, without and with the class-agnostic pose prior, per segment and per
kind of frame, as JSON (and one Markdown table row per iteration on stdout).

    .venv/bin/python scripts/compare_runs.py OFF_RUN ON_RUN [--iterations 0,3] --out cmp.json

OFF_RUN and ON_RUN are ``torchtrack track DATA --out RUN`` runs of the same data set, OFF_RUN with ``--set
priors.pose_model.enabled=false`` (ON_RUN: the default, the prior on). For each iteration k both runs hold, the
figures are:

- the whole sequence's mean / σ / max and each segment's mean (``metrics.json``, mm);
- the kinds of frame: those where ON_RUN's pose prior acted ("prior-free frames" that passed its gate: no template
  prior active, and the gate of ``torchtrack.tracking.confidence.LowConfidenceGate`` open: it is replayed on
  ON_RUN's per-frame confidence, as ``torchtrack.pipeline.track_pass`` ran it), the other prior-free frames, and
  the frames where template priors act (from ``iter<k>/poses.npz``'s ``prior_count``); for each, the two runs'
  mean error on those frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from torchtrack.core import InputError, atomic_write_json
from torchtrack.report.table import load_metrics
from torchtrack.tracking.confidence import gate_open_frames


def _iteration(metrics: dict, k: int, run: Path) -> dict:
    for it in metrics["iterations"]:
        if int(it["iteration"]) == k:
            return it
    sys.exit(f"{run}/metrics.json: no iteration {k}")


def compare(off: Path, on: Path, m_off: dict, m_on: dict, k: int) -> dict:
    """Iteration k of the runs OFF and ON, whose metrics.json documents are ``m_off`` and ``m_on``."""
    it_off, it_on = _iteration(m_off, k, off), _iteration(m_on, k, on)
    e_off, e_on = np.asarray(it_off["per_frame_mm"]), np.asarray(it_on["per_frame_mm"])
    if e_off.shape != e_on.shape:
        sys.exit(f"{off} and {on} cover different frames ({len(e_off)} against {len(e_on)})")
    sec = m_on["config"]["priors"].get("pose_model", {})
    if not sec.get("enabled", False):
        sys.exit(f"{on}/metrics.json: priors.pose_model.enabled is false: ON_RUN is not a run with the pose prior")
    gate, gate_frames = float(sec.get("gate", 0.0)), int(sec.get("gate_frames", 0))
    conf = next((c for c in m_on["confidence"] if int(c["iteration"]) == k), None)
    if conf is None:
        sys.exit(f"{on}/metrics.json: no confidence of iteration {k}")
    with np.load(on / f"iter{k}" / "poses.npz") as z:
        count = np.asarray(z["prior_count"]) if "prior_count" in z else np.zeros(len(e_on), dtype=np.int64)
    acted = gate_open_frames(np.asarray(conf["per_frame"]), gate, gate_frames) & (count == 0)
    kinds = {"pose prior acted": acted, "other prior-free frames": (count == 0) & ~acted,
             "template-prior frames": count > 0}

    def stats(e):
        return {"mean_mm": float(e.mean()), "std_mm": float(e.std()), "max_mm": float(e.max())}

    out = {"iteration": k, "off": stats(e_off), "on": stats(e_on), "segments": {}, "kinds": {}}
    for seg in it_off.get("by_segment", {}):
        out["segments"][seg] = {"off": it_off["by_segment"][seg]["mean_mm"], "on": it_on["by_segment"][seg]["mean_mm"]}
    for name, mask in kinds.items():
        n = int(mask.sum())
        out["kinds"][name] = {"frames": n, "share": n / len(mask),
                              "off_mm": float(e_off[mask].mean()) if n else None,
                              "on_mm": float(e_on[mask].mean()) if n else None}
    return out


def row(name: str, c: dict) -> str:
    f = lambda s: f"{s['mean_mm']:.1f} / {s['std_mm']:.1f} / {s['max_mm']:.1f}"   # noqa: E731
    g = lambda a, b: "–" if a is None else f"{a:.1f} → {b:.1f}"                      # noqa: E731
    segs = " | ".join(g(v["off"], v["on"]) for v in c["segments"].values())
    kinds = " | ".join(f"{v['frames']} ({100 * v['share']:.0f} %): {g(v['off_mm'], v['on_mm'])}"
                       for v in c["kinds"].values())
    return f"| {name}, iter {c['iteration']} | {f(c['off'])} | {f(c['on'])} | {segs} | {kinds} |"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("off", type=Path, help="run without the pose prior")
    ap.add_argument("on", type=Path, help="run with the pose prior (the default)")
    ap.add_argument("--iterations", default=None, help="comma-separated iterations (default: all both runs hold)")
    ap.add_argument("--name", default=None, help="row label (default: ON_RUN's folder name)")
    ap.add_argument("--out", type=Path, required=True, help="JSON file")
    args = ap.parse_args()
    try:
        m_off, m_on = load_metrics(args.off), load_metrics(args.on)
    except InputError as e:
        sys.exit(str(e))
    if args.iterations:
        ks = [int(x) for x in args.iterations.split(",")]
    else:
        ks = sorted({int(it["iteration"]) for it in m_off["iterations"]}
                    & {int(it["iteration"]) for it in m_on["iterations"]})
    result = {"off": str(args.off), "on": str(args.on),
              "iterations": [compare(args.off, args.on, m_off, m_on, k) for k in ks]}
    atomic_write_json(args.out, result)
    for c in result["iterations"]:
        print(row(args.name or args.on.name, c))
    return 0


if __name__ == "__main__":
    sys.exit(main())
