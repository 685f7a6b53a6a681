"""Print the paper's Table 1 for one run (or two: without and with noise, side by side) and write the figures:
the per-frame error of each iteration (Fig. 11), Δ^min with the hits for the first and the last iteration's
poses (Fig. 9) with the priors allocated from them, the tracking confidence per frame of every iteration, and pose
overlays on the images (Figs. 10, 12); the figures are also logged as TensorBoard images under RUN/tb/report. A
run without ground truth (a user's recording) gets what can be shown without it: Fig. 9, the priors' timelines,
the confidence and the tracked mesh drawn over every view."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", metavar="RUN", help="one or two run folders (e.g. RUN RUN_NOISE)")
    p.add_argument("--names", default=None, help="comma-separated column names (default: the folder names)")
    p.add_argument("--out", default=None, help="figure folder (default: RUN/report for each run)")
    p.add_argument("--frames", default=None, help="comma-separated frames for the overlays (default: the worst "
                                                  "initial-step frame of each segment)")
    p.add_argument("--templates", default=None, help="template database (default: assets/templates.json)")
    p.add_argument("--tau", type=float, default=None, help="τ for the Fig. 9 plots (default: the run's)")
    p.add_argument("--no-figures", action="store_true", help="only print the table")
    p.add_argument("--no-tb", action="store_true", help="do not also log the figures as TensorBoard images "
                                                        "(RUN/tb/report)")


def _groundtruth(doc: dict):
    """The ground truth of the run's data set (read only to report), or None (no data set, or one without it)."""
    from torchtrack.data import GROUNDTRUTH_FILE, load_groundtruth

    data_dir = doc.get("dataset")
    if not data_dir or not (Path(data_dir) / GROUNDTRUTH_FILE).is_file():
        return None
    return load_groundtruth(data_dir)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from torchtrack.core import InputError, atomic_write_json
    from torchtrack.report.table import (format_coverage, format_prior_effect, hit_coverage, load_metrics,
                                         plot_confidence, plot_errors, plot_priors, prior_effect, run_iterations,
                                         table1)

    if len(args.runs) > 2:
        raise InputError("RUN", " ".join(args.runs), "give one or two runs")
    docs = [load_metrics(r, scored=False) for r in args.runs]
    names = args.names.split(",") if args.names else [Path(r).name for r in args.runs]
    if len(names) != len(docs):
        raise InputError("--names", args.names, f"expected {len(docs)} names")
    if args.tau is not None and not 0 < args.tau < float("inf"):
        raise InputError("--tau", str(args.tau), "must be a positive number")
    if args.frames is not None:          # before any figure: every frame must be one that each run tracked
        try:
            wanted = [int(f) for f in args.frames.split(",")]
        except ValueError:
            raise InputError("--frames", args.frames, "expected comma-separated frame numbers") from None
        for run_dir, doc in zip(args.runs, docs):
            tracked = _tracked_frames(run_dir, doc)
            bad = [f for f in wanted if not 0 <= f < tracked]
            if bad:
                raise InputError("--frames", args.frames, f"frames {bad} outside 0..{tracked - 1} (the {tracked} "
                                                          f"frames {run_dir} tracked)")
    scored = [(n, d) for n, d in zip(names, docs) if d["iterations"]]
    if scored:
        print(table1(scored))
    for n, d in zip(names, docs):
        if not d["iterations"]:
            print(f"{n}: no ground truth, so no error rows")
        for c in d.get("confidence", []):
            print(f"{n}: iteration {c['iteration']}: confidence mean {c['mean']:.2f}, min {c['min']:.2f}; "
                  f"{c['lost_frames']} frames likely lost ({100 * c['lost_share']:.0f} %)")
    truths = [_groundtruth(doc) for doc in docs]
    for run_dir, doc, name, gt in zip(args.runs, docs, names, truths):
        out = Path(args.out) / name if args.out else Path(run_dir) / "report"
        rows = prior_effect(doc, run_dir) if doc["iterations"] else []
        if rows:   # where the priors acted and where not, against the initial step and the previous iteration
            print(f"\n{name}: error change where each prior kind acted (negative = better)")
            print(format_prior_effect(rows))
            atomic_write_json(out / "prior_effect.json", {"rows": rows})
        if doc.get("final_hits") is not None and gt is not None:   # the classification after the last iteration
            cov = hit_coverage(doc["final_hits"], gt.labels)
            print(f"\n{name}: classification after the last iteration: {format_coverage(cov)}")
            for label, hs in cov["reaching"].items():
                if label.startswith("balance"):
                    print(f"  hits reaching into '{label}': "
                          + ", ".join(f"{c} {a}-{b} ({n} frames)" for c, a, b, n in hs))
            atomic_write_json(out / "final_coverage.json", cov)
    if args.no_figures:
        return 0
    from torchtrack.data import load_dataset
    from torchtrack.pipeline import classify_poses, tracked_matching
    from torchtrack.report.sheet import contact_sheet
    from torchtrack.retrieval.database import load_database
    from torchtrack.export import run_rig
    from torchtrack.retrieval.io import plot_fig9

    db = load_database(args.templates)
    for run_dir, doc, name, gt in zip(args.runs, docs, names, truths):
        run_dir = Path(run_dir)
        out = Path(args.out) / name if args.out else run_dir / "report"
        labels = list(gt.labels) if gt is not None else None
        rig, _ = run_rig(run_dir)                                  # the run's subject (its data set's body.json)
        written = []
        if doc["iterations"]:
            written.append(plot_errors(doc, out / "fig11_error_per_frame.png", labels,
                                       title=f"{name}: error per frame"))
        if doc.get("confidence"):
            written.append(plot_confidence(doc, out / "confidence_per_frame.png", labels,
                                           title=f"{name}: tracking confidence per frame"))
        its = run_iterations(doc)
        run_retrieval = doc.get("config", {}).get("retrieval", {})
        tau = args.tau or run_retrieval.get("classify", {}).get("tau", 0.07)
        matching = tracked_matching(run_retrieval)               # as the run's loop did
        poses = {}
        for k in dict.fromkeys([its[0], its[-1]]):
            pz = np.load(run_dir / f"iter{k}" / "poses.npz")
            poses[k] = torch.as_tensor(pz["pose"])
            cls = classify_poses(rig, poses[k], float(pz["fps"]), db, float(tau), matching)
            print(f"{name}: Fig. 9 of iteration {k}'s poses: {len(cls.hits)} hits")
            written.append(plot_fig9(out / f"fig9_iter{k}.png", cls, np.asarray(labels) if labels else None,
                                     title=f"{name}: Δ^min of iteration {k}'s poses ({len(cls.hits)} hits, τ={tau})"))
            nxt = run_dir / f"iter{k + 1}" / "priors.json"
            if nxt.is_file():
                written.append(plot_priors(nxt, out / f"priors_from_iter{k}.png", poses[k].shape[0], labels,
                                           title=f"{name}: priors allocated from iteration {k} (used by {k + 1})"))
            used = run_dir / f"iter{k}" / "priors.json"
            if k == its[-1] and k > 0 and used.is_file():     # the last iteration: the priors it tracked with
                written.append(plot_priors(used, out / f"priors_used_by_iter{k}.png", poses[k].shape[0], labels,
                                           title=f"{name}: priors used by iteration {k} (from iteration {k - 1})"))
        if gt is not None:
            ds = load_dataset(doc["dataset"])
            first = doc["iterations"][0]
            frames = ([int(f) for f in args.frames.split(",")] if args.frames
                      else _worst_frames(first["per_frame_mm"], labels, first.get("frames", [0])[0]))
            overlay = {f"iteration {k}": rig.markers(poses[k].float()).double().numpy() for k in poses}
            written.append(contact_sheet(ds, gt.markers.numpy(), list(gt.marker_names), np.asarray(labels), frames,
                                         out / "fig10_overlays.png", scale=0.4, overlay=overlay))
            ds.close()
        elif doc.get("dataset") and Path(doc["dataset"]).is_dir():    # no ground truth: the track on the footage
            from torchtrack.pipeline import open_input
            from torchtrack.report.overlay import overlay_sheet

            ds, _ = open_input(doc["dataset"], log=lambda *a: None)
            with ds:
                T = poses[its[-1]].shape[0]
                frames = ([int(f) for f in args.frames.split(",")] if args.frames
                          else sorted({int(round(i * (T - 1) / 4)) for i in range(5)}))
                written.append(overlay_sheet(ds, rig, poses[its[-1]], frames,
                                             out / f"overlay_sheet_iter{its[-1]}.png"))
        for p in written:
            print(f"  wrote {p}")
        if not args.no_tb:
            _log_images(run_dir / "tb" / "report", written)
            print(f"  logged {len(written)} figures to TensorBoard: {run_dir / 'tb' / 'report'}")
    return 0


