"""Track a data set with the region-based multi-view tracker (Baak et al. 2009, Sect. 2: the initial step) and,
with ``--iterations N``, N prior-stabilised iterations (Sects. 3-4; ``torchtrack.pipeline``).

Reads DIR/cameras.json, DIR/images/<camera>/<frame>.png and DIR/init_pose.json (the pose of frame 0) — never
the ground truth for tracking — and writes per iteration k RUN/iter<k>/poses.npz (pose (T, P), param_names,
fps, frames), RUN/iter<k>/markers.npz (markers (T, 15, 3) metres, marker_names, frames), for k ≥ 1 the
classification and priors.json, and, when DIR has groundtruth.npz, RUN/metrics.json with the HumanEva error
(mean / std / max mm and the per-frame curve) of each iteration and the timing of each stage. Every file is
written atomically after its pass, so a crash or Ctrl-C leaves the earlier outputs of RUN intact. A RUN that
already holds a run is refused unless ``--overwrite``, which replaces the whole old run (never a mix of old and new
iterations); RUN may not be DIR itself, nor the ``--initial`` run.
TensorBoard scalars go to RUN/tb/iter<k> (per frame) and RUN/tb/summary (per iteration)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="DIR",
                   help="data-set folder (cameras.json, images/, init_pose.json) or recording folder "
                        "(calibration/, videos/ or images/, pose/ keypoints of the first frames)")
    p.add_argument("--out", required=True, metavar="RUN",
                   help="run folder (created; one that already holds a run is refused unless --overwrite)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run RUN holds (its iterations, metrics.json, final/, export/, tb/, report/, "
                        "overlay/): set aside while the new run runs, deleted after it (put back if the new run "
                        "fails before finishing its first pass)")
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
                   help="torch CPU threads (default 1: the kernels are small, so more threads mostly add "
                        "overhead)")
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


# what a tracking run folder holds (``run_pipeline``, ``torchtrack export``, and what ``report``, ``overlay`` and
# ``sheet --run`` write into it): replaced as a whole by ``--overwrite``, so that no old iteration stays beside new ones
RUN_FOLDERS = ("final", "export", "tb", "report", "overlay")
# the folders of a data set or a recording that a run folder must not be or lie in
DATA_FOLDERS = ("images", "videos", "calibration", "pose")
SET_ASIDE = ".replaced-run"            # RUN/.replaced-run/: the old run while the --overwrite run runs


def run_entries(run) -> list:
    """The files and folders of a tracking run in the folder ``run`` (``RUN_FOLDERS``, iter<k>/, metrics.json,
    sheet_iter<k>.png), sorted; [] for a missing or empty folder or one holding other things only."""
    from pathlib import Path

    run = Path(run)
    if not run.is_dir():
        return []
    out = []
    for p in run.iterdir():
        n = p.name
        if (n == "metrics.json" or n in RUN_FOLDERS or (n.startswith("iter") and n[4:].isdigit())
                or (n.startswith("sheet_iter") and n.endswith(".png"))):
            out.append(p)
    return sorted(out)


def check_output(out, dataset, initial, overwrite: bool) -> list:
    """Refuse, before any work, a run folder that cannot take this run: not a folder, the data set itself or inside
    its images/videos/calibration/pose, the ``--initial`` run, or one holding a run without ``overwrite``.
    Returns the entries of the run it holds (``run_entries``), to replace."""
    from pathlib import Path

    from torchtrack.core import InputError

    out, data = Path(out), Path(dataset)
    if out.exists() and not out.is_dir():
        raise InputError("--out", str(out), "exists and is not a folder")
    o, d = out.resolve(), data.resolve()
    if o == d:
        raise InputError("--out", str(out), f"is the data set folder {dataset} itself: give a run folder of its own")
    if o.is_relative_to(d) and o.relative_to(d).parts[0] in DATA_FOLDERS:
        raise InputError("--out", str(out), f"lies inside the data set's {o.relative_to(d).parts[0]}/ folder: give a "
                                            "run folder outside it")
    if initial is not None:
        if Path(initial).resolve() == o:
            raise InputError("--initial", str(initial), "is the --out folder: the run would replace the initial step "
                                                        "it reuses (give another --out)")
        if not (Path(initial) / "iter0" / "poses.npz").is_file():
            raise InputError("--initial", str(initial), "not a tracking run: no iter0/poses.npz")
    entries = run_entries(out)
    if entries and not overwrite:
        names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in entries[:5]) + (", ..." * (len(entries) > 5))
        raise InputError("--out", str(out), f"already holds a tracking run ({names}): give --overwrite to replace it, "
                                            "or another folder")
    for flag, path in (("DIR", dataset), ("--initial", initial)):
        if path is not None and any(Path(path).resolve().is_relative_to(e.resolve()) for e in entries):
            raise InputError(flag, str(path), f"lies in the run of {out} that --overwrite would replace")
    return entries


def _set_aside(out, entries):
    """Move ``entries`` (the old run of ``out``) into out/.replaced-run/; returns that folder."""
    import os
    import shutil

    aside = out / SET_ASIDE
    shutil.rmtree(aside, ignore_errors=True)
    aside.mkdir(parents=True)
    for p in entries:
        os.replace(p, aside / p.name)
    return aside


def _after_failure(out, aside) -> None:
    """The new run failed: where it finished no pass (no metrics.json) the old run comes back, else the new one's
    finished passes stay (as after any crash) and the old run goes."""
    import os
    import shutil

    if not (out / "metrics.json").is_file():
        for p in run_entries(out):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        for p in aside.iterdir():
            os.replace(p, out / p.name)
    shutil.rmtree(aside, ignore_errors=True)


def shortest_template(templates=None):
    """(name, columns at 30 Hz) of the shortest motion template of a database (None: the default one), as the
    classification matches it (``MotionTemplate.expanded``); None where the database cannot be read (the loop's
    ``load_database`` then says why)."""
    from torchtrack.core import InputError
    from torchtrack.retrieval.database import load_database

    try:
        db = load_database(templates)
    except InputError:
        return None
    return min(((t.name, int(t.expanded()[0].shape[1])) for t in db.templates), key=lambda kv: kv[1])


def short_sequence_warning(n_frames: int, fps: float, templates=None):
    """The one-line warning for a sequence of ``n_frames`` at ``fps`` shorter than the shortest motion template
    (at 30 Hz, as the classification sub-samples it), or None."""
    from torchtrack.retrieval.features import subsample_indices

    shortest = shortest_template(templates)
    if shortest is None:
        return None
    name, columns = shortest
    n30 = len(subsample_indices(n_frames, fps))
    if n30 >= columns:
        return None
    return (f"warning: the {n_frames} tracked frames ({n_frames / fps:.2f} s) are shorter than the shortest motion "
            f"template ({name}, {columns / 30.0:.2f} s): no template fits in them, so no prior can fire in the "
            f"--iterations")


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
    old_run = check_output(args.out, args.dataset, args.initial, args.overwrite)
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
            frames, fps = parse_frames(args.frames, src.n_frames), src.fps
    else:
        with load_dataset(args.dataset) as ds:      # only its frame count, to check --frames before tracking
            frames, fps = parse_frames(args.frames, ds.n_frames), ds.fps
    if args.iterations > 0:
        warning = short_sequence_warning(frames[1], fps, args.templates)
        if warning:
            print(warning)
    aside = _set_aside(Path(args.out), old_run) if old_run else None
    try:
        run_pipeline(args.dataset, args.out, iterations=args.iterations, track_cfg=track_cfg,
                     retrieval_cfg=retrieval_cfg, prior_cfg=prior_cfg, frames=frames, progress=not args.no_progress,
                     tensorboard=not args.no_tb, threads=args.threads, templates=args.templates,
                     initial=args.initial, initial_upto=args.initial_upto, recording_cfg=recording_cfg,
                     tb_image_every=args.tb_image_every)
    except BaseException:
        if aside is not None:
            _after_failure(Path(args.out), aside)
        raise
    if aside is not None:
        import shutil

        shutil.rmtree(aside, ignore_errors=True)
        print(f"replaced the earlier run in {args.out} (--overwrite)")
    if not args.no_export:
        from torchtrack.export import FORMATS, export_run, export_smoothing

        smooth_s = export_smoothing(track_cfg, args.config or "configs/track.toml")
        written = [export_run(args.out, fmt, smooth_s=smooth_s) for fmt in FORMATS]
        how = f"smoothed over time, sigma {1000 * smooth_s:.0f} ms ([export] smooth_s)" if smooth_s else "as tracked"
        print(f"exported the last iteration ({how}): " + ", ".join(str(p) for p in written))
    return 0
