"""Diagnostic: how many of a run's allocated priors the true motion obeys (misallocated priors, paper Sect. 6).

For every iteration k ≥ 1 of a run (``RUN/iter<k>/priors.json``) and every frame, each prior active there (as the
tracker merges them, ``priors.active_specs``) is evaluated at the *true* pose through the subject's own rig
(``scene.json`` subject_scales), with the true previous pose as the "to front" priors' reference:

- a tracking prior is *violated* at a frame where its residual rows at the truth are not all ~0 (|r| > 0.05: the
  truth sits outside the prior's dead zone / hinge), and *strongly* violated beyond one σ of the kind (|r| > 1);
- it is *mistimed* where the truth's own relational feature that the MT prior region was marked on
  (``templates.PRIOR_KINDS``: footR/LHighVel = 0, footR/LMovesToFront = 1, …) does not take the prior's value:
  the hit or its alignment put the prior on frames where the true motion does not do that (misallocated), as
  opposed to a geometric mismatch (e.g. a foot that the synthetic subject holds above the floor);
- a pose prior's target is compared with the true joint angles (RMS over the non-root angles, degrees) and
  with the angles it replaces (the previous pass's tracked pose at that frame), over all pose priors and per class
  of the hit whose template gave the target (``by_class``: a class whose database motion differs from the
  subject's shows a target far from the truth).

It also counts frames where one foot is told both "on ground" and "moves to front" (two hits disagree) and lists
the specs the truth violates most, with their source hit and the true motion label there. Ground truth is read
only to score; nothing here feeds the tracker.

    .venv/bin/python scripts/prior_truth.py data/s4_n40 runs/s4_n40 --out runs/s4_n40/prior_truth.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

VIOLATED, STRONG = 0.05, 1.0


def score_iteration(rig, truth: torch.Tensor, tracked: np.ndarray, specs, modality_cfg: dict, fps: float,
                    labels: list, features: torch.Tensor) -> dict:
    """Per-kind counts for one iteration's ``specs`` against ``truth`` (T, P) float64; ``tracked`` (T, P) is the
    pass the priors were allocated from (the previous iteration's poses); ``features`` (41, T) bool are the
    truth's relational features at the capture rate."""
    from torchtrack.retrieval.features import FEATURE_NAMES
    from torchtrack.retrieval.templates import PRIOR_KINDS

    from torchtrack.priors import active_specs
    from torchtrack.tracking.modalities.priors import build_prior_modality

    names = list(rig.param_names)
    joints = np.array([not n.startswith("root_") for n in names])
    T = truth.shape[0]
    kinds: dict = {}
    per_spec: dict = {}
    pose_classes: dict = {}                      # class -> {"frames", "target_sq", "tracked_sq"}
    conflicts = Counter()
    for t in range(1, T):
        act = active_specs(specs, t)
        sides = {}
        for sp in act:
            k = kinds.setdefault(sp.kind, {"frames": 0, "violated": 0, "strong": 0, "mistimed": 0,
                                           "target_sq": 0.0, "tracked_sq": 0.0})
            k["frames"] += 1
            if sp.kind == "pose":
                target = np.asarray(sp.target(t), dtype=np.float64).reshape(-1)
                true = truth[t].numpy()[joints]
                target_sq = float(np.mean((target - true) ** 2))
                tracked_sq = float(np.mean((tracked[t][joints] - true) ** 2))
                c = pose_classes.setdefault(sp.source.class_name, {"frames": 0, "target_sq": 0.0, "tracked_sq": 0.0})
                c["frames"] += 1
                for acc in (k, c):
                    acc["target_sq"] += target_sq
                    acc["tracked_sq"] += tracked_sq
                continue
            mod = build_prior_modality(rig, **sp.modality_args(t), previous_pose=truth[t - 1:t], dt=1.0 / fps,
                                       options=modality_cfg[sp.kind])
            mod.update_correspondences(truth[t:t + 1])
            r = mod.residuals(truth[t:t + 1], with_jacobian=False).r.abs().max().item()
            bad, strong = r > VIOLATED, r > STRONG
            k["violated"] += int(bad)
            k["strong"] += int(strong)
            right, left, value = PRIOR_KINDS[sp.kind]
            row = FEATURE_NAMES.index(right if sp.side == "right" else left)
            mistimed = bool(features[row, t]) != bool(value)
            k["mistimed"] += int(mistimed)
            key = (sp.kind, sp.side, sp.start, sp.end, sp.source.class_name, sp.source.start, sp.source.end)
            s = per_spec.setdefault(key, {"frames": 0, "violated": 0, "mistimed": 0, "labels": Counter()})
            s["frames"] += 1
            s["violated"] += int(bad)
            s["mistimed"] += int(mistimed)
            s["labels"][labels[t] if labels else "?"] += 1
            if sp.kind in ("foot_on_ground", "foot_to_front"):
                sides.setdefault(sp.side, set()).add(sp.kind)
        for side, ks in sides.items():
            if len(ks) == 2:
                conflicts[side] += 1
    def angles(k: dict) -> dict:
        n = max(k["frames"], 1)
        return {"frames": k["frames"], "target_rms_deg": round(float(np.degrees(np.sqrt(k["target_sq"] / n))), 1),
                "replaced_rms_deg": round(float(np.degrees(np.sqrt(k["tracked_sq"] / n))), 1)}

    out = {}
    for kind, k in kinds.items():
        row = {"frames": k["frames"]}
        if kind == "pose":
            row.update(angles(k), by_class={c: angles(v) for c, v in sorted(pose_classes.items())})
        else:
            row["violated_fraction"] = round(k["violated"] / max(k["frames"], 1), 3)
            row["strongly_violated_fraction"] = round(k["strong"] / max(k["frames"], 1), 3)
            row["mistimed_fraction"] = round(k["mistimed"] / max(k["frames"], 1), 3)
        out[kind] = row
    worst = sorted(per_spec.items(), key=lambda kv: -kv[1]["mistimed"])[:8]
    examples = [{"kind": key[0], "side": key[1], "frames": [key[2], key[3]], "hit": f"{key[4]} {key[5]}-{key[6]}",
                 "mistimed_frames": v["mistimed"], "violated_frames": v["violated"], "of": v["frames"],
                 "true_labels": dict(v["labels"])}
                for key, v in worst if v["mistimed"]]
    return {"kinds": out, "foot_conflict_frames": dict(conflicts), "worst_specs": examples}


def _overlay(base: dict, top: dict) -> dict:
    """``base`` with ``top``'s values put over it, table by table."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _overlay(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override the runs' priors config, e.g. modalities.foot_on_ground.contact_band=0.02 "
                         "(score the same priors as another modality would enforce them)")
    args = ap.parse_args(argv)

    from torchtrack.core import InputError, apply_overrides, atomic_write_json, load_config
    from torchtrack.data import load_groundtruth
    from torchtrack.priors import load_priors
    from torchtrack.retrieval.features import compute_features_from_poses
    from torchtrack.rig import Rig

    torch.set_num_threads(1)
    scene = Path(args.dataset) / "scene.json"
    if not scene.is_file():
        raise InputError(str(scene), None, "not found (needs the subject's proportions)")
    nominal = Rig.load()
    rig = nominal.with_proportions(json.loads(scene.read_text())["subject_scales"])
    gt = load_groundtruth(args.dataset)
    truth = torch.as_tensor(np.asarray(gt.pose), dtype=torch.float64)
    labels = list(gt.labels)
    fps = float(gt.fps)
    features = compute_features_from_poses(rig, truth[None].float(), fps)[0]          # (41, T) the truth's own
    result = {"dataset": str(Path(args.dataset).resolve()), "violated_above": VIOLATED, "strong_above": STRONG,
              "overrides": args.set, "runs": {}}
    for run in args.runs:
        run = Path(run)
        metrics = json.loads((run / "metrics.json").read_text())
        # the run's config over today's defaults (a key newer than the run is at its default, i.e. off)
        cfg = apply_overrides(_overlay(load_config(None, "priors.toml"), metrics.get("config", {}).get("priors", {})),
                              args.set)
        rows = {}
        k = 1
        while (run / f"iter{k}" / "priors.json").is_file():
            specs, meta = load_priors(run / f"iter{k}" / "priors.json")
            tracked = np.load(run / f"iter{k - 1}" / "poses.npz")["pose"]
            rows[f"iter{k}"] = score_iteration(rig, truth[:tracked.shape[0]], tracked, specs, cfg["modalities"],
                                               float(meta.get("fps", fps)), labels, features)
            print(run, k, json.dumps(rows[f"iter{k}"]["kinds"]), rows[f"iter{k}"]["foot_conflict_frames"],
                  flush=True)
            k += 1
        result["runs"][str(run)] = rows
    atomic_write_json(Path(args.out), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
