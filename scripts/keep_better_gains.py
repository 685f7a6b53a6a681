#!/usr/bin/env python3
"""Where does the loop keep its re-tracked pose although the earlier pass's pose was closer to the truth? Runs
``torchtrack track`` with every ``Tracker.keep_better`` call logged: per loop iteration and frame, the earlier
pose's gain in region energy over the re-tracked pose (a fraction of its energy, ``[loop] image_margin``'s unit),
whether it was taken, and the active priors that cost more at it (which block it below the margin). Then, from
the ground truth, per gain bin: the frames where it was not taken, and on how many of them it was closer to the
truth. JSON, and a Markdown table on stdout.

    .venv/bin/python scripts/keep_better_gains.py DATA --out RUN --json gains.json [--iterations 3]
        [--initial RUN0 [--initial-upto K]] [--set KEY=VALUE ...] [--bins 0,0.01,0.02,0.05,0.1]

DATA is a data set with ground truth (``torchtrack synth``); the other options are ``torchtrack track``'s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchtrack.core import atomic_write_json
from torchtrack.report.table import load_metrics


def logged_track(argv: list, first_pass: int) -> list:
    """``torchtrack track`` with ``argv``; returns one record per ``keep_better`` call: pass (loop iteration,
    counted from ``first_pass``), frame, gain, taken, blocking (names of the priors that cost more, beyond the
    pass's ``[loop] prior_slack``), costs (per
    modality other than the region one, its weighted cost at the re-tracked and at the earlier pose)."""
    import torchtrack.tracking.tracker as tracker_module
    from torchtrack.cli import main as cli

    log: list = []
    keep_better = tracker_module.Tracker.keep_better

    def logged(self, pose, candidates, margin=None, dominance=True, slack=0.0):
        cand = self.clamp(candidates.to(pose.dtype))
        s_c, s_p = self.region.image_score(cand), self.region.image_score(pose)
        costlier = self.costlier_modalities(pose, cand, slack)
        at_pose, at_cand = self.other_modality_costs(pose), self.other_modality_costs(cand)
        out, taken = keep_better(self, pose, candidates, margin, dominance, slack)
        if not log:
            pass_no = first_pass
        else:                                 # a pass starts again at its first frame
            pass_no = log[-1]["pass"] + int(self.frame < log[-1]["frame"])
        for b in range(pose.shape[0]):
            log.append({"pass": pass_no, "frame": int(self.frame), "problem": b,
                        "gain": float((s_c[b] - s_p[b]) / s_c[b].abs()), "taken": bool(taken[b]),
                        "blocking": [name for name, c in costlier.items() if bool(c[b])],
                        "costs": {name: [float(at_pose[name][b]), float(at_cand[name][b])] for name in at_pose}})
        return out, taken

    tracker_module.Tracker.keep_better = logged
    try:
        rc = cli(["track", *argv])
    finally:
        tracker_module.Tracker.keep_better = keep_better
    if rc:
        raise SystemExit(rc)
    return log


def summarize(log: list, errors: dict, bins: list) -> list:
    """Per (pass, gain bin): frames not taken, on how many the earlier pose was closer, their mean errors (mm)."""
    rows = []
    for it in sorted({r["pass"] for r in log}):
        cur, prev = errors[it], errors[it - 1]
        recs = [r for r in log if r["pass"] == it]
        for lo, hi in zip(bins[:-1], bins[1:]):
            kept = [r for r in recs if not r["taken"] and lo < r["gain"] <= hi]
            sel = [r["frame"] for r in kept]
            blocking: dict = {}
            for r in kept:
                for name in r["blocking"]:
                    blocking[name] = blocking.get(name, 0) + 1
            rows.append({"iteration": it, "gain_from": lo, "gain_to": hi, "frames": len(sel),
                         "blocking": dict(sorted(blocking.items(), key=lambda kv: -kv[1])),
                         "earlier_closer": sum(prev[f] < cur[f] for f in sel),
                         "mean_mm_kept": sum(cur[f] for f in sel) / len(sel) if sel else None,
                         "mean_mm_earlier": sum(prev[f] for f in sel) / len(sel) if sel else None,
                         "frame_list": sel})
        rows.append({"iteration": it, "taken": sum(r["taken"] for r in recs), "offered": len(recs)})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--out", required=True, help="the run folder (torchtrack track --out)")
    ap.add_argument("--json", required=True, help="where the log and the summary go")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--initial", default=None)
    ap.add_argument("--initial-upto", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--bins", default="0,0.01,0.02,0.05,0.1", help="gain bin edges (fractions of the energy)")
    args = ap.parse_args()
    bins = [float(x) for x in args.bins.split(",")]
    argv = [args.data, "--out", args.out, "--iterations", str(args.iterations), "--no-progress", "--no-tb"]
    if args.initial:
        argv += ["--initial", args.initial, "--initial-upto", str(args.initial_upto)]
    for s in args.set:
        argv += ["--set", s]
    log = logged_track(argv, first_pass=args.initial_upto + 1 if args.initial else 1)
    metrics = load_metrics(Path(args.out))
    errors = {int(it["iteration"]): it["per_frame_mm"] for it in metrics["iterations"]}
    rows = summarize([r for r in log if r["problem"] == 0], errors, bins)
    atomic_write_json(Path(args.json), {"command": sys.argv[1:], "summary": rows, "log": log})
    print("| iteration | gain (fraction of the energy) | not taken | earlier pose closer | mean mm: kept → earlier "
          "| priors costing more at the earlier pose (frames) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "frames" in r and r["frames"]:
            print(f"| {r['iteration']} | ({r['gain_from']:g}, {r['gain_to']:g}] | {r['frames']} | "
                  f"{r['earlier_closer']} | {r['mean_mm_kept']:.1f} → {r['mean_mm_earlier']:.1f} | "
                  + ", ".join(f"{k} {v}" for k, v in r["blocking"].items()) + " |")
        elif "taken" in r:
            print(f"| {r['iteration']} | taken | {r['taken']} of {r['offered']} | | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
