"""Track a data set with the region-based multi-view tracker (Baak et al. 2009, Sect. 2: the initial step) and,
with ``--iterations N``, N prior-stabilised iterations (Sects. 3-4; ``torchtrack.pipeline``).

Reads DIR/cameras.json, DIR/images/<camera>/<frame>.png and DIR/init_pose.json (the pose of frame 0) — never
the ground truth for tracking — and writes per iteration k RUN/iter<k>/poses.npz (pose (T, P), param_names,
fps, frames), RUN/iter<k>/markers.npz (markers (T, 15, 3) metres, marker_names, frames), for k ≥ 1 the
classification and priors.json, and, when DIR has groundtruth.npz, RUN/metrics.json with the HumanEva error
(mean / std / max mm and the per-frame curve) of each iteration and the timing of each stage. Every file is
written atomically after its pass, so a crash or Ctrl-C leaves the earlier outputs of RUN intact.
TensorBoard scalars go to RUN/tb/iter<k> (per frame) and RUN/tb/summary (per iteration)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="DIR",
                   help="data-set folder (cameras.json, images/, init_pose.json) or recording folder "
                        "(calibration/, videos/ or images/, pose/ keypoints of the first frames)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (created; outputs are replaced)")
    p.add_argument("--iterations", type=int, default=0,
                   help="prior-stabilised iterations after the initial step: classify -> allocate priors -> "
                        "re-track (Baak et al. 2009, Sects. 3-4); writes RUN/iter<k>/ for each")
    p.add_argument("--retrieval-config", default=None, help="TOML (default: configs/retrieval.toml)")
    p.add_argument("--priors-config", default=None, help="TOML (default: configs/priors.toml)")
    p.add_argument("--templates", default=None, help="template database (default: assets/templates.json)")
    p.add_argument("--initial", default=None, metavar="RUN0",
                   help="with --iterations: reuse RUN0/iter0 as the initial step instead of tracking it again "
                        "(ablations of the priors sharing one initial step)")
    p.add_argument("--initial-upto", type=int, default=0, metavar="N",
                   help="with --initial: also reuse RUN0's iterations 1..N (a variant that changes only later "
                        "iterations; N = --iterations tracks nothing); the priors allocated for each must equal the "
                        "ones RUN0 used")
    p.add_argument("--config", default=None, help="TOML config (default: configs/track.toml)")
    p.add_argument("--recording-config", default=None,
                   help="TOML for a recording folder (default: configs/recording.toml; --set recording.KEY=V / "
                        "init.KEY=V)")
    p.add_argument("--frames", default=None, metavar="A:B",
                   help="track frames 0..B-1 (tracking always starts at frame 0, whose pose is the given one) and "
                        "score frames A..B-1")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on the shared 2-core machine one thread measured "
                        "several times faster than two for these small kernels)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-tb", action="store_true", help="no TensorBoard logs")
    p.add_argument("--tb-image-every", type=int, default=25, metavar="N",
                   help="TensorBoard: every N frames an image of all views with the tracked mesh drawn (0 = none)")
    p.add_argument("--no-export", action="store_true",
                   help="do not write RUN/export/ (BVH, TRC, C3D, CSV of the last iteration; torchtrack export)")


def parse_frames(spec: str | None, n_frames: int) -> tuple[int, int]:
    """'A:B' (either side may be empty) -> (A, B) within [0, n_frames]; InputError if empty or malformed."""
    from torchtrack.core import InputError

    if spec is None:
        return 0, n_frames
    try:
        a, b = spec.split(":")
        a = int(a) if a.strip() else 0
        b = int(b) if b.strip() else n_frames
    except ValueError:
        raise InputError("--frames", spec, "expected A:B with integers A < B") from None
    if b < 0:
        b += n_frames
    if not 0 <= a < b <= n_frames:
        raise InputError("--frames", spec, f"need 0 <= A < B <= {n_frames} (the data set's frame count)")
    return a, b


def run(args: argparse.Namespace) -> int:
    """``torchtrack track``: the initial step and ``--iterations`` prior-stabilised iterations, all through
    ``torchtrack.pipeline.run_pipeline``. ``--set`` keys are routed by their first part: ``track.``,
    ``retrieval.`` or ``priors.`` pick the config (no prefix: the tracker's, e.g. ``region.scales=[4,2]``)."""
    from torchtrack.core import InputError, apply_overrides, load_config, merge_config
    from pathlib import Path

    from torchtrack.data import load_dataset
    from torchtrack.data.recording import is_recording, open_source
    from torchtrack.initialise import initialise
    from torchtrack.pipeline import run_pipeline

    if args.iterations < 0:
        raise InputError("--iterations", str(args.iterations), "must be 0 or more")
    if args.tb_image_every < 0:
        raise InputError("--tb-image-every", str(args.tb_image_every), "must be 0 or more")
    if args.threads < 1:
        raise InputError("--threads", str(args.threads), "must be at least 1")
    if args.initial is not None and args.iterations == 0:
        raise InputError("--initial", args.initial, "only with --iterations 1 or more (it replaces iteration 0)")
    sets = {"track": [], "retrieval": [], "priors": [], "recording": []}
    for item in args.set:
        head, _, rest = item.partition(".")
        if head in ("recording", "init") and rest:
            sets["recording"].append(item)
        elif head in sets and rest:
            sets[head].append(rest)
        else:
            sets["track"].append(item)
    track_cfg = load_config(args.config, "track.toml")
    retrieval_cfg = apply_overrides(load_config(args.retrieval_config, "retrieval.toml"), sets["retrieval"])
    prior_cfg = apply_overrides(load_config(args.priors_config, "priors.toml"), sets["priors"])
    recording_cfg = None
    if is_recording(args.dataset):
        recording_cfg = apply_overrides(load_config(args.recording_config, "recording.toml"), sets["recording"])
        # a recording's tracker settings ([track] of configs/recording.toml) on top of track.toml, under --set
        track_cfg = merge_config(track_cfg, recording_cfg.get("track", {}), "configs/recording.toml [track]")
    track_cfg = apply_overrides(track_cfg, sets["track"])
    if is_recording(args.dataset):
        if not (Path(args.dataset) / "init_pose.json").is_file():
            print(f"{args.dataset} has no init_pose.json: fitting the first pose and the body (torchtrack init)")
            initialise(args.dataset, recording_cfg, track_cfg=track_cfg)
        with open_source(args.dataset, recording_cfg["recording"].get("up_axis", "z"),
                         recording_cfg["recording"].get("fps") or None, log=lambda *a: None) as src:
            frames = parse_frames(args.frames, src.n_frames)
    else:
        with load_dataset(args.dataset) as ds:      # only its frame count, to check --frames before tracking
            frames = parse_frames(args.frames, ds.n_frames)
    run_pipeline(args.dataset, args.out, iterations=args.iterations, track_cfg=track_cfg,
                 retrieval_cfg=retrieval_cfg, prior_cfg=prior_cfg, frames=frames, progress=not args.no_progress,
                 tensorboard=not args.no_tb, threads=args.threads, templates=args.templates, initial=args.initial,
                 initial_upto=args.initial_upto, recording_cfg=recording_cfg, tb_image_every=args.tb_image_every)
    if not args.no_export:
        from torchtrack.export import FORMATS, export_run

        written = [export_run(args.out, fmt) for fmt in FORMATS]
        print("exported the last iteration: " + ", ".join(str(p) for p in written))
    return 0
