"""Score a tracking run against a data set's ground truth with the HumanEva protocol: per frame the mean over
the 15 markers of the Euclidean distance (mm), then mean / std / max over frames (docs/benchmark.md §7). Also the
error per segment (walk, walk2jog, jog, balance) and per marker, to see where the tracker fails. Scores the run's
last iteration unless ``--iteration``."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN", help="run folder written by `torchtrack track`")
    p.add_argument("dataset", metavar="DIR", help="data-set folder with groundtruth.npz")
    p.add_argument("--iteration", type=int, default=None, metavar="K",
                   help="which iteration's markers (RUN/iter<K>/markers.npz; default: the last)")
    p.add_argument("--json", action="store_true", help="print the scores as JSON")


def marker_iterations(run_dir) -> list[int]:
    """The iterations k of a run that have ``iter<k>/markers.npz``, ascending (as ``export.run_iterations`` lists
    those with poses)."""
    return sorted(int(p.name[4:]) for p in Path(run_dir).glob("iter*")
                  if p.name[4:].isdigit() and (p / "markers.npz").is_file())


def run(args: argparse.Namespace) -> int:
    import json
    import zipfile

    import numpy as np

    from torchtrack.core import InputError
    from torchtrack.data import load_groundtruth
    from torchtrack.report.metrics import error_by_marker, error_by_segment, humaneva_error

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(str(run_dir), None, "not found (a run folder written by `torchtrack track`)")
    have = marker_iterations(run_dir)
    k = args.iteration
    if k is None:
        if not have:
            raise InputError(str(run_dir), None, "no iter<k>/markers.npz: not a tracking run (run `torchtrack track`)")
        k = have[-1]
    path = run_dir / f"iter{k}" / "markers.npz"
    if not path.is_file():
        raise InputError(str(path), None, f"file not found (the run's iterations: {have or 'none'}; run "
                                          "`torchtrack track` first)")
    try:
        with np.load(path, allow_pickle=False) as z:
            est, names = z["markers"], [str(n) for n in z["marker_names"]]
            frames = z["frames"] if "frames" in z.files else np.arange(est.shape[0])
    except (KeyError, OSError, ValueError, zipfile.BadZipFile) as e:
        raise InputError(str(path), None, f"not a markers file: {e}") from None
    gt = load_groundtruth(args.dataset)
    if frames.max(initial=-1) >= gt.n_frames:
        raise InputError(str(path), "frames", f"frame {int(frames.max())} beyond the ground truth's {gt.n_frames}")
    gt_m = gt.markers.numpy()[frames]
    score = humaneva_error(est, gt_m, names, gt.marker_names)
    gt_names = list(gt.marker_names)
    per_marker = error_by_marker(est, gt_m[:, [gt_names.index(n) for n in names]])
    per_seg = error_by_segment(score["per_frame_mm"], [gt.labels[f] for f in frames])
    if args.json:
        print(json.dumps({"iteration": k} | {n: v for n, v in score.items() if n != "per_frame_mm"}
                         | {"segments": per_seg, "markers": dict(zip(names, per_marker.tolist()))}, indent=2))
        return 0
    print(f"{path}: iteration {k}{'' if args.iteration is not None else ' (the last)'}, {len(frames)} frames")
    print(f"HumanEva error: mean {score['mean_mm']:.1f} mm   std {score['std_mm']:.1f} mm   "
          f"max {score['max_mm']:.1f} mm")
    for k, v in per_seg.items():
        print(f"  {k:10s} mean {v['mean_mm']:6.1f}  max {v['max_mm']:6.1f}  ({v['n']} frames)")
    print("  per marker (mean mm): " + ", ".join(f"{n} {e:.0f}" for n, e in zip(names, per_marker)))
    return 0
