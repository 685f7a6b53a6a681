"""Write a contact-sheet PNG: all views of a few frames of a data set or a recording, with the ground-truth
markers (where the data set has them) and, with ``--run``, a run's tracked markers and mesh outline drawn."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="data-set folder (with groundtruth.npz) or recording folder")
    p.add_argument("--out", default=None, help="PNG path (default: DATASET/contact_sheet.png, or RUN/sheet_iter<K>.png)")
    p.add_argument("--run", default=None, metavar="RUN", help="a tracking run of this data set: draw its markers "
                                                              "and mesh outline")
    p.add_argument("--iteration", type=int, default=None, metavar="K", help="the run's iteration (default: last)")
    p.add_argument("--frames", default=None, help="comma-separated frames (default: 2 from each segment, or 5 "
                                                  "evenly spaced frames without labels)")
    p.add_argument("--per-segment", type=int, default=2, help="frames per segment when --frames is not given")
    p.add_argument("--scale", type=float, default=0.5, help="image scale in the sheet")


def run(args: argparse.Namespace) -> int:
    from torchtrack.core import InputError
    from torchtrack.data import GROUNDTRUTH_FILE, load_groundtruth
    from torchtrack.pipeline import open_input
    from torchtrack.report.sheet import contact_sheet, mesh_outlines, pick_frames

    if not args.scale > 0 or args.scale != args.scale or args.scale == float("inf"):
        raise InputError("--scale", str(args.scale), "must be a positive number (the images' scale in the sheet)")
    if args.per_segment < 1:
        raise InputError("--per-segment", str(args.per_segment), "must be at least 1")
    frames = None
    if args.frames is not None:
        try:
            frames = [int(f) for f in args.frames.split(",")]
        except ValueError:
            raise InputError("--frames", args.frames, "expected comma-separated frame numbers") from None
    ds, rig = open_input(args.dataset, log=lambda *a: None)
    with ds:
        gt_markers, names, labels = None, list(rig.marker_names), None
        if (Path(args.dataset) / GROUNDTRUTH_FILE).is_file():
            gt = load_groundtruth(args.dataset)
            gt_markers, names, labels = gt["markers"], list(gt["marker_names"]), gt["labels"]
        if frames is None:
            frames = (pick_frames(labels, args.per_segment) if labels is not None
                      else [int(round(k * (ds.n_frames - 1) / 4)) for k in range(5)])
        bad = [f for f in frames if not 0 <= f < ds.n_frames]
        if bad:
            raise InputError("--frames", args.frames, f"frames {bad} outside 0..{ds.n_frames - 1} (the data set's "
                                                      f"{ds.n_frames} frames)")
        overlay, outlines = None, None
        out = Path(args.out) if args.out else Path(args.dataset) / "contact_sheet.png"
        if args.run is not None:
            from torchtrack.export import load_run_poses

            k = args.iteration if args.iteration is not None else _last_iteration(Path(args.run))
            data = load_run_poses(args.run, k, rig)          # checked: the iteration exists, names, finite poses
            path, pose = data.path, data.pose.double()
            if pose.shape[0] <= max(frames):
                raise InputError(str(path), "pose", f"has {pose.shape[0]} frames, --frames needs {max(frames) + 1}")
            tracked = rig.markers(pose.float()).double().numpy()
            idx = [list(rig.marker_names).index(n) for n in names]
            overlay = {f"tracked (iteration {k})": tracked[:, idx]}
            outlines = mesh_outlines(rig, pose[frames], ds.cameras)
            if args.out is None:
                out = Path(args.run) / f"sheet_iter{k}.png"
        contact_sheet(ds, gt_markers, names, labels, frames, out, scale=args.scale, overlay=overlay,
                      outlines=outlines)
    print(f"wrote {out} ({len(frames)} frames x {len(ds.cameras)} views)")
    return 0


def _last_iteration(run: Path) -> int:
    from torchtrack.core import InputError
    from torchtrack.export import run_iterations

    ks = run_iterations(run)
    if not ks:
        raise InputError(str(run), None, "no iter<k>/poses.npz: not a tracking run")
    return ks[-1]
