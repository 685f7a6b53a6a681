#!/usr/bin/env python3
"""Which markers the motion templates' pose prior moves, and which way: per marker, the mean error (mm) of the
initial step and of the last iteration, over the frames where the last iteration's template pose priors act
and over the other frames, for each run; as JSON, and as Markdown tables (the change per marker) on stdout.

    .venv/bin/python scripts/prior_markers.py RUN [RUN ...] --out markers.json [--iteration K]

RUN is ``torchtrack track DATA --out RUN --iterations N`` on a data set with ground truth (``torchtrack synth``);
the data set is the one RUN/metrics.json names. K defaults to RUN's last iteration.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from torchtrack.core import InputError, atomic_write_json
from torchtrack.report.table import load_metrics


def _markers(path: Path, shape: tuple) -> np.ndarray:
    if not path.is_file():
        raise InputError(path, "markers", "missing (not a finished iteration of a run?)")
    markers = np.load(path)["markers"]
    if markers.shape != shape:
        raise InputError(path, "markers", f"shape {markers.shape} does not match the truth's {shape}")
    return markers


def run_figures(run: Path, iteration: int | None = None) -> dict:
    """Per marker and kind of frame, the initial step's and iteration K's mean error in mm (see the module)."""
    doc = load_metrics(run)
    metrics = run / "metrics.json"
    its = sorted(r["iteration"] for r in doc["iterations"])
    if its[-1] < 1:
        raise InputError(metrics, "iterations", "needs a scored iteration after the initial step")
    k = its[-1] if iteration is None else int(iteration)
    if k not in its or k < 1:
        raise InputError(metrics, "iterations", f"iteration {k} is not a scored iteration ≥ 1 of {its}")
    gt_path = Path(doc["dataset"]) / "groundtruth.npz"
    if not gt_path.is_file():
        raise InputError(gt_path, "groundtruth.npz", "missing: the data set RUN/metrics.json names has no truth")
    gt = np.load(gt_path)
    truth, names = gt["markers"], [str(n) for n in gt["marker_names"]]
    err = {i: np.linalg.norm(_markers(run / f"iter{i}" / "markers.npz", truth.shape) - truth, axis=-1) * 1000
           for i in (0, k)}
    priors = run / f"iter{k}" / "priors.json"
    if not priors.is_file():
        raise InputError(priors, "priors", "missing (not an iteration of the loop?)")
    specs = json.loads(priors.read_text())["priors"]
    pose = np.zeros(len(truth), bool)
    for s in specs:
        if s["kind"] == "pose":
            pose[s["start"]:s["end"] + 1] = True
    kinds = {}
    for kind, sel in (("pose_prior", pose), ("other", ~pose)):
        if sel.any():
            kinds[kind] = {"frames": int(sel.sum()),
                           "initial": dict(zip(names, err[0][sel].mean(0).round(2).tolist())),
                           "last": dict(zip(names, err[k][sel].mean(0).round(2).tolist())),
                           "mean": [round(float(err[0][sel].mean()), 2), round(float(err[k][sel].mean()), 2)]}
    return {"run": str(run), "iteration": k, "markers": names, "kinds": kinds}


def markdown(rows: list[dict], kind: str) -> str:
    names = rows[0]["markers"]
    lines = [f"| run ({kind} frames) | " + " | ".join(names) + " | all |", "|---" * (len(names) + 2) + "|"]
    for r in rows:
        c = r["kinds"].get(kind)
        if c is None:
            continue
        d = [c["last"][n] - c["initial"][n] for n in names]
        run = Path(r["run"])
        lines.append(f"| {run.parent.name}/{run.name} ({c['frames']}) | " + " | ".join(f"{v:+.1f}" for v in d)
                     + f" | {c['mean'][0]:.1f} → {c['mean'][1]:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--iteration", type=int, default=None, help="the iteration to compare with the initial step")
    ap.add_argument("--out", type=Path, required=True, help="JSON file")
    args = ap.parse_args(argv)
    try:
        rows = [run_figures(r, args.iteration) for r in args.runs]
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for kind in ("pose_prior", "other"):
        print(markdown(rows, kind), end="\n\n")
    atomic_write_json(args.out, {"runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
