"""Export a tracking run for other tools: BVH (Blender: skeleton of the run's body and joint rotations, metres,
Y-up), TRC (OpenSim / Pose2Sim: the 15 HumanEva markers and six more joint centres, metres, Y-up), C3D (lab
software: the same points, mm, z-up) or CSV (the points in metres in the calibration's frame and the joint
angles in radians).

Reads RUN/iter<k>/poses.npz (the last iteration unless --iteration), smooths the poses over time (--smooth-s,
default the run's [export] smooth_s, as `track` exported it; 0 = as tracked) and poses the run's rig: the
body.json of the data set named by RUN/metrics.json, else the bundled rig (--body overrides). Writes
RUN/export/<run>_iter<k>.<ext> (or --out) atomically and prints what it wrote."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN", help="run folder written by `torchtrack track`")
    p.add_argument("--format", required=True, metavar="FMT",
                   help="bvh (Blender), trc (OpenSim, Pose2Sim), c3d or csv")
    p.add_argument("--iteration", type=int, default=None, metavar="K",
                   help="which iteration's poses (RUN/iter<K>/poses.npz; default: the last)")
    p.add_argument("--out", default=None, metavar="PATH",
                   help="file to write, or a folder for the default name (default: RUN/export/<run>_iter<K>.<ext>)")
    p.add_argument("--smooth-s", type=float, default=None, metavar="S",
                   help="Gaussian sigma over time (seconds) of the exported poses, 0 = as tracked (default: the "
                        "run's [export] smooth_s from RUN/metrics.json, as `track` exported it)")
    p.add_argument("--body", default=None, metavar="BODY",
                   help="the subject's body.json to pose the run with, or 'bundled' (default: the body.json of "
                        "the data set named in RUN/metrics.json, else the bundled rig)")


def run_smoothing(run_dir) -> float:
    """The smoothing the run was exported with by `track`: ``[export] smooth_s`` of the configuration in
    RUN/metrics.json, else (runs from before it, or without metrics.json) configs/track.toml's."""
    from torchtrack.core import load_config, read_json_object
    from torchtrack.export import export_smoothing

    path = Path(run_dir) / "metrics.json"
    if path.is_file():
        cfg = read_json_object(path, "config").get("config", {}).get("track", {})
        if isinstance(cfg, dict) and "export" in cfg:
            return export_smoothing(cfg, f"{path} (config.track)")
    return export_smoothing(load_config(None, "track.toml"))


def run(args: argparse.Namespace) -> int:
    from torchtrack.export import FORMAT_NOTES, check_format, export_run, load_run_poses, run_rig
    from torchtrack.rig import Rig

    fmt = check_format(args.format)
    if args.body is None:
        rig, rig_text = run_rig(args.run_dir)
    elif args.body == "bundled":
        rig, rig_text = Rig.load(), "bundled (--body)"
    else:
        if Path(args.body).suffix != ".json":
            from torchtrack.core import InputError
            raise InputError(args.body, "--body", "expected a body.json (written by `torchtrack init`) or 'bundled'")
        rig, rig_text = Rig.load(args.body), f"body {args.body} (--body)"
    data = load_run_poses(args.run_dir, args.iteration, rig)        # its errors first (iteration, fields)
    if args.smooth_s is None:
        smooth_s = run_smoothing(args.run_dir)
    else:
        from torchtrack.export import check_smoothing

        smooth_s = check_smoothing(args.smooth_s, "--smooth-s", None)
    path = export_run(args.run_dir, fmt, args.iteration, rig=rig, out=args.out, smooth_s=smooth_s)
    how = f"smoothed over time, sigma {1000 * smooth_s:.0f} ms" if smooth_s else "as tracked"
    print(f"wrote {path}: iteration {data.iteration}, {len(data.pose)} frames at {data.fps:g} fps, {how}; "
          f"{FORMAT_NOTES[fmt]}; rig: {rig_text}")
    return 0
