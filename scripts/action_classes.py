"""Action classes (issue 22, step 4): which further DeepMimic motions the 41 relational features separate.

Every candidate clip (by default all installed ``humanoid3d_*`` clips other than the walk and run that train the
gait classes) becomes one class, or two for a clip performed with one side's limb (``name:R``: the clip as
recorded is ``nameR``, the mirrored clip ``nameL``; ``retrieval.database.parse_actions``). Their MTs are learned
as ``torchtrack templates build`` learns them (``[database] units_per_action`` varied clips each) and put
together with the six gait classes of the shipped database. Then, at each τ:

- **held-out clips**: ``--test`` varied clips per action, drawn from seeds ``[heldout_seed, 3 + i, k]`` that no
  training clip uses (a loopable clip tiled to 3 cycles, the whole sequence classified). DeepMimic has one clip
  per motion, so these are the same performance varied (cadence, time warp, amplitude, noise, proportions,
  mirroring), not another performer: the coverage is optimistic in the way the jog's is (docs/benchmark.md §8).
  Coverage = the share of the clip's 30 Hz columns labelled with the right class (and side);
- **false hits**: hits of an action class on another action's held-out clips, on the five held-out walking
  clips (``walker/``), or on the S4-synth ground truth (seeds 0, 101, 202, 303: walking, jogging, balancing);
  hits of the gait classes on the action clips are reported too;
- the gait classes' hits on the S4-synth ground truth, with and without the action classes (they must not change);
- the accepted set again with the leg rows left out of the matching, as the loop matches tracked passes
  (``[classify] tracked_ignore_features``; the loop adds those hits where the all-41 hits leave frames uncovered);
- a harder held-out set (``STRESS``: twice the variation of the training clips in cadence range, time warp,
  amplitude, noise and proportions), classified with the accepted set: how far the templates stretch;
- with ``--runs RUN ...`` (``torchtrack track`` outputs): every pass's tracked poses (``RUN/iter<k>/poses.npz``)
  classified as the loop classifies them (``pipeline.classify_poses``), with the gait classes alone and with the
  accepted set: the action classes' hits there, and whether the gait classes' hits stay the same (then the loop
  allocates the same priors and tracks the same poses).

Selection rule, fixed before measuring: at the default τ (``[classify] tau``), an action's classes enter the
default database when each covers ≥ ``--min-coverage`` (0.8) of its held-out clips on average and none of them
puts a hit on any other motion (the other actions' held-out clips, the walker clips, the S4-synth ground truth).
The rule is applied to all candidates together, then re-checked on the accepted set alone (a class can hit a
clip once the class that used to claim it has gone); a class that fails the re-check is dropped and the check
repeated.

Writes JSON (``--out``) and a figure of the confusion (share of each action's held-out columns per class) for the
candidates and for the accepted set (``--figure``).

Usage: .venv/bin/python scripts/action_classes.py --out action_classes.json --figure action_classes.png
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from tqdm import tqdm

from torchtrack.core import atomic_write_json, load_config
from torchtrack.retrieval.classify import classify_features
from torchtrack.retrieval.database import (
    ACTION_KIND_OFFSET, CLASS_NAMES, build_action_templates, generate_action_clip, load_database, parse_actions,
)
from torchtrack.retrieval.features import compute_relational_features
from torchtrack.retrieval.threads import intra_op_threads
from torchtrack.rig import Rig

GAIT_CLIPS = ("humanoid3d_walk", "humanoid3d_run")
SIDED = {"humanoid3d_kick": "R", "humanoid3d_punch": "R", "humanoid3d_spinkick": "R"}  # the limb that acts
S4_SEEDS = (0, 101, 202, 303)
STRESS = {"action_cadence": [0.7, 1.3], "time_warp_s": 0.08, "amplitude": 0.2, "noise_deg": 2.0, "proportion": 0.1}


def candidate_specs() -> list[str]:
    from torchtrack.motion.deepmimic import list_clips

    clips = [c for c in list_clips() if c.startswith("humanoid3d_") and c not in GAIT_CLIPS]
    return [f"{c}:{SIDED[c]}" if c in SIDED else c for c in clips]


def held_out_clips(actions, cfg, rig, n_test, heldout_seed):
    """{action name: [(features (41, T30), true class), ...]} from seeds no training clip uses."""
    from torchtrack.motion.motion import load_deepmimic

    out = {}
    for i, a in enumerate(tqdm(actions, desc="held-out clips")):
        base = load_deepmimic(a.clip, fps=cfg["fps"])
        rows = []
        for k in range(n_test):
            rng = np.random.default_rng([heldout_seed, ACTION_KIND_OFFSET + i, k])
            F, info, _, _, _ = generate_action_clip(a, base, rng, cfg, None if not a.side else bool(k % 2), rig)
            true = a.class_names[0] if not a.side else a.class_names[int(info["mirrored"])]
            rows.append((F, true))
        out[a.name] = rows
    return out


def other_motion(rig, cfg):
    """{name: features (41, T30)} of motions no action class may hit: the walker/ clips and S4-synth's ground truth."""
    from torchtrack.motion.deepmimic import list_clips
    from torchtrack.motion.motion import load_deepmimic, tile_cycles
    from torchtrack.retrieval.features import subsample_to_30hz
    from torchtrack.synth.generate import make_subject
    from torchtrack.synth.sequence import build_s4_motion

    out, fps = {}, cfg["fps"]
    for name in [c for c in list_clips() if c.startswith("walker/")]:
        m = tile_cycles(load_deepmimic(name, fps=fps), 4)
        with intra_op_threads(1):
            out[name] = subsample_to_30hz(compute_relational_features(rig.points(m.pose)[None], fps)[0], fps)
    s4 = load_config(None, "s4_synth.toml")
    for seed in S4_SEEDS:
        subject = make_subject(rig, s4, np.random.default_rng(seed))
        motion, _ = build_s4_motion(s4, subject.rig, np.random.default_rng(seed + 1))
        with intra_op_threads(1):
            pts = subject.rig.points(motion.pose)
        out[f"s4_synth_seed{seed}"] = subsample_to_30hz(compute_relational_features(pts[None], s4["fps"])[0],
                                                        float(s4["fps"]))
    return out


