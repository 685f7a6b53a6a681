"""Generate the S4-synth benchmark data set (benchmark.md): images/<camera>/<frame>.png, cameras.json,
groundtruth.npz, init_pose.json (frame 0 only: what a tracker may be given) and scene.json (the full config,
seed and the measured difficulty figures). Deterministic for a seed; written to a temporary folder and
renamed at the end."""

from __future__ import annotations

import argparse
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


def run(args: argparse.Namespace) -> int:
    from torchtrack.synth.generate import synthesize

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
    return 0
