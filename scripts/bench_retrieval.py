"""Retrieval benchmark (issue 4): speed, torch DTW vs librosa, and classification quality.

Writes one JSON (default bench_retrieval.json) with
- speed: features (points -> 41 Boolean rows, capture rate) and Δ_p for the database's classes over 1257 frames at
  60 Hz (target: features + Δ <= 100 ms), plus the rest of classification (hits, backtracking) and the forward
  kinematics that turns poses into points (reported apart, it belongs to the rig);
- dtw_vs_librosa: the same cost matrices through ``subsequence_dtw`` and ``librosa.sequence.dtw(subseq=True)``:
  max |ΔD| over finite cells, whether the +inf patterns agree, times and the ratio;
- s4_synth: on the ground-truth motion of the default S4-synth (rebuilt with ``build_s4_motion``, no rendering):
  per τ, the fraction of walking / jogging frames covered by hits of the right kind (walk vs jog) and of the
  right starting foot (the ground-truth lift nearest to the hit's start, within 0.1 s, is of the class's foot;
  lifts from the feet's heights and speeds, ``classify.contact_lifts``), hits overlapping / starting inside
  balancing and the balancing frames they cover, walk2jog hits, every hit; plus the ground-truth lifts and the
  bound on coverage by whole two-step units that stay out of balancing (``unit_bound``);
- negatives: hits on the other DeepMimic clips (dance, kick, punch, spin, ...) and on the held-out walker/
  walking clips, per τ; ``false_hits`` leaves out a clip's own action classes (docs/retrieval.md §4), so on the
  walker clips it counts the walking hits too.

Usage: .venv/bin/python scripts/bench_retrieval.py [--out FILE] [--templates FILE] [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from torchtrack.retrieval.classify import (
    classify_features, compute_delta_functions, contact_lifts, starting_foot_ok,
)
from torchtrack.retrieval.database import find_lifts, load_database
from torchtrack.retrieval.dtw import subsequence_dtw
from torchtrack.retrieval.features import (
    POINT_NAMES, compute_relational_features, feature_number, subsample_to_30hz,
)
from torchtrack.retrieval.threads import intra_op_threads
from torchtrack.rig import Rig

TAUS = [0.05, 0.06, 0.07, 0.08, 0.10, 0.12, 0.15]
KIND_OF = {"walk2StepsL": "walk", "walk2StepsR": "walk", "jog2StepsL": "jog", "jog2StepsR": "jog",
           "walk2jogL": "walk2jog", "walk2jogR": "walk2jog"}


def timed(fn, repeats):
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def s4_motion():
    from torchtrack.core import load_config
    from torchtrack.synth.generate import make_subject
    from torchtrack.synth.sequence import build_s4_motion

    cfg = load_config(None, "s4_synth.toml")
    seed = int(cfg["seed"])
    subject = make_subject(Rig.load(), cfg, np.random.default_rng(seed))
    motion, labels = build_s4_motion(cfg, subject.rig, np.random.default_rng(seed + 1))
    return motion, np.asarray(labels)


def bench_speed(rig, db, pose, fps, repeats):
    with intra_op_threads(1):
        t_fk, pts = timed(lambda: rig.points(pose), repeats)
    t_feat, F = timed(lambda: compute_relational_features(pts[None], fps)[0], repeats)
    F30 = subsample_to_30hz(F, fps)
    t_delta, _ = timed(lambda: compute_delta_functions(db.templates, F30), repeats)
    t_cls, res = timed(lambda: classify_features(db.templates, F, fps, 0.07), repeats)
    return {"n_frames": int(pose.shape[0]), "fps": fps, "n_frames_30hz": int(F30.shape[-1]),
            "template_columns": [int(t.expanded()[0].shape[1]) for t in db.templates],
            "features_ms": 1000 * t_feat, "n_classes": len(db.templates), "delta_all_classes_ms": 1000 * t_delta,
            "features_plus_delta_ms": 1000 * (t_feat + t_delta), "target_ms": 100.0,
            "classify_total_ms (delta + hits + backtracking)": 1000 * t_cls,
            "forward_kinematics_ms (rig.points, not part of the target)": 1000 * t_fk,
            "timing": f"best of {repeats}, single intra-op thread"}, res


def bench_librosa(db, F30, repeats):
    import librosa

    out = compute_delta_functions(db.templates, F30)
    costs = [c.numpy() for c in out["costs"]]
    steps, weights = np.array([[1, 1], [1, 2], [2, 1]]), np.array([1.0, 1.0, 2.0])
    librosa.sequence.dtw(C=costs[0], subseq=True, step_sizes_sigma=steps, weights_mul=weights,
                         backtrack=False)   # numba warm-up

    def run_librosa():
        return [librosa.sequence.dtw(C=c, subseq=True, step_sizes_sigma=steps, weights_mul=weights, backtrack=False)
                for c in costs]

    def run_torch():
        with intra_op_threads(1):
            return [subsequence_dtw(torch.from_numpy(c)) for c in costs]

    n_max = max(c.shape[0] for c in costs)
    padded = torch.zeros(len(costs), n_max, costs[0].shape[1], dtype=torch.float64)
    for p, c in enumerate(costs):
        padded[p, : c.shape[0]] = torch.from_numpy(c)

    def run_torch_batched():
        with intra_op_threads(1):
            return subsequence_dtw(padded)

    t_l, D_l = timed(run_librosa, repeats)
    t_t, D_t = timed(run_torch, repeats)
    t_b, D_b = timed(run_torch_batched, repeats)
    batched_equal = all(np.array_equal(D_b[p, : c.shape[0]].numpy(), d) for p, (c, d) in enumerate(zip(costs, D_l)))
    err, same_inf = 0.0, True
    for a, b in zip(D_t, D_l):
        a = a.numpy()
        same_inf &= bool(np.array_equal(np.isinf(a), np.isinf(b)))
        fin = np.isfinite(b)
        err = max(err, float(np.abs(a[fin] - b[fin]).max()))
    return {"cost_shapes": [list(c.shape) for c in costs], "max_abs_diff": err, "inf_pattern_equal": same_inf,
            "bitwise_equal": all(np.array_equal(a.numpy(), b) for a, b in zip(D_t, D_l)),
            "torch_ms": 1000 * t_t, "librosa_ms": 1000 * t_l, "librosa_over_torch": t_l / t_t,
            "torch_batched_ms": 1000 * t_b, "librosa_over_torch_batched": t_l / t_b,
            "torch_batched_bitwise_equal": batched_equal,
            "note": "librosa (numba, compiled once before timing) one matrix at a time; torch loops over the "
                    "template rows, vectorised over the sequence, one matrix at a time (torch_ms) or all "
                    "padded into one batch as the classifier runs it (torch_batched_ms); the same cost matrices"}


def hit_feet_ok_by_features(hits, F30, tol=3):
    """The old heuristic, reported for comparison only: a lift (footHighVel rising edge after 3 zero columns) of
    the class's foot within ±tol 30 Hz columns of the hit's start and no lift of the other foot closer. It misses
    the brief contacts of the walk-to-jog change, where the foot never slows for 3 columns."""
    lifts = {s: np.asarray(find_lifts(F30[feature_number(f) - 1]))
             for s, f in (("R", "footRHighVel"), ("L", "footLHighVel"))}
    ok = []
    for h in hits:
        side, other = h.class_name[-1], "L" if h.class_name[-1] == "R" else "R"
        d = np.abs(lifts[side] - h.start30).min() if len(lifts[side]) else 99
        d_o = np.abs(lifts[other] - h.start30).min() if len(lifts[other]) else 99
        ok.append(bool(d <= tol and d <= d_o))
    return ok


FOOT_TOLERANCE_S = 0.1   # a hit's start may lie this far from the lift that opens its unit (3 columns at 30 Hz)


def ground_truth_lifts(points, fps):
    """Lift-off capture frames of each foot from the ground-truth points (T, 24, 3) (``classify.contact_lifts``):
    the foot's height is the lower of its ankle and toes points, its speed the lower of their speeds."""
    P = points.detach().cpu().numpy()
    idx = {n: i for i, n in enumerate(POINT_NAMES)}
    out = {}
    for S, s in (("L", "l"), ("R", "r")):
        a, t = P[:, idx[s + "ankle"]], P[:, idx[s + "toes"]]
        speed = np.minimum(*(np.linalg.norm(np.gradient(x, axis=0), axis=1) * fps for x in (a, t)))
        out[S] = contact_lifts(np.minimum(a[:, 2], t[:, 2]), speed, fps)
    return out


