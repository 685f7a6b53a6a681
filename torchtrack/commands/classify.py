"""Classify a motion with the motion templates (docs/retrieval.md §5; Baak et al. 2009, Sect. 3.2).

INPUT is a ``groundtruth.npz`` (or its data-set folder) or a tracking run's ``poses.npz``: ``pose (T, P)``,
``param_names``, ``fps`` (and a run's ``frames``: hit frames are then data-set frame numbers). Features are computed from the poses through the nominal rig. Writes, for
``--out STEM`` (a trailing .json is dropped): STEM.json (hits with class/start/end/cost in capture frames, tau,
per-frame labels, the MT priors transferred along each hit), STEM.npz (Δ_p, Δ^min, Δ^arg), STEM_fig9.png
(Δ^min with the hits, like the paper's Fig. 9) and STEM_fig4.png (a quantized MT with its priors, Fig. 4).
``--tracked`` classifies as the loop of ``torchtrack track --iterations`` classifies a tracked pass
(``[classify] tracked_ignore_features`` left out of the cost, and ``tracked_hybrid``); the default matches on
all 41 features, as for mocap."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from torchtrack.core import apply_overrides, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="groundtruth.npz, a data-set folder holding one, or a run's poses.npz")
    p.add_argument("--out", required=True, help="output stem: writes STEM.json, STEM.npz, STEM_fig9.png, "
                                                "STEM_fig4.png")
    p.add_argument("--templates", default=None, help="template database JSON (default: the config's, i.e. the "
                                                     "shipped assets/templates.json)")
    p.add_argument("--tau", type=float, default=None, help="hit threshold τ (default: the config's)")
    p.add_argument("--mt-class", default=None, help="class whose MT Fig. 4 shows (default: most hits)")
    p.add_argument("--config", default=None, help="TOML config (default: configs/retrieval.toml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--tracked", action="store_true",
                   help="classify as the loop does a tracked pass: without [classify] tracked_ignore_features "
                        "(and with tracked_hybrid when on)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs")


EXPECTED = ("expected a ground truth (groundtruth.npz of a data set, or the data-set folder) or a tracking run's "
            "poses (RUN/iter<k>/poses.npz from `torchtrack track`)")


def read_input(path, param_names: tuple) -> dict:
    """``read_pose_file`` of INPUT, with an InputError saying what ``classify`` takes where INPUT is of another kind
    (a run folder, a folder without either file, a markers.npz, any file that is not such an .npz)."""
    import zipfile

    from torchtrack.core import InputError
    from torchtrack.retrieval.io import read_pose_file

    p = Path(path)
    if p.is_dir():
        if not any((p / n).is_file() for n in ("groundtruth.npz", "poses.npz")):
            iters = sorted(int(q.name[4:]) for q in p.glob("iter*")
                           if q.name[4:].isdigit() and (q / "poses.npz").is_file())
            if iters:
                raise InputError(str(p), None, f"a tracking run folder: give one of its iterations' poses, e.g. "
                                               f"{p / f'iter{iters[-1]}' / 'poses.npz'} (the last)")
            raise InputError(str(p), None, f"holds no groundtruth.npz or poses.npz: {EXPECTED}")
    elif p.is_file() and not zipfile.is_zipfile(p):
        raise InputError(str(p), None, f"not an .npz file: {EXPECTED}")
    try:
        return read_pose_file(p, param_names)
    except InputError as e:
        if e.problem == "missing field" or e.problem.startswith("not a readable .npz"):
            markers = e.field == "pose" and p.name == "markers.npz"
            hint = " (a markers file: its poses.npz is beside it)" if markers else ""
            raise InputError(e.source, e.field, f"{e.problem}{hint}: {EXPECTED}") from None
        raise


def run(args: argparse.Namespace) -> int:
    import torch

    from torchtrack.core import InputError
    from torchtrack.pipeline import TrackedMatching, classify_poses, tracked_matching
    from torchtrack.retrieval.database import load_database
    from torchtrack.retrieval.io import plot_fig4, plot_fig9, write_classification
    from torchtrack.retrieval.priors import transfer_all_priors
    from torchtrack.rig import Rig

    cfg = apply_overrides(load_config(args.config, "retrieval.toml"), args.set)
    tau = float(args.tau if args.tau is not None else cfg["classify"]["tau"])
    if not tau > 0:
        raise InputError("--tau", None, f"must be positive, got {tau}")
    tpath = args.templates or (None if cfg["classify"]["templates"] == "default" else cfg["classify"]["templates"])
    stem = Path(args.out)
    if stem.suffix == ".json":
        stem = stem.with_suffix("")
    outputs = [stem.with_suffix(".json"), stem.with_suffix(".npz"), stem.with_name(stem.name + "_fig9.png"),
               stem.with_name(stem.name + "_fig4.png")]
    source = Path(args.input).resolve()
    if any(o.resolve() == source for o in outputs):
        raise InputError("--out", args.out, f"would overwrite the input {args.input}")
    matching = tracked_matching(cfg) if args.tracked else TrackedMatching()
    rig = Rig.load(dtype=torch.float64)
    data = read_input(args.input, tuple(rig.param_names))
    db = load_database(tpath)
    t0 = time.perf_counter()
    result = classify_poses(rig, data["pose"], data["fps"], db, tau, matching)
    dt = time.perf_counter() - t0
    priors = transfer_all_priors(result.hits, db.templates)

    written = write_classification(stem, result, {"input": data["source"], "templates": str(tpath or "default"),
                                                  **matching.to_dict()},
                                   priors, data["first_frame"])
    if not args.no_figures:
        written.append(plot_fig9(stem.with_name(stem.name + "_fig9.png"), result, data.get("labels"),
                                 title=f"{Path(data['source']).name}: Δ^min, τ = {tau}"))
        counts = {n: sum(h.class_name == n for h in result.hits) for n in db.class_names}
        name = args.mt_class or max(db.class_names, key=lambda n: counts[n])
        try:
            mt = db[name]
        except KeyError:
            raise InputError("--mt-class", name, f"not a class of the database: {db.class_names}") from None
        written.append(plot_fig4(stem.with_name(stem.name + "_fig4.png"), mt))
    by_class = {}
    for h in result.hits:
        by_class[h.class_name] = by_class.get(h.class_name, 0) + 1
    print(f"{data['source']}: {data['pose'].shape[0]} frames at {data['fps']:g} fps, {len(result.hits)} hits (τ = {tau}) "
          f"in {1000 * dt:.0f} ms: " + (", ".join(f"{k} {v}" for k, v in by_class.items()) or "none"))
    for p in written:
        print(f"  wrote {p}")
    return 0
