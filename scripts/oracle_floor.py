"""Diagnostic: the error floor of the tracker's image energy on a data set with ground truth.

At every ``--every``-th frame the tracker is started *at the true pose* (colour models from the true split) and
solved on that frame's images, as the tracker would from a perfect prediction, with the surface `track` would
use (configs/track.toml's ``[surface]``, ``--config``); the floor is the HumanEva error of the result. It also
reports the error of the true joint angles through the nominal rig (the subject's limb proportions differ from
the tracked rig's, docs/benchmark.md §2). This uses ground truth as the tracker's input and is a diagnostic only:
it says how low an iteration's error could go if the priors led the tracker to the true pose at every frame,
e.g. whether 0.6 x the initial step's error is within reach.

    .venv/bin/python scripts/oracle_floor.py data/s4 --out runs/floor_s4.json [--every 5] [--batch 8] [--set K=V]

The JSON gives, for both, mean / σ / max, the per-frame curve, and the means per segment and per marker.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--every", type=int, default=5, help="every k-th frame (default 5)")
    ap.add_argument("--batch", type=int, default=8, help="frames solved as one batch of problems")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--config", default=None, help="tracker config (default configs/track.toml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a tracker config value, as for torchtrack track (e.g. surface.offset=0)")
    args = ap.parse_args(argv)
    if args.every < 1 or args.batch < 1:
        ap.error("--every and --batch must be at least 1")

    from torchtrack.core import apply_overrides, atomic_write_json, load_config
    from torchtrack.data import load_dataset, load_groundtruth
    from torchtrack.report.metrics import error_by_marker, error_by_segment, per_frame_error_mm, summarize
    from torchtrack.pipeline import subject_surface
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import Tracker, config_from_dict

    torch.set_num_threads(args.threads)
    rig = Rig.load()
    gt = load_groundtruth(args.dataset)
    names = list(gt.marker_names)
    gt_markers = gt.markers[:, [names.index(n) for n in rig.marker_names]].double()
    frames = np.arange(1, gt.n_frames, args.every)
    track_cfg = apply_overrides(load_config(args.config, "track.toml"), args.set)
    tcfg, rcfg, ccfg = configs = config_from_dict(track_cfg)
    solved, nominal, t0 = [], [], time.perf_counter()
    solved_markers, nominal_markers = [], []
    with load_dataset(args.dataset, param_names=rig.param_names) as ds:
        surface = subject_surface(ds, rig, track_cfg, configs)      # the tracker's surface, as `track` sets it
        tracker = Tracker(rig.with_surface_offset(surface.offset), ds.cameras, tcfg, rcfg, ccfg)
        for i in tqdm(range(0, len(frames), args.batch), desc="oracle", unit="batch"):
            f = frames[i: i + args.batch]
            images = torch.stack([torch.as_tensor(ds.frames(int(t))) for t in f])     # (B, C, H, W, 3)
            truth = gt.pose[f].float()
            start = tracker.start(truth, images)                 # clamped to the rig's limits
            pose, _ = tracker.solve(start)
            solved_markers.append(rig.markers(pose.float()).double())
            nominal_markers.append(rig.markers(start.float()).double())
            solved.append(per_frame_error_mm(solved_markers[-1], gt_markers[f]))
            nominal.append(per_frame_error_mm(nominal_markers[-1], gt_markers[f]))
    solved, nominal = np.concatenate(solved), np.concatenate(nominal)
    labels = [gt.labels[int(t)] for t in frames]

    def breakdown(per_frame, markers):
        by_marker = error_by_marker(torch.cat(markers), gt_markers[frames])
        return {**summarize(per_frame), "by_segment": error_by_segment(per_frame, labels),
                "by_marker": {n: float(v) for n, v in zip(rig.marker_names, by_marker)}}

    doc = {"dataset": str(Path(args.dataset).resolve()), "frames": frames.tolist(), "every": args.every,
           "oracle_solved": breakdown(solved, solved_markers),
           "true_pose_nominal_rig": breakdown(nominal, nominal_markers), "surface": surface.to_dict(),
           "seconds": time.perf_counter() - t0}
    atomic_write_json(Path(args.out), doc)
    print(f"{args.dataset}: true pose on the nominal rig {nominal.mean():.1f} mm; solved from the true pose "
          f"{solved.mean():.1f} / {solved.std():.1f} / {solved.max():.1f} mm (mean / std / max, {len(frames)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
