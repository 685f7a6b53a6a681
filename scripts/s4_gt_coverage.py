"""Classification coverage of S4-synth's ground truth, without rendering (docs/retrieval.md §5).

Rebuilds the ground-truth motion of an S4-synth data set exactly as ``torchtrack synth`` does (the subject from
``seed``, the motion from ``seed + 1``: ``synth.generate.make_subject``, ``synth.sequence.build_s4_motion``) but
renders nothing, then classifies it as ``torchtrack classify groundtruth.npz`` does (the nominal rig's points, all
41 features, ``pipeline.classify_poses``) at each τ. Per τ it reports

- ``coverage``: the share of each ground-truth label's frames inside some hit (``report.table.hit_coverage``,
  what ``torchtrack report`` writes to final_coverage.json) and which hits reach into which label;
- ``right_class``: the share of each label's frames whose lowest-cost hit is of an accepted class
  (``retrieval.classify.coverage``: walk = walk2Steps*, jog = jog2Steps*, walk2jog = walk2jog*, jog or
  walk2jog for the transition);
- the hits (class, capture frames, cost).

Usage: .venv/bin/python scripts/s4_gt_coverage.py [--out FILE] [--tau 0.07 ...] [--set key=value ...]
                                                [--templates FILE]
(``--set`` overrides configs/s4_synth.toml as ``torchtrack synth --set`` does, e.g. ``--set seed=1``.)
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from torchtrack.core import apply_overrides, atomic_write_json, load_config
from torchtrack.pipeline import classify_poses
from torchtrack.report.table import hit_coverage
from torchtrack.retrieval.classify import coverage
from torchtrack.retrieval.database import load_database
from torchtrack.rig import Rig
from torchtrack.synth.generate import make_subject
from torchtrack.synth.sequence import build_s4_motion

ACCEPTED = {"walk": ("walk2Steps",), "walk2jog": ("walk2jog", "jog2Steps"), "jog": ("jog2Steps",)}


def s4_ground_truth(cfg: dict) -> tuple[torch.Tensor, float, np.ndarray]:
    """The S4-synth ground-truth poses (T, P) float64, fps and labels (T,), as ``synth.generate.synthesize``
    draws them (same generators, same order), without rendering."""
    seed = int(cfg["seed"])
    subject = make_subject(Rig.load(), cfg, np.random.default_rng(seed))
    motion, labels = build_s4_motion(cfg, subject.rig, np.random.default_rng(seed + 1))
    return motion.pose.to(torch.float64), float(motion.fps), np.asarray(labels)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="s4_gt_coverage.json")
    ap.add_argument("--tau", type=float, nargs="+", default=None,
                    help="hit thresholds (default: configs/retrieval.toml's [classify] tau)")
    ap.add_argument("--templates", default=None, help="template database JSON (default: the shipped one)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override configs/s4_synth.toml")
    args = ap.parse_args(argv)

    cfg = apply_overrides(load_config(None, "s4_synth.toml"), args.set)
    taus = args.tau or [float(load_config(None, "retrieval.toml")["classify"]["tau"])]
    pose, fps, truth = s4_ground_truth(cfg)
    db = load_database(args.templates)
    rig = Rig.load(dtype=torch.float64)
    want = {kind: {i for i, n in enumerate(db.class_names) if n.startswith(prefixes)}
            for kind, prefixes in ACCEPTED.items()}
    report = {"s4_synth": {"seed": int(cfg["seed"]), "segments": cfg["segments"], "frames": int(pose.shape[0]),
                           "fps": fps},
              "templates": args.templates or "default", "by_tau": {}}
    for tau in taus:
        res = classify_poses(rig, pose, fps, db, tau)
        cov = hit_coverage([h.to_dict() for h in res.hits], truth)
        report["by_tau"][f"tau={tau}"] = {
            "hits": len(res.hits), "coverage": cov["coverage"], "reaching": cov["reaching"],
            "right_class": coverage(res.labels, truth, want),
            "hits_list": [h.to_dict() for h in res.hits]}
        rc = report["by_tau"][f"tau={tau}"]["right_class"]
        print(f"τ = {tau}: {len(res.hits)} hits; covered: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in
                                                        cov["coverage"].items()) + "; right class: "
              + ", ".join(f"{k} {100 * v:.1f} %" for k, v in rc.items()))
    atomic_write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