def classify30(templates, F30, tau, ignore=()):
    return classify_features(templates, F30, 30.0, tau, ignore)


def evaluate(templates, action_names, tests, negatives, tau, ignore=()):
    """Coverage, confusion and false hits of ``templates`` (gait + some action classes) at ``tau``; ``ignore``:
    feature numbers left out of the matching (the tracked passes' ``tracked_ignore_features``)."""
    names = [t.name for t in templates]
    class_action = {c: a for a, cs in action_names.items() for c in cs}
    report = {"coverage": {}, "confusion": {}, "false_hits": {c: [] for c in class_action if c in names},
              "gait_hits_on_actions": {}, "hits_on_others": {}}
    for a, rows in tests.items():
        conf = np.zeros(len(names) + 1)
        cov, gait = [], 0
        for k, (F, true) in enumerate(rows):
            res = classify30(templates, F, tau, ignore)
            lab = np.asarray(res.labels)
            cov.append(float(np.mean(lab == names.index(true))) if true in names else 0.0)
            for j in range(len(names)):
                conf[j] += float(np.mean(lab == j)) / len(rows)
            conf[-1] += float(np.mean(lab < 0)) / len(rows)
            for h in res.hits:
                c = h.class_name
                if c in CLASS_NAMES:
                    gait += 1
                elif class_action[c] != a:
                    report["false_hits"][c].append({"on": f"{a} held-out {k}", "start30": h.start30,
                                                    "end30": h.end30, "cost": round(h.cost, 4)})
        report["coverage"][a] = {"mean": float(np.mean(cov)), "min": float(np.min(cov)),
                                 "per_clip": [round(c, 3) for c in cov]}
        report["confusion"][a] = {n: round(float(v), 4) for n, v in zip(names + ["none"], conf) if v > 0}
        report["gait_hits_on_actions"][a] = gait
    for name, F in negatives.items():
        res = classify30(templates, F, tau, ignore)
        hits = [{"class": h.class_name, "start30": h.start30, "end30": h.end30, "cost": round(h.cost, 4)}
                for h in res.hits]
        report["hits_on_others"][name] = hits
        for h in hits:
            if h["class"] not in CLASS_NAMES:
                report["false_hits"][h["class"]].append({"on": name, **{k: h[k] for k in ("start30", "end30",
                                                                                           "cost")}})
    return report


def accepted_by_rule(report, action_names, min_coverage):
    """Actions whose classes all pass: mean coverage ≥ min_coverage, no false hit."""
    ok = []
    for a, cs in action_names.items():
        if a not in report["coverage"]:
            continue
        present = [c for c in cs if c in report["false_hits"]]
        if present and report["coverage"][a]["mean"] >= min_coverage and \
                not any(report["false_hits"][c] for c in present):
            ok.append(a)
    return ok


