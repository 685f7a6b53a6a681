"""Generate the S4-synth benchmark data set (docs/benchmark.md): images/<camera>/<frame>.png, cameras.json,
groundtruth.npz, init_pose.json (frame 0 only: what a tracker may be given) and scene.json (the full config,
seed, the plan with its predicted difficulty figures, and the measured ones). Deterministic for a seed; written
to a temporary folder and renamed at the end. The difficulty ranges of docs/benchmark.md §4 are met by construction,
before rendering (synth/generate.py, plan_scene): refused then, on the benchmark's layout only; a measured
figure outside its range is a warning."""

from __future__ import annotations

import argparse
import sys
import time

from torchtrack.core import apply_overrides, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output data-set folder (must not exist unless --overwrite)")
    p.add_argument("--config", default=None, help="TOML config (default: configs/s4_synth.toml)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the config's)")
    p.add_argument("--noise", type=float, default=None, help="image noise std on 0-255 (the noise variant: 40)")
    p.add_argument("--segments", default=None,
                   help="segment lengths in frames, e.g. walk:400,walk2jog:30,jog:370,balance:457")
    p.add_argument("--cameras", type=int, default=None, help="number of cameras (default 4)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_output(out, overwrite: bool) -> None:
    """Refuse, before any work, an ``--out`` that exists without ``overwrite``, and with it anything but an empty
    folder or a data set (cameras.json or scene.json): --overwrite replaces the whole folder."""
    from pathlib import Path

    from torchtrack.core import InputError

    out = Path(out)
    if not out.exists() and not out.is_symlink():
        return
    if not overwrite:
        raise InputError("--out", str(out), "already exists: give --overwrite to replace it, or another folder")
    if not out.is_dir() or out.is_symlink():
        raise InputError("--out", str(out), "exists and is not a folder: --overwrite replaces only a data set folder")
    if any(out.iterdir()) and not ((out / "cameras.json").is_file() or (out / "scene.json").is_file()):
        raise InputError("--out", str(out), "is not a data set folder (no cameras.json or scene.json): --overwrite "
                                            "would replace all it holds; remove it yourself or give another folder")
    if Path.cwd().resolve().is_relative_to(out.resolve()):
        raise InputError("--out", str(out), "holds the current folder: --overwrite cannot replace it")


def run(args: argparse.Namespace) -> int:
    from torchtrack.core import InputError
    from torchtrack.synth.generate import synthesize

    check_output(args.out, args.overwrite)
    if args.seed is not None and args.seed < 0:
        raise InputError("--seed", str(args.seed), "must be 0 or more")
    if args.noise is not None and not args.noise >= 0:
        raise InputError("--noise", str(args.noise), "must be 0 or more (image noise std on 0-255)")
    if args.cameras is not None and args.cameras < 1:
        raise InputError("--cameras", str(args.cameras), "must be at least 1")
    cfg = apply_overrides(load_config(args.config, "s4_synth.toml"), args.set)
    if args.seed is not None:
        cfg["seed"] = args.seed
    if args.noise is not None:
        cfg["noise"]["sigma"] = args.noise
    if args.segments is not None:
        cfg["segments"] = args.segments
    if args.cameras is not None:
        cfg["cameras"]["count"] = args.cameras
    t0 = time.perf_counter()
    scene = synthesize(args.out, cfg, progress=not args.no_progress, overwrite=args.overwrite)
    dt = time.perf_counter() - t0
    d = scene["difficulty"]
    print(f"wrote {args.out}: {scene['n_frames']} frames x {cfg['cameras']['count']} cameras in {dt:.1f} s "
          f"({1000 * dt / max(1, scene['n_frames']):.0f} ms/frame)")
    print("  colour overlap (Bhattacharyya, RGB 16 bins): "
          + ", ".join(f"{k} {v:.2f}" for k, v in d["bhattacharyya_rgb16"].items()))
    print(f"  subject height span: median {d['height_span_median']:.2f} of the image height; "
          f"self-occlusion mean {d['selfocclusion_mean']:.2f}")
    plan = scene["plan"]
    print(f"  plan: {plan['layout']}")
    if plan.get("predicted"):
        p = plan["predicted"]
        print(f"  predicted before rendering: room draw {plan['room_draw']} of the seed's candidates, focal "
              f"{plan['focal_px']:.1f} px, colour overlap "
              + ", ".join(f"{k} {v:.2f}" for k, v in p["bhattacharyya_rgb16"].items())
              + f", height span {p['height_span_median']:.2f}")
    sys.stdout.flush()
    for w in scene["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    return 0