def _tracked_frames(run_dir, doc: dict) -> int:
    """How many frames a run tracked (its last iteration's poses.npz), for checking --frames; an InputError where
    the run has no finished iteration."""
    import numpy as np

    from torchtrack.core import InputError
    from torchtrack.report.table import run_iterations

    its = run_iterations(doc)
    if not its:
        raise InputError(str(Path(run_dir) / "metrics.json"), "iterations", "none finished: nothing to report")
    path = Path(run_dir) / f"iter{its[-1]}" / "poses.npz"
    try:
        with np.load(path) as z:
            return int(z["pose"].shape[0])
    except (OSError, KeyError, ValueError) as e:
        raise InputError(str(path), "pose", f"not readable ({e}): the run's poses") from None


def _log_images(tb_dir: Path, pngs: list) -> None:
    """The report's figures (overlays, error curves, Δ^min, priors) as TensorBoard images, one tag per file."""
    import numpy as np
    from PIL import Image
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(log_dir=str(tb_dir))
    try:
        for p in pngs:
            img = np.asarray(Image.open(p).convert("RGB"))
            w.add_image(f"report/{Path(p).stem}", img, 0, dataformats="HWC")
    finally:
        w.close()


def _worst_frames(per_frame, labels, first: int) -> list[int]:
    """The frame of largest initial-step error in each labelled segment (data-set frame numbers)."""
    import numpy as np

    e = np.asarray(per_frame)
    if labels is None:
        return [first + int(e.argmax())]
    lab = np.asarray(labels[first:first + e.size])
    return [first + int(np.flatnonzero(lab == k)[e[lab == k].argmax()]) for k in dict.fromkeys(lab.tolist())]