def gait_hits(templates, negatives, tau):
    return {n: [(h.class_name, h.start30, h.end30) for h in classify30(templates, F, tau).hits
                if h.class_name in CLASS_NAMES] for n, F in negatives.items() if n.startswith("s4_synth")}


def tracked_runs(runs, gait, chosen, rcfg, tau):
    """{run: {iter<k>: {"action_hits": [...], "gait_hits_unchanged": bool, "hits": n}}} (``--runs``)."""
    from pathlib import Path
    from types import SimpleNamespace

    from torchtrack.pipeline import classify_poses, tracked_matching

    rig = Rig.load()
    matching = tracked_matching(rcfg)
    out = {}
    for run in runs:
        rows = {}
        for it in sorted(Path(run).glob("iter*/poses.npz")):
            with np.load(it) as z:
                pose, fps = torch.as_tensor(z["pose"], dtype=torch.float64), float(z["fps"])
            a = classify_poses(rig, pose, fps, SimpleNamespace(templates=gait), tau, matching)
            b = classify_poses(rig, pose, fps, SimpleNamespace(templates=gait + chosen), tau, matching)
            key = [(h.class_name, h.start, h.end) for h in a.hits]
            rows[it.parent.name] = {
                "hits": len(b.hits),
                "action_hits": [{"class": h.class_name, "start": h.start, "end": h.end, "cost": round(h.cost, 4)}
                                for h in b.hits if h.class_name not in CLASS_NAMES],
                "gait_hits_unchanged": [(h.class_name, h.start, h.end) for h in b.hits
                                        if h.class_name in CLASS_NAMES] == key}
        if not rows:
            raise SystemExit(f"--runs: no iter*/poses.npz under {run}")
        out[str(run)] = rows
    return out


