"""`make demo`: the main job on built-in data.

1. Synthesize a shortened S4-synth (walk, walk-to-jog, jog and balance from real motion capture; 4 cameras at
   656×490) and write a contact sheet with the ground-truth markers drawn.
2. Track it: the initial step and three prior-stabilised iterations (classify -> allocate -> re-track).
3. Print the paper's Table 1 for the run and write its figures (per-frame error, Δ^min with hits, priors,
   pose overlays) under OUT/run/report/.
4. The real four-camera recording in examples/pose2sim_demo/: fit the first pose and the subject's body to the
   first frames' keypoints, track it (the initial step), draw the tracked mesh over every view
   (OUT/pose2sim_demo/sheet_iter0.png) and write its report without ground truth (the confidence per frame,
   the classification, the overlay sheet: OUT/pose2sim_demo/report/).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from torchtrack.cli import main as cli


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="output folder")
    ap.add_argument("--segments", default="walk:80,walk2jog:30,jog:80,balance:50",
                    help="segment lengths of the short S4-synth")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=3)
    args = ap.parse_args()
    out = Path(args.out)
    data, run = out / "s4_short", out / "run"
    recording = Path(__file__).resolve().parents[1] / "examples" / "pose2sim_demo"
    rec_run = out / "pose2sim_demo"
    t0 = time.perf_counter()
    steps = [
        ["synth", "--out", str(data), "--segments", args.segments, "--seed", str(args.seed), "--overwrite"],
        ["sheet", str(data), "--out", str(out / "contact_sheet.png")],
        ["track", str(data), "--out", str(run), "--iterations", str(args.iterations), "--overwrite"],
        ["report", str(run)],
        ["init", str(recording)],
        ["track", str(recording), "--out", str(rec_run), "--overwrite"],
        ["sheet", str(recording), "--run", str(rec_run)],
        ["report", str(rec_run)],
    ]
    for step in steps:
        print(f"\n$ torchtrack {' '.join(step)}", flush=True)
        rc = cli(step)
        if rc:
            return rc
    print(f"\ndemo done in {time.perf_counter() - t0:.0f} s: look at {out / 'contact_sheet.png'}, "
          f"{run / 'report'}/, {rec_run / 'sheet_iter0.png'} and {rec_run / 'report'}/; TensorBoard: tensorboard --logdir {run / 'tb'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
