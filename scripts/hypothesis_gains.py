#!/usr/bin/env python3
"""Do the leg hypotheses that the tracker keeps make the track better? Per run: on every leg-hypothesis frame
where a hypothesis was kept, its relative gain in region energy (``hypotheses/gain`` in the run's TensorBoard
log) and the change of the error it brought, the mean error of that frame and the AFTER − 1 frames after it
minus the error of the frame before; grouped by gain, over all hypotheses and per hypothesis (the run's
``[tracker] leg_hypotheses``), as JSON and as a Markdown table on stdout.

    .venv/bin/python scripts/hypothesis_gains.py RUN [RUN ...] --out gains.json [--after 5] [--bins 0,0.5,1,2,5]

RUN is ``torchtrack track DATA --out RUN`` (TensorBoard on, the default) on a data set with ground truth
(``torchtrack synth``); the initial step (iteration 0) is read. Gains are in percent of the tracked pose's energy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from torchtrack.core import InputError, atomic_write_json
from torchtrack.report.table import load_metrics


def hypothesis_frames(run: Path) -> dict:
    """{frame: (gain in percent, kept index)} of RUN's initial step, from RUN/tb/iter0."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = run / "tb" / "iter0"
    if not tb.is_dir():
        raise InputError(tb, "tb", "missing: track the run with TensorBoard on (without --no-tb)")
    events = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    events.Reload()
    if "hypotheses/gain" not in events.Tags()["scalars"]:
        raise InputError(tb, "hypotheses/gain", "no leg-hypothesis frames logged (leg_hypothesis_every = 0?)")
    kept = {e.step: int(round(e.value)) for e in events.Scalars("hypotheses/kept")}
    return {e.step: (100.0 * e.value, kept[e.step]) for e in events.Scalars("hypotheses/gain")}


def gain_table(frames: dict, error_mm: np.ndarray, after: int, bins: list[float], kind: int | None = None
               ) -> list[dict]:
    """Per gain bin [lo, hi) (percent), over the frames t where a hypothesis (with ``kind``: that index) was kept:
    their count, the mean of Δ(t) = mean(error[t : t + after]) − error[t − 1] (mm), and how many had Δ > 20 and
    Δ < −20 mm."""
    edges = [*bins, np.inf]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        d = np.array([error_mm[t:t + after].mean() - error_mm[t - 1] for t, (g, k) in sorted(frames.items())
                      if k >= 0 and (kind is None or k == kind) and 0 < t < len(error_mm) and lo <= g < hi])
        rows.append({"gain_lo": lo, "gain_hi": None if np.isinf(hi) else hi, "kept": int(d.size),
                     "mean_change_mm": float(d.mean()) if d.size else None,
                     "worse_20mm": int((d > 20).sum()), "better_20mm": int((d < -20).sum())})
    return rows


def run_figures(run: Path, after: int, bins: list[float]) -> dict:
    doc = load_metrics(run)
    rows = {r["iteration"]: r for r in doc["iterations"]}
    if 0 not in rows or "per_frame_mm" not in rows[0]:
        raise InputError(run / "metrics.json", "iterations", "no scored initial step (iteration 0)")
    frames = hypothesis_frames(run)
    error = np.asarray(rows[0]["per_frame_mm"], dtype=np.float64)
    kinds = doc.get("config", {}).get("track", {}).get("tracker", {}).get("leg_hypotheses")
    by_kind = {} if kinds is None else {name: gain_table(frames, error, after, bins, kind=i)
                                        for i, name in enumerate(kinds)}
    return {"run": str(run), "hypothesis_frames": len(frames),
            "kept": sum(1 for _, k in frames.values() if k >= 0),
            "table": gain_table(frames, error, after, bins), "by_kind": by_kind}


def markdown(runs: list[dict]) -> str:
    lines = ["| run | hypothesis | gain (%) | kept | mean change (mm) | worse by > 20 mm | better by > 20 mm |",
             "|---|---|---|---|---|---|---|"]
    for r in runs:
        for kind, table in [("all", r["table"]), *r.get("by_kind", {}).items()]:
            for row in table:
                hi = "" if row["gain_hi"] is None else f"{row['gain_hi']:g}"
                mean = "–" if row["mean_change_mm"] is None else f"{row['mean_change_mm']:+.1f}"
                lines.append(f"| {Path(r['run']).name} | {kind} | {row['gain_lo']:g}–{hi} | {row['kept']} | {mean} | "
                             f"{row['worse_20mm']} | {row['better_20mm']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--after", type=int, default=5, help="frames from the hypothesis frame on that are averaged")
    ap.add_argument("--bins", default="0,0.5,1,2,5", help="lower edges of the gain bins, percent")
    args = ap.parse_args(argv)
    try:
        bins = sorted(float(x) for x in args.bins.split(","))
        if args.after < 1:
            raise InputError(None, "--after", f"expected ≥ 1 frame, got {args.after}")
        runs = [run_figures(r, args.after, bins) for r in args.runs]
    except (InputError, ValueError) as e:
        print(f"hypothesis_gains: {e}", file=sys.stderr)
        return 2
    atomic_write_json(args.out, {"after": args.after, "bins": bins, "runs": runs})
    print(markdown(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
