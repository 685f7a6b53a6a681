"""Track a data set with the region-based multi-view tracker (Baak et al. 2009, Sect. 2: the initial step).

Reads DIR/cameras.json, DIR/images/<camera>/<frame>.png and DIR/init_pose.json (the pose of frame 0) — never
the ground truth for tracking — and writes RUN/iter0/poses.npz (pose (T, P), param_names, fps, frames),
RUN/iter0/markers.npz (markers (T, 15, 3) metres, marker_names, frames) and, when DIR has groundtruth.npz,
RUN/metrics.json with the HumanEva error (mean / std / max mm and the per-frame curve) and the timing. Every
file is written atomically at the end, so a crash or Ctrl-C leaves the earlier outputs of RUN intact.
TensorBoard scalars go to RUN/tb."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="DIR", help="data-set folder (cameras.json, images/, init_pose.json)")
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
    p.add_argument("--config", default=None, help="TOML config (default: configs/track.toml)")
    p.add_argument("--frames", default=None, metavar="A:B",
                   help="write frames A..B-1 (tracking always starts at frame 0, whose pose is the given one)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on the shared 2-core machine one thread measured "
                        "several times faster than two for these small kernels)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-tb", action="store_true", help="no TensorBoard logs")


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
    import torch
    from tqdm import tqdm

    from torchtrack.core import InputError, apply_overrides, atomic_save_npz, atomic_write_json, load_config
    from torchtrack.data import GROUNDTRUTH_FILE, load_dataset, load_groundtruth
    from torchtrack.report.metrics import humaneva_error, per_frame_error_mm
    from torchtrack.report.tb import TrackingBoard
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import Tracker, config_from_dict

    if args.iterations > 0:
        return _run_iterations(args)
    if args.iterations < 0:
        raise InputError("--iterations", str(args.iterations), "must be 0 or more")
    if args.threads < 1:
        raise InputError("--threads", str(args.threads), "must be at least 1")
    torch.set_num_threads(args.threads)
    cfg = apply_overrides(load_config(args.config, "track.toml"), args.set)
    try:
        tcfg, rcfg, ccfg = config_from_dict(cfg)
    except (ValueError, TypeError) as e:
        raise InputError(args.config or "configs/track.toml", None, str(e)) from None

    rig = Rig.load()
    ds = load_dataset(args.dataset, param_names=rig.param_names)
    first, stop = parse_frames(args.frames, ds.n_frames)
    gt_path = Path(args.dataset) / GROUNDTRUTH_FILE
    gt = load_groundtruth(args.dataset) if gt_path.is_file() else None   # for reporting only
    gt_markers = None
    if gt is not None:
        names = list(gt.marker_names)
        gt_markers = gt.markers[:, [names.index(n) for n in rig.marker_names]]

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    board = TrackingBoard(out / "tb", enabled=not args.no_tb)
    tracker = Tracker(rig, ds.cameras, tcfg, rcfg, ccfg)

    poses, markers, errors, ms, load_ms, iters = [], [], [], [], [], []
    bar = tqdm(total=stop, desc="track", unit="frame", disable=args.no_progress)
    try:
        for t in range(stop):
            t0 = time.perf_counter()
            images = ds.frames(t)[None]                                     # (1, C, H, W, 3)
            load_ms.append(1000 * (time.perf_counter() - t0))
            if t == 0:
                pose = tracker.start(ds.init_pose[None], images)
                info = None
            else:
                pose, info = tracker.step(images)
                ms.append(info.ms)
                iters.append(int(info.lm_iterations[0]))
            mk = rig.markers(pose[0])
            err = None
            if gt_markers is not None:
                err = float(per_frame_error_mm(mk[None], gt_markers[t:t + 1])[0])
            if t >= first:
                poses.append(pose[0])
                markers.append(mk)
                if err is not None:
                    errors.append(err)
            if info is not None:
                board.frame(t, info, err)
            post = {}
            if errors:
                post["err_mm"] = f"{err:.0f}"
                post["mean_mm"] = f"{np.mean(errors):.1f}"
            if ms:
                post["ms"] = f"{ms[-1]:.0f}"
            bar.set_postfix(post, refresh=False)
            bar.update(1)
    finally:
        bar.close()
        board.close()
        ds.close()

    frames = np.arange(first, stop)
    it_dir = out / "iter0"
    pose_arr = torch.stack(poses).double().numpy()
    atomic_save_npz(it_dir / "poses.npz", pose=pose_arr, param_names=np.array(rig.param_names),
                    fps=np.float64(ds.fps), frames=frames)
    atomic_save_npz(it_dir / "markers.npz", markers=torch.stack(markers).double().numpy(),
                    marker_names=np.array(rig.marker_names), frames=frames)
    timing = {"track_ms_per_frame": float(np.mean(ms)) if ms else None,
              "track_ms_per_frame_median": float(np.median(ms)) if ms else None,
              "load_ms_per_frame": float(np.mean(load_ms)),
              "lm_iterations_per_frame": float(np.mean(iters)) if iters else None,
              "threads": args.threads}
    print(f"tracked frames {first}..{stop - 1}: {timing['track_ms_per_frame'] or 0:.0f} ms/frame "
          f"(+{timing['load_ms_per_frame']:.0f} ms loading); wrote {it_dir}")
    if errors:
        score = humaneva_error(torch.stack(markers), gt_markers[first:stop])
        entry = {"iteration": 0, **score, "frames": [first, stop]}
        path = out / "metrics.json"
        old = {}
        if path.is_file():
            try:
                old = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                old = {}
        its = [e for e in old.get("iterations", []) if isinstance(e, dict) and e.get("iteration") != 0]
        atomic_write_json(path, {"iterations": sorted([entry, *its], key=lambda e: e["iteration"]),
                                 "timing": timing, "config": cfg})
        print(f"HumanEva error: mean {score['mean_mm']:.1f} mm, std {score['std_mm']:.1f} mm, "
              f"max {score['max_mm']:.1f} mm over {len(errors)} frames; wrote {path}")
    return 0


def _run_iterations(args: argparse.Namespace) -> int:
    """``--iterations N``: the whole loop of ``torchtrack.pipeline.run_pipeline``; ``--set`` keys are routed by
    their first part: ``track.``/``retrieval.``/``priors.`` prefixes pick the config (default: track)."""
    from torchtrack.core import InputError, apply_overrides, load_config
    from torchtrack.data import load_dataset
    from torchtrack.pipeline import run_pipeline

    if args.threads < 1:
        raise InputError("--threads", str(args.threads), "must be at least 1")
    sets = {"track": [], "retrieval": [], "priors": []}
    for item in args.set:
        head, _, rest = item.partition(".")
        if head in sets and rest:
            sets[head].append(rest)
        else:
            sets["track"].append(item)
    track_cfg = apply_overrides(load_config(args.config, "track.toml"), sets["track"])
    retrieval_cfg = apply_overrides(load_config(args.retrieval_config, "retrieval.toml"), sets["retrieval"])
    prior_cfg = apply_overrides(load_config(args.priors_config, "priors.toml"), sets["priors"])
    n = load_dataset(args.dataset).n_frames
    frames = parse_frames(args.frames, n)
    run_pipeline(args.dataset, args.out, iterations=args.iterations, track_cfg=track_cfg,
                 retrieval_cfg=retrieval_cfg, prior_cfg=prior_cfg, frames=frames, progress=not args.no_progress,
                 tensorboard=not args.no_tb, threads=args.threads, templates=args.templates, initial=args.initial)
    return 0