def unit_bound(lifts, truth):
    """Upper bound on coverage by complete two-step units that stay out of balancing: the frames of each kind
    inside some ground-truth unit (a lift of one foot to the next lift of the same foot, [a, b)) that overlaps no
    'balance' frame. Frames after the last such unit (e.g. the first half of a step that the slow-down into
    balancing completes) cannot be covered by a whole-unit hit without the hit running into balancing."""
    bal = truth == "balance"
    inside = np.zeros(len(truth), dtype=bool)
    for ls in lifts.values():
        for a, b in zip(ls[:-1], ls[1:]):
            if not bal[a:b].any():
                inside[a:b] = True
    out = {}
    for kind in ("walk", "jog"):
        m = np.nonzero(truth == kind)[0]
        out[f"{kind}_frames"] = int(len(m))
        out[f"{kind}_max_coverage_by_units_outside_balance"] = float(inside[m].mean())
        left = m[~inside[m]]
        out[f"{kind}_frames_outside_such_units"] = [[int(r[0]), int(r[-1])] for r in
                                                    np.split(left, np.nonzero(np.diff(left) > 1)[0] + 1) if len(r)]
    return out


def coverage_report(res, truth, F30, lifts):
    """Coverage of the walking / jogging frames by hits of the right kind and of the right starting foot: the
    ground-truth lift nearest to a hit's start (within FOOT_TOLERANCE_S) is of the class's foot."""
    T = len(truth)
    right = starting_foot_ok(res.hits, lifts, int(round(FOOT_TOLERANCE_S * res.fps)))
    strict = np.full(T, "", dtype=object)      # kind of the right-footed hit covering a frame
    anyk = np.full(T, "", dtype=object)
    for h, ok in zip(res.hits, right):         # hits are in increasing cost: the first claim wins
        sl = slice(h.start, h.end + 1)
        free = anyk[sl] == ""
        anyk[sl][free] = KIND_OF.get(h.class_name, "other")
        if ok:
            f2 = strict[sl] == ""
            strict[sl][f2] = KIND_OF.get(h.class_name, "other")
    out = {}
    for kind in ("walk", "jog"):
        m = truth == kind
        out[f"{kind}_covered_right_kind_and_foot"] = float((strict[m] == kind).mean())
        out[f"{kind}_covered_right_kind"] = float((anyk[m] == kind).mean())
        out[f"{kind}_covered_right_kind_or_walk2jog"] = float(np.isin(anyk[m], [kind, "walk2jog"]).mean())
    m = truth == "walk2jog"
    out["walk2jog_segment_labelled_walk2jog"] = float((anyk[m] == "walk2jog").mean()) if m.any() else None
    bal = truth == "balance"
    out["hits_overlapping_balance"] = int(sum(bal[h.start: h.end + 1].any() for h in res.hits))
    out["hits_starting_in_balance"] = int(sum(bool(bal[h.start]) for h in res.hits))
    out["balance_frames_covered"] = int((anyk[bal] != "").sum())
    out["hits"] = len(res.hits)
    out["hits_wrong_foot"] = int(sum(not ok for ok in right))
    out["hits_wrong_foot_by_feature_lifts (old heuristic)"] = int(sum(not ok for ok in hit_feet_ok_by_features(
        res.hits, F30)))
    out["hits_list"] = [{**h.to_dict(), "foot_ok": ok} for h, ok in zip(res.hits, right)]
    out["walk2jog_hits"] = [h.to_dict() for h in res.hits if KIND_OF.get(h.class_name) == "walk2jog"]
    w2j = np.nonzero(truth == "walk2jog")[0]
    out["walk2jog_segment_frames"] = [int(w2j[0]), int(w2j[-1])] if len(w2j) else None
    return out


