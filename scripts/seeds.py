"""The loop on S4-synth sequences of other seeds (issue 5: "the same holding on other seeds"), written as JSON.

    .venv/bin/python scripts/seeds.py --seeds 1,2,3 --out runs/seeds [--segments walk:80,walk2jog:30,jog:80,balance:50]
        [--noise 0] [--iterations 3] [--set priors.loop.keep_better_earlier=true] [--reuse runs/seeds_old]

For each seed: ``torchtrack synth`` (the seed changes the room's colours and textures, the subject's limb
proportions and clothing displacement, and the noise; synth refuses a seed whose measured difficulty falls
outside docs/benchmark.md's ranges, which is recorded as such), then ``torchtrack track --iterations N``. The summary
(OUT/seeds.json) holds per seed (seeds whose data set synth refuses are recorded as such and skipped, until
``--want`` seeds were tracked) the mean / σ / max mm of every iteration, the ratio of the last iteration's mean
to the initial step's, and the classification's hits of the last iteration (class, frames, cost) with the
ground-truth segment labels they overlap (read only to report). ``--reuse DIR`` takes each seed's data set
and initial step from an earlier summary folder DIR (``data_seed<N>``, ``run_seed<N>/iter0``) instead of
synthesizing and tracking them again (ablations of the loop's options on the same sequences); ``--set`` is
passed on to ``torchtrack track``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from torchtrack.cli import main as cli
from torchtrack.core import atomic_write_json
from torchtrack.report.table import iteration_summary


def summarize_run(run: Path, data: Path) -> dict:
    out = iteration_summary(run)
    last = max(int(p.name[4:]) for p in run.glob("iter*") if (p / "classification.json").is_file()) \
        if list(run.glob("iter*/classification.json")) else None
    if last is not None:
        cls = json.loads((run / f"iter{last}" / "classification.json").read_text())
        with np.load(data / "groundtruth.npz") as z:
            labels = [str(x) for x in z["labels"]]
        hits = []
        for h in cls["hits"]:
            seg = sorted(set(labels[h["start"]:h["end"] + 1]))
            hits.append({"class": h.get("class"), "start": h["start"], "end": h["end"],
                         "cost": h["cost"], "gt_segments": seg})
        out["hits_of_iteration"] = last
        out["hits"] = hits
        out["hits_in_balance"] = sum("balance" in h["gt_segments"] for h in hits)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5,6,7,8,9,10",
                    help="candidate seeds, tried in order")
    ap.add_argument("--want", type=int, default=3,
                    help="stop after this many seeds whose data set passed synth's difficulty checks were tracked")
    ap.add_argument("--out", required=True)
    ap.add_argument("--segments", default=None, help="segment lengths (default: the full S4-synth of the config)")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed on to torchtrack track")
    ap.add_argument("--reuse", default=None, help="earlier summary folder: its data sets and initial steps")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"segments": args.segments, "noise": args.noise, "iterations": args.iterations, "set": args.set,
               "reuse": args.reuse, "seeds": {}}
    done = 0
    for seed in [int(s) for s in args.seeds.split(",")]:
        if done >= args.want:
            break
        data, run = out / f"data_seed{seed}", out / f"run_seed{seed}"
        t0 = time.perf_counter()
        extra = [x for kv in args.set for x in ("--set", kv)]
        if args.reuse:
            data, initial = Path(args.reuse) / f"data_seed{seed}", Path(args.reuse) / f"run_seed{seed}"
            if not (data / "cameras.json").is_file() or not (initial / "iter0" / "poses.npz").is_file():
                summary["seeds"][str(seed)] = {"error": f"--reuse: no data set or initial step of seed {seed}"}
                atomic_write_json(out / "seeds.json", summary)
                continue
            extra += ["--initial", str(initial)]
        synth = ["synth", "--out", str(data), "--seed", str(seed), "--overwrite", "--no-progress"]
        if args.segments:
            synth += ["--segments", args.segments]
        if args.noise:
            synth += ["--noise", str(args.noise)]
        rc = 0 if args.reuse else cli(synth)
        if rc:
            summary["seeds"][str(seed)] = {"error": f"synth failed (exit {rc}); see its message above"}
            atomic_write_json(out / "seeds.json", summary)
            continue
        rc = cli(["track", str(data), "--out", str(run), "--overwrite", "--iterations", str(args.iterations), "--no-progress",
                  "--threads", str(args.threads), *extra])
        entry = summarize_run(run, data) if rc == 0 else {"error": f"track failed (exit {rc})"}
        done += rc == 0
        entry["wall_s"] = time.perf_counter() - t0
        summary["seeds"][str(seed)] = entry
        atomic_write_json(out / "seeds.json", summary)
        if rc == 0:
            its = entry["iterations"]
            print(f"seed {seed}: " + ", ".join(f"iter {i['iteration']} {i['mean_mm']:.1f}" for i in its)
                  + f" mm; ratio {entry.get('ratio_last_to_initial', float('nan')):.2f}; "
                    f"{len(entry.get('hits', []))} hits, {entry.get('hits_in_balance', 0)} in balance", flush=True)
    print(f"wrote {out / 'seeds.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
