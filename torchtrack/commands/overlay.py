"""Write the track on the footage: per camera an H.264 video (``<camera>.mp4``) of a run's data set or recording
with the tracked mesh's outline and skeleton drawn on the working images, and ``sheet.png``, a contact sheet of 5
evenly spaced frames of every view with the same drawing (default folder: RUN/overlay/iter<K>/)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN", help="a tracking run folder (RUN/metrics.json, RUN/iter<k>/poses.npz)")
    p.add_argument("--iteration", type=int, default=None, metavar="K", help="the run's iteration (default: last)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: RUN/overlay/iter<K>/)")
    p.add_argument("--frames", default=None, metavar="A:B", help="draw frames A..B-1 (default: all tracked frames)")
    p.add_argument("--dataset", default=None, metavar="PATH",
                   help="the run's data set or recording, where it has moved since the run (default: the path "
                        "in RUN/metrics.json)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from torchtrack.commands.sheet import _last_iteration
    from torchtrack.commands.track import parse_frames
    from torchtrack.core import InputError, read_json_object
    from torchtrack.export import run_surface_offset
    from torchtrack.pipeline import open_input
    from torchtrack.report.overlay import sheet_frames, write_overlay_videos

    run_dir = Path(args.run)
    if not run_dir.is_dir():
        raise InputError(str(run_dir), None, "not found (a tracking run folder)")
    metrics = run_dir / "metrics.json"
    doc = read_json_object(metrics, "'dataset' (is this a tracking run folder?)")
    if args.dataset is not None:
        data_dir = Path(args.dataset)
        source, field = "--dataset", None
    else:
        data = doc.get("dataset")
        if not isinstance(data, str) or not data:
            raise InputError(str(metrics), "dataset", "missing: the run does not say which data set it tracked "
                                                      "(give --dataset)")
        data_dir, source, field = Path(data), str(metrics), "dataset"
    if not data_dir.is_dir():
        raise InputError(source, field, f"{data_dir}: the data set is not there (moved or deleted? give "
                                        f"--dataset with its new place)")

    k = args.iteration if args.iteration is not None else _last_iteration(run_dir)
    path = run_dir / f"iter{k}" / "poses.npz"
    if not path.is_file():
        have = sorted(int(p.name[4:]) for p in run_dir.glob("iter*")
                      if p.name[4:].isdigit() and (p / "poses.npz").is_file())
        raise InputError(str(path), None, f"not found (the run's iterations with poses: {have or 'none'})")
    try:
        with np.load(path) as z:
            pose = np.asarray(z["pose"], dtype=np.float64)
            names = [str(n) for n in z["param_names"]] if "param_names" in z else None
    except (OSError, ValueError, KeyError) as e:
        raise InputError(str(path), "pose", f"not a readable poses file ({e})") from None
    if pose.ndim != 2 or not len(pose):
        raise InputError(str(path), "pose", f"expected (T, P) poses, got shape {pose.shape}")

    offset = run_surface_offset(doc, str(metrics))             # the surface the run tracked with
    ds, rig = open_input(data_dir, log=lambda *a: None)
    rig = rig.with_surface_offset(offset)
    with ds:
        if names is not None and names != list(rig.param_names):
            raise InputError(str(path), "param_names", f"do not match the rig of {data_dir} (another body?)")
        if pose.shape[1] != len(rig.param_names):
            raise InputError(str(path), "pose", f"has {pose.shape[1]} parameters, the rig {len(rig.param_names)}")
        if args.frames is None:
            if len(pose) > ds.n_frames:
                raise InputError(str(path), "pose", f"has {len(pose)} frames but {data_dir} only {ds.n_frames}: "
                                                    f"not a run of this data set?")
            first, stop = 0, len(pose)
        else:
            first, stop = parse_frames(args.frames, ds.n_frames)
            if stop > len(pose):
                raise InputError(str(path), "pose", f"has {len(pose)} frames (0..{len(pose) - 1} were tracked), "
                                                    f"--frames {args.frames} needs {stop}")
        out = Path(args.out) if args.out else run_dir / "overlay" / f"iter{k}"
        t0 = time.perf_counter()
        sheet = out / "sheet.png"
        videos = write_overlay_videos(ds, rig, pose, out, ds.fps, frames=range(first, stop),
                                      progress=not args.no_progress, sheet_png=sheet,
                                      sheet_frames=sheet_frames(first, stop))
        elapsed = time.perf_counter() - t0
        n_cams = len(ds.cameras)
    for v in videos:
        print(v)
    print(sheet)
    print(f"overlay of iteration {k}: {n_cams} videos of {stop - first} frames (frames {first}..{stop - 1}) in "
          f"{elapsed:.1f} s, and the contact sheet of frames {sheet_frames(first, stop)}")
    return 0