def plot_confusion(panels, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(8 * len(panels), 7), squeeze=False)
    for ax, (title, rep) in zip(axes[0], panels):
        rows = list(rep["confusion"])
        cols = sorted({c for r in rows for c in rep["confusion"][r]},
                      key=lambda c: (c == "none", c in CLASS_NAMES, c))
        M = np.array([[rep["confusion"][r].get(c, 0.0) for c in cols] for r in rows])
        ax.imshow(M, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(cols)), cols, rotation=70, fontsize=8)
        ax.set_yticks(range(len(rows)), [f"{r} ({100 * rep['coverage'][r]['mean']:.0f} %)" for r in rows],
                      fontsize=8)
        for i in range(len(rows)):
            for j in range(len(cols)):
                if M[i, j] >= 0.005:
                    ax.text(j, i, f"{100 * M[i, j]:.0f}", ha="center", va="center", fontsize=6,
                            color="k" if M[i, j] > 0.6 else "w")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("class labelling the columns")
    axes[0][0].set_ylabel("held-out clips of (coverage by the right class)")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    import os
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="action_classes.json")
    ap.add_argument("--figure", default=None, help="confusion figure (PNG)")
    ap.add_argument("--actions", nargs="*", default=None, help="candidate 'clip[:R|L]' (default: all others)")
    ap.add_argument("--test", type=int, default=8, help="held-out clips per action")
    ap.add_argument("--heldout-seed", type=int, default=1000, help="first seed element of the held-out clips")
    ap.add_argument("--taus", type=float, nargs="*", default=[0.05, 0.07, 0.10])
    ap.add_argument("--min-coverage", type=float, default=0.8)
    ap.add_argument("--runs", nargs="*", default=[], help="tracked runs whose passes to classify with both sets")
    ap.add_argument("--units", type=int, default=None, help="training units per action (default: the config's)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    rcfg = load_config(None, "retrieval.toml")
    cfg = {**rcfg["database"], **rcfg["templates"]}
    if args.units is not None:
        cfg["units_per_action"] = args.units
    if args.heldout_seed == cfg["seed"]:
        raise SystemExit("--heldout-seed must differ from the training seed")
    tau0 = float(rcfg["classify"]["tau"])
    taus = sorted(set(args.taus) | {tau0})
    rig = Rig.load(dtype=torch.float64)
    actions = parse_actions(args.actions if args.actions is not None else candidate_specs(), "--actions", None)
    action_names = {a.name: a.class_names for a in actions}
    gait = load_database().templates[: len(CLASS_NAMES)]
    assert [t.name for t in gait] == list(CLASS_NAMES)
    learned, _ = build_action_templates(rig, {**cfg, "actions": [a.spec for a in actions]},
                                        lambda m: tqdm.write("  " + m))
    tests = held_out_clips(actions, cfg, rig, args.test, args.heldout_seed)
    negatives = other_motion(rig, cfg)

    out = {"config": {"candidates": [a.spec for a in actions],
                      "units_per_action": cfg["units_per_action"], "action_cadence": cfg["action_cadence"],
                      "test_clips_per_action": args.test, "heldout_seed": args.heldout_seed,
                      "min_coverage": args.min_coverage, "default_tau": tau0},
           "templates": {t.name: {"columns": t.n_columns, "error": t.info["errors"][-1], "priors": len(t.priors)}
                         for t in learned},
           "all_candidates": {}, "rounds": []}
    for tau in tqdm(taus, desc="τ"):
        out["all_candidates"][f"tau={tau}"] = evaluate(gait + learned, action_names, tests, negatives, tau)
    accepted = accepted_by_rule(out["all_candidates"][f"tau={tau0}"], action_names, args.min_coverage)
    while True:
        chosen = [t for t in learned if any(t.name in action_names[a] for a in accepted)]
        rep = evaluate(gait + chosen, action_names, tests, negatives, tau0)
        still = accepted_by_rule(rep, action_names, args.min_coverage)
        out["rounds"].append({"actions": list(accepted), "passing": still})
        if still == accepted:
            break
        accepted = still
    out["accepted"] = [a.spec for a in actions if a.name in accepted]
    chosen = [t for t in learned if any(t.name in action_names[a] for a in accepted)]
    out["accepted_set"] = {f"tau={tau}": evaluate(gait + chosen, action_names, tests, negatives, tau) for tau in taus}
    ignore = rcfg["classify"]["tracked_ignore_features"]
    out["accepted_set_tracked_matching"] = {f"tau={tau0}": evaluate(gait + chosen, action_names, tests, negatives,
                                                                    tau0, ignore)}
    stress = held_out_clips(actions, {**cfg, **STRESS}, rig, args.test, args.heldout_seed + 1)
    out["accepted_set_stress"] = {"variation": STRESS, f"tau={tau0}": evaluate(gait + chosen, action_names, stress,
                                                                               {}, tau0)}
    out["accepted_pass_tracked_matching"] = accepted_by_rule(out["accepted_set_tracked_matching"][f"tau={tau0}"],
                                                             action_names, args.min_coverage) == accepted
    g0, g1 = gait_hits(gait, negatives, tau0), gait_hits(gait + chosen, negatives, tau0)
    out["s4_synth_gait_hits_unchanged"] = g0 == g1
    out["s4_synth_gait_hits"] = {k: len(v) for k, v in g0.items()}
    if args.runs:
        out["tracked_runs"] = tracked_runs(args.runs, gait, chosen, rcfg, tau0)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    atomic_write_json(args.out, out, indent=1)
    key = f"tau={tau0}"
    for a in action_names:
        c_all = out["all_candidates"][key]["coverage"][a]["mean"]
        fh = sum(len(out["all_candidates"][key]["false_hits"][c]) for c in action_names[a])
        st = out["accepted_set_stress"][key]
        s_cov = f"{100 * st['coverage'][a]['mean']:5.1f} %" if a in accepted else "  -  "
        s_fh = sum(len(st["false_hits"].get(c, [])) for c in action_names[a])
        print(f"{a:18s} coverage {100 * c_all:5.1f} %  false hits {fh:3d}  "
              f"{'accepted' if a in accepted else '        '}  stressed: coverage {s_cov}, false hits {s_fh}")
    print(f"accepted: {out['accepted']}; S4-synth gait hits unchanged: {out['s4_synth_gait_hits_unchanged']}; "
          f"the accepted set passes under the tracked passes' matching: {out['accepted_pass_tracked_matching']}")
    for run, rows in out.get("tracked_runs", {}).items():
        for it, r in rows.items():
            print(f"{run} {it}: {len(r['action_hits'])} action hits, gait hits unchanged: {r['gait_hits_unchanged']}")
    if args.figure:
        panels = [(f"all {len(actions)} candidates, τ = {tau0}", out["all_candidates"][key])]
        if accepted and len(accepted) < len(actions):
            panels.append((f"the accepted set, τ = {tau0}", out["accepted_set"][key]))
        if accepted:
            panels.append((f"the accepted set on harder held-out clips (twice the variation), τ = {tau0}",
                           out["accepted_set_stress"][key]))
        plot_confusion(panels, args.figure)
        print(f"wrote {args.figure}")
    print(f"wrote {args.out} in {out['seconds']:.0f} s")


if __name__ == "__main__":
    main()
