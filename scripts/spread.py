"""How much of a result is the tracker's chaos: the loop from K imperceptibly different first-frame poses.

    .venv/bin/python scripts/spread.py DATA --out runs/spread --k 4 [--jobs 2] [--iterations 3]
        [--jitter-deg 0.01] [--jitter-mm 0.1] [--seed 0] [--start 0] [--set KEY=VALUE ...]

The frame-by-frame tracker is extremely sensitive to its input: the same S4-synth sequence re-synthesised with
float rounding differences (ground-truth poses equal to 5e-8) gave a clearly different initial-step error. One
run per configuration therefore cannot resolve a few mm, nor a ratio of iteration 3 to the initial step to
better than its spread. This script measures that spread. Sample 0 tracks DATA as it is; sample
i ≥ 1 tracks a copy of DATA (every file linked, nothing copied, except ``init_pose.json``) whose first-frame
pose has every parameter moved by a uniform random amount of at most ``--jitter-deg`` (angles) or
``--jitter-mm`` (root translation): 0.01° and 0.1 mm by default, far below anything that tracking, a marker
system or the HumanEva protocol resolves, so the samples are the same experiment. Each sample runs
``torchtrack track COPY --out OUT/run_<i> --iterations N --threads T`` (``--set`` passed on), ``--jobs`` of them
at a time; sample i's perturbation depends only on (--seed, i), so ``--start S`` (samples S..K-1) adds samples to
an earlier set, e.g. ``--start 1`` when sample 0 is a run one already has. OUT/spread.json holds every sample's
mean / σ / max mm per iteration and its ratio of the last iteration's mean to the initial step's, and over the
samples the mean, standard deviation, minimum and maximum of each iteration's mean and max error and of the
ratio; it is rewritten after each finished sample. OUT/spread.png plots each sample's mean error per iteration.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from torchtrack.core import InputError, atomic_write_json
from torchtrack.data.dataset import load_init_pose
from torchtrack.data.writing import save_init_pose
from torchtrack.report.table import iteration_summary


def perturbed_copy(data: Path, dest: Path, rng: np.random.Generator, jitter_rad: float, jitter_m: float) -> Path:
    """``dest`` with every entry of ``data`` linked (absolute symlinks) and a perturbed ``init_pose.json``."""
    pose, names = load_init_pose(data / "init_pose.json")
    scale = np.array([jitter_m if n.startswith("root_t") else jitter_rad for n in names])
    new = pose.double().numpy() + rng.uniform(-1.0, 1.0, len(names)) * scale
    dest.mkdir(parents=True, exist_ok=True)
    for entry in data.iterdir():
        if entry.name == "init_pose.json":
            continue
        link = dest / entry.name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(entry.resolve())
    save_init_pose(dest / "init_pose.json", new, names)
    return dest


def statistics(samples: dict) -> dict:
    """Mean / sd / min / max over the finished samples of each iteration's mean and max error (where the samples
    hold it) and of the ratio."""
    done = [s for s in samples.values() if "iterations" in s]
    if not done:
        return {}
    n_it = min(len(s["iterations"]) for s in done)

    def stats(v):
        v = np.asarray(v, dtype=float)
        return {"n": int(v.size), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else None,
                "min": float(v.min()), "max": float(v.max())}

    out = {}
    for k in range(n_it):
        for what in ("mean_mm", "max_mm"):
            if all(what in s["iterations"][k] for s in done):
                out[f"iteration_{k}_{what}"] = stats([s["iterations"][k][what] for s in done])
    ratios = [s["ratio_last_to_initial"] for s in done if "ratio_last_to_initial" in s]
    if ratios:
        out["ratio_last_to_initial"] = stats(ratios)
    return out


def plot_spread(doc: dict, path: Path, title: str = "") -> Path:
    """Each finished sample's mean error (mm) per iteration, one line per sample, written atomically to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for i, s in sorted(doc["samples"].items(), key=lambda kv: int(kv[0])):
        if "iterations" in s:
            its = s["iterations"]
            ax.plot([it["iteration"] for it in its], [it["mean_mm"] for it in its], "o-",
                    label=f"sample {i}" + (f" ({s['ratio_last_to_initial']:.2f}x)" if "ratio_last_to_initial" in s else ""))
    ax.set_xticks(sorted({it["iteration"] for s in doc["samples"].values() for it in s.get("iterations", [])}))
    ax.set_xlabel("iteration (0 = initial step)")
    ax.set_ylabel("mean error (mm)")
    ax.set_title(title or f"{Path(doc['data']).name}: first frame moved <= {doc['jitter_deg']} deg / "
                          f"{doc['jitter_mm']} mm", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="data-set folder (cameras.json, images/, init_pose.json)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--k", type=int, default=4, help="samples (sample 0 = DATA unperturbed)")
    ap.add_argument("--jobs", type=int, default=2, help="samples tracked at a time")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jitter-deg", type=float, default=0.01, help="largest change of a first-frame angle")
    ap.add_argument("--jitter-mm", type=float, default=0.1, help="largest change of the first-frame root position")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="first sample to track (0 = DATA unperturbed)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed on to torchtrack track")
    args = ap.parse_args(argv)
    data, out = Path(args.data).resolve(), Path(args.out)
    try:
        if not (data / "init_pose.json").is_file():
            raise InputError(str(data / "init_pose.json"), None, "not found (DATA must be a data-set folder)")
        for name, v in (("--k", args.k), ("--jobs", args.jobs), ("--threads", args.threads)):
            if v < 1:
                raise InputError(None, name, f"must be at least 1, got {v}")
        if not 0 <= args.start < args.k:
            raise InputError(None, "--start", f"must lie in 0..{args.k - 1}, got {args.start}")
        if not (args.jitter_deg >= 0 and args.jitter_mm >= 0):
            raise InputError(None, "--jitter-deg/--jitter-mm", "must be >= 0")
    except InputError as e:
        print(f"spread: error: {e}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    exe = str(Path(sys.executable).with_name("torchtrack"))
    doc = {"data": str(data), "k": args.k, "iterations": args.iterations, "threads": args.threads,
           "jitter_deg": args.jitter_deg, "jitter_mm": args.jitter_mm, "seed": args.seed, "start": args.start,
           "set": args.set,
           "samples": {}, "statistics": {}}
    jobs = []
    for i in range(args.start, args.k):
        rng = np.random.default_rng([args.seed, i])
        src = data if i == 0 else perturbed_copy(data, out / f"data_{i}", rng, np.radians(args.jitter_deg),
                                                 args.jitter_mm / 1000.0)
        cmd = [exe, "track", str(src), "--out", str(out / f"run_{i}"), "--overwrite", "--iterations", str(args.iterations),
               "--threads", str(args.threads), "--no-progress", "--no-tb",
               *[x for kv in args.set for x in ("--set", kv)]]
        jobs.append((i, cmd))
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    running: list[tuple[int, subprocess.Popen, float]] = []
    bar = tqdm(total=len(jobs), desc="samples", unit="run")
    try:
        while jobs or running:
            while jobs and len(running) < args.jobs:
                i, cmd = jobs.pop(0)
                log = open(out / f"run_{i}.log", "w")
                running.append((i, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env),
                                time.perf_counter()))
            time.sleep(2.0)
            for entry in list(running):
                i, proc, t0 = entry
                if proc.poll() is None:
                    continue
                running.remove(entry)
                s = iteration_summary(out / f"run_{i}") if proc.returncode == 0 else \
                    {"error": f"track failed (exit {proc.returncode}); see {out / f'run_{i}.log'}"}
                s["wall_s"] = time.perf_counter() - t0
                doc["samples"][str(i)] = s
                doc["statistics"] = statistics(doc["samples"])
                atomic_write_json(out / "spread.json", doc)
                bar.update(1)
    finally:
        bar.close()
        for _, proc, _ in running:
            proc.terminate()
    for key, st in doc["statistics"].items():
        sd = "-" if st["sd"] is None else f"{st['sd']:.3f}"
        print(f"{key}: mean {st['mean']:.3f}, sd {sd}, min {st['min']:.3f}, max {st['max']:.3f} (n = {st['n']})")
    if doc["statistics"]:
        plot_spread(doc, out / "spread.png")
    print(f"wrote {out / 'spread.json'}" + (f" and {out / 'spread.png'}" if doc["statistics"] else ""))
    return 0 if all("iterations" in s for s in doc["samples"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