def negatives(rig, db, fps, taus, quick):
    from torchtrack.motion.deepmimic import list_clips
    from torchtrack.motion.motion import load_deepmimic, tile_cycles

    out = {}
    clips = [c for c in list_clips() if c not in ("humanoid3d_walk", "humanoid3d_run")]
    if quick:
        clips = clips[::3]
    for name in clips:
        m = load_deepmimic(name, fps=fps)
        if m.meta.get("loop") and m.duration < 4.0:
            m = tile_cycles(m, int(np.ceil(4.0 / max(m.duration, 0.1))))
        with intra_op_threads(1):
            F = compute_relational_features(rig.points(m.pose)[None], fps)[0]
        row = {"frames": m.n_frames}
        for tau in taus:
            res = classify_features(db.templates, F, fps, tau)
            counts = {}
            for h in res.hits:
                counts[h.class_name] = counts.get(h.class_name, 0) + 1
            own = name.removeprefix("humanoid3d_")       # an action class of the clip itself is no false hit
            foreign = sum(n for c, n in counts.items() if c not in (own, own + "L", own + "R"))
            row[f"tau={tau}"] = {"hits": len(res.hits), "false_hits": foreign, "by_class": counts,
                                 "frames_labelled": float((res.labels >= 0).mean())}
        out[name] = row
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_retrieval.json")
    ap.add_argument("--templates", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="fewer τ values and negative clips")
    args = ap.parse_args()

    rig = Rig.load(dtype=torch.float64)
    db = load_database(args.templates)
    motion, truth = s4_motion()
    fps = float(motion.fps)
    speed, _ = bench_speed(rig, db, motion.pose, fps, args.repeats)
    with intra_op_threads(1):
        pts = rig.points(motion.pose)
    F = compute_relational_features(pts[None], fps)[0]
    F30 = subsample_to_30hz(F, fps)
    lifts = ground_truth_lifts(pts, fps)
    report = {"machine": {"cpu_threads": torch.get_num_threads(), "python": platform.python_version(),
                          "torch": torch.__version__},
              "speed": speed, "dtw_vs_librosa": bench_librosa(db, F30, args.repeats),
              "s4_synth_ground_truth_lifts": {k: [int(t) for t in v] for k, v in lifts.items()},
              "s4_synth_unit_bound": unit_bound(lifts, truth), "s4_synth": {}}
    taus = [0.05, 0.07, 0.10, 0.15] if args.quick else TAUS
    for tau in taus:
        res = classify_features(db.templates, F, fps, tau)
        report["s4_synth"][f"tau={tau}"] = coverage_report(res, truth, F30, lifts)
    report["negatives"] = negatives(rig, db, fps, taus, args.quick)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    s = report["speed"]
    print(f"features + Δ ({s['n_classes']} classes, {s['n_frames']} frames): {s['features_plus_delta_ms']:.1f} ms "
          f"(features {s['features_ms']:.1f}, Δ {s['delta_all_classes_ms']:.1f}); "
          f"librosa/torch DTW time ratio {report['dtw_vs_librosa']['librosa_over_torch']:.2f} (batched "
          f"{report['dtw_vs_librosa']['librosa_over_torch_batched']:.2f}), "
          f"max |ΔD| {report['dtw_vs_librosa']['max_abs_diff']:.1e}")
    for k, v in report["s4_synth"].items():
        print(f"S4 {k}: walk {v['walk_covered_right_kind_and_foot']:.3f} jog {v['jog_covered_right_kind_and_foot']:.3f}"
              f" (kind only: {v['walk_covered_right_kind']:.3f} / {v['jog_covered_right_kind']:.3f}; with walk2jog "
              f"{v['walk_covered_right_kind_or_walk2jog']:.3f} / {v['jog_covered_right_kind_or_walk2jog']:.3f}), "
              f"balance hits {v['hits_overlapping_balance']} (starting there {v['hits_starting_in_balance']}, "
              f"{v['balance_frames_covered']} frames), hits {v['hits']}, wrong foot {v['hits_wrong_foot']}")
    ub = report["s4_synth_unit_bound"]
    print(f"S4 bound by whole units outside balancing: walk {ub['walk_max_coverage_by_units_outside_balance']:.3f}"
          f" jog {ub['jog_max_coverage_by_units_outside_balance']:.3f} (jog frames outside such units: "
          f"{ub['jog_frames_outside_such_units']})")
    for name, row in report["negatives"].items():
        print(f"{name:28s} " + "  ".join(f"{k}: {v['hits']} hits, {v['false_hits']} false"
                                         for k, v in row.items() if k.startswith("tau")))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
