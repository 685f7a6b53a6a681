"""Benchmark the initial step: ms per frame (mean, median, p95), the split by stage, a profile, LM iterations
and peak memory, for this checkout and, timed in the same run on the same frames, an earlier commit.

    .venv/bin/python scripts/bench_tracking.py --data DATA --baseline REF --out bench_tracking.json \
        [--frames 200] [--rounds 2] [--paired 10] [--threads 2] [--batch 8] [--recording examples/pose2sim_demo] \
        [--scaling]

DATA is an S4-synth data set (``torchtrack synth --out DATA``: seed 0, no noise). Frames 1..frames−1 are
tracked from frame 0's pose (B = 1; the first two tracked frames are warm-up and not timed; the mean includes
the leg-hypothesis frames, every ``tracker.leg_hypothesis_every``-th). This machine's speed drifts by up to
2.5× within minutes, so the ratio is the one that counts: REF (a commit, e.g. the code before a speed change)
is checked out into a temporary ``git worktree`` and the two are run alternately, ``--rounds`` times each,
the order swapped every round; the reported ratio is the median over rounds of baseline mean / this mean.
``--paired CHUNK`` also runs the two in two live processes that take turns every CHUNK frames of the same
sequence (the machine's drift is slow against a chunk, so it falls on both alike): the ratio of each chunk's
total ms, its median and quartiles over the chunks, is the figure to trust for changes of 5–20 %. With
``--paired`` the batch and the recording below are paired too. ``--set KEY=VALUE`` changes a tracker setting
and ``--env NAME=VALUE`` an environment variable of this checkout only (against ``--baseline HEAD``: a setting
against the defaults); ``--baseline-set KEY=VALUE`` changes one of the baseline (both: two settings compared on
the same code).

Each run is a fresh subprocess (its peak RSS is its own plus that of its tracker's hypothesis processes) that reads
the frames as ``pipeline.track_pass`` does, one ahead in a thread (``Stepper``). The ms per frame are the steps'
own; the wall time per frame also counts any wait for the reader between them. An unpaired run also reports its
CPU per frame, of its own threads and of its hypothesis processes, and the cores they kept busy. Further runs:
``--batch B`` (B copies of the sequence in one batched solve, fewer frames), ``--recording DIR`` (a user's recording
at its working scale with configs/recording.toml's tracker settings), and of this checkout only ``--scaling`` (the
rendered rig scene of ``scene`` with 1, 2, 4, 8 views at 656×490 and 4 views at 0.5×, 1×, 2× that size).
``--profile-frames`` frames of both versions run under cProfile for the top functions.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- the worker
def scene(n_views=4, width=656, height=490, frames=12):
    """The rig mesh walking 2 cm per frame with swinging legs over textured backgrounds, seen by ``n_views``
    cameras on a ring (the kind of scene of tests/test_tracker.py): (rig, cameras, pose0, frame(t))."""
    import torch

    from torchtrack.camera import look_at
    from torchtrack.render import Renderer
    from torchtrack.rig import Rig

    rig = Rig.load()
    f = 860.0 * width / 656
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    cams = [look_at(torch.tensor([6.5 * math.cos(a), 5.5 * math.sin(a), 2.3], dtype=torch.float64),
                    torch.tensor([0.0, 0.0, 0.9], dtype=torch.float64), K=K, width=width, height=height, name=f"C{i}")
            for i, a in enumerate(math.pi / 4 + 2 * math.pi / n_views * k for k in range(n_views))]
    g = torch.Generator().manual_seed(0)
    pal = torch.tensor([[0.55, 0.52, 0.48], [0.35, 0.40, 0.30], [0.65, 0.60, 0.50], [0.22, 0.26, 0.38],
                        [0.70, 0.70, 0.72], [0.55, 0.25, 0.20]])
    tile = max(1, round(16 * width / 656))
    idx = torch.randint(0, len(pal), (n_views, height // tile + 1, width // tile + 1), generator=g)
    bg = pal[idx].repeat_interleave(tile, 1).repeat_interleave(tile, 2)[:, :height, :width]
    bg = ((bg + 0.05 * torch.randn(bg.shape, generator=g)).clamp(0, 1) * 255).round().to(torch.uint8)
    colours = {"skin": [0.80, 0.62, 0.50], "shirt": [0.55, 0.25, 0.20], "trousers": [0.22, 0.26, 0.38],
               "shoes": [0.15, 0.13, 0.12]}
    m = rig.mesh
    cols = torch.tensor([colours[gname] for gname in m.group_names])[m.vertex_group]
    names = list(rig.param_names)
    r = Renderer(width, height)

    def pose(t):
        p = torch.zeros(rig.n_params)
        p[names.index("root_tz")] = 0.9
        p[names.index("root_tx")] = 0.02 * t
        p[names.index("left_shoulder_x")], p[names.index("right_shoulder_x")] = 0.3, -0.3
        p[names.index("left_hip_z")] = 0.4 * math.sin(0.3 * t)
        p[names.index("right_hip_z")] = -0.4 * math.sin(0.3 * t)
        p[names.index("left_knee")] = -0.3 - 0.3 * math.sin(0.3 * t) ** 2
        return p

    images = [r.render(rig.mesh_vertices(pose(t)), m.faces, cams, colors=cols, background=bg,
                       outputs=("rgb",))["rgb"] for t in range(frames)]
    r.release()
    return rig, cams, pose(0), images.__getitem__, None


def source(spec: dict):
    """(rig, cameras, pose0, frame(t) -> (C, H, W, 3) uint8, tracker-config overrides or None) of a run spec."""
    if spec["kind"] == "scene":
        return scene(spec["views"], round(656 * spec["scale"]), round(490 * spec["scale"]), spec["frames"])
    from torchtrack.core import load_config
    from torchtrack.pipeline import open_input

    rec_cfg = load_config(None, "recording.toml") if spec["kind"] == "recording" else None
    ds, rig = open_input(spec["path"], rec_cfg, log=lambda *a, **k: None)
    return rig, ds.cameras, ds.init_pose, ds.frames, (rec_cfg or {}).get("track")


def make_tracker(spec: dict):
    """The tracker of a run spec, started on frame 0: (tracker, cams, batch(t) -> (B, C, H, W, 3) uint8)."""
    import torch

    from torchtrack.core import load_config
    from torchtrack.tracking.tracker import Tracker, config_from_dict

    torch.set_num_threads(spec["threads"])
    rig, cams, pose0, frame, extra = source(spec)
    cfg = load_config(None, "track.toml")
    if extra:
        from torchtrack.core import merge_config
        cfg = merge_config(cfg, extra, "configs/recording.toml [track]")
    if spec.get("set"):
        from torchtrack.core.config import apply_overrides
        cfg = apply_overrides(cfg, spec["set"])
    tracker = Tracker(rig, cams, *config_from_dict(cfg))
    if any(h.startswith("model_") for h in tracker.cfg.leg_hypotheses) and tracker.cfg.leg_hypothesis_every > 0:
        # as pipeline.track_pass does; written out because the worker also runs on older checkouts
        from torchtrack.motion.posemodel import build_pose_model, pose_model_config

        tracker.pose_model = build_pose_model(pose_model_config(dict(load_config(None, "priors.toml")
                                                                     .get("pose_model", {}))))
    B = spec["B"]
    batch = (lambda t: frame(t)[None].repeat(B, 1, 1, 1, 1))
    tracker.start(pose0[None].repeat(B, 1), batch(0))
    return tracker, cams, batch


class Stepper:
    """``tracker.step`` frame after frame as ``pipeline.track_pass`` runs it: the frames are read in a thread
    while the one before is tracked (``pipeline.read_ahead``), and each step is given the next frame's images
    where the tracker takes them (``next_images``: the next frame's quantisation overlaps this frame's tail;
    older checkouts have no such argument). The reading is outside each step's timing, as there. Written out
    rather than taken from ``pipeline`` because the worker also runs on older checkouts."""

    def __init__(self, tracker, batch, n_frames: int):
        import inspect
        from concurrent.futures import ThreadPoolExecutor

        self.tracker, self.batch, self.n = tracker, batch, int(n_frames)
        self.ahead = "next_images" in inspect.signature(tracker.step).parameters
        self.pool = ThreadPoolExecutor(1)
        self.reads: dict = {}

    def _read(self, t: int):
        if t not in self.reads and t < self.n:
            self.reads[t] = self.pool.submit(self.batch, t)
        return self.reads.get(t)

    def __call__(self, t: int):
        images = self._read(t).result()
        nxt = self._read(t + 1) if self.ahead else None
        nxt = None if nxt is None else nxt.result()
        self._read(t + 2 if self.ahead else t + 1)                 # read while this frame is tracked
        self.reads.pop(t)
        return self.tracker.step(images) if nxt is None else self.tracker.step(images, next_images=nxt)


def peak_rss_mb(tracker) -> float:
    """Peak resident memory (MB) of this process plus that of the tracker's hypothesis processes (VmHWM; older
    checkouts have none)."""
    total = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for proc in getattr(tracker, "_processes", []):
        try:
            status = Path(f"/proc/{proc.proc.pid}/status").read_text()
        except OSError:
            continue
        total += next((int(x.split()[1]) / 1024 for x in status.splitlines() if x.startswith("VmHWM:")), 0.0)
    return total


def cpu_seconds(tracker) -> dict:
    """CPU seconds so far of this process (all its threads: the frame's, its tail's, the reader's, Mesa's) and of
    the tracker's hypothesis processes (Linux's /proc; 0 where unreadable, and for older checkouts)."""
    t = os.times()
    hyp = 0.0
    for proc in getattr(tracker, "_processes", []):
        try:
            fields = Path(f"/proc/{proc.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            hyp += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")     # utime + stime
        except (OSError, ValueError, IndexError):
            pass
    return {"this_process": t.user + t.system, "hypothesis_processes": hyp}


def paired_worker(spec: dict) -> None:
    """Track on request: each line "a b" on stdin tracks frames a..b−1 (in order, from where the last request
    ended) and answers one JSON line with their ms and the wall time of all of them (waits for the reader
    included); the driver alternates two such workers (``paired``)."""
    tracker, cams, batch = make_tracker(spec)
    step = Stepper(tracker, batch, spec["frames"])
    print(json.dumps({"ready": True}), flush=True)
    for req in sys.stdin:
        a, b = (int(x) for x in req.split())
        ms, wall = [], time.perf_counter()
        for t in range(a, b):
            pose, info = step(t)
            ms.append(info.ms)
        wall = 1000 * (time.perf_counter() - wall)
        print(json.dumps({"ms": ms, "wall_ms": wall, "peak_rss_mb": peak_rss_mb(tracker),
                          "pose": pose.tolist()}), flush=True)


def run_worker(spec: dict) -> dict:
    tracker, cams, batch = make_tracker(spec)
    B = spec["B"]
    prof = None
    if spec.get("profile"):
        import cProfile
        prof = cProfile.Profile()
    ms, iters, stages = [], [], []
    step = Stepper(tracker, batch, spec["frames"])
    cpu0 = wall0 = None
    for t in range(1, spec["frames"]):
        if t == 3:       # the hypothesis process has started by now: frame 1 waited for its first answer
            if prof is not None:
                prof.enable()
            cpu0, wall0 = cpu_seconds(tracker), time.perf_counter()
        _, info = step(t)
        if t > 2:
            ms.append(info.ms)
            iters.append(float(info.lm_iterations.float().mean()))
            stages.append(info.timing)
    cpu1, wall1 = cpu_seconds(tracker), time.perf_counter()
    out = {"B": B, "frames_timed": len(ms), "ms": ms, "lm_iterations_per_frame": statistics.mean(iters),
           # CPU per frame of the timed frames (reading the next frames included), and the cores they kept busy
           "cpu_ms_per_frame": {k: 1000 * (cpu1[k] - cpu0[k]) / len(ms) for k in cpu0},
           "cores_busy": sum(cpu1[k] - cpu0[k] for k in cpu0) / (wall1 - wall0),
           # the frames' wall time: their steps and any wait for the reader between them
           "wall_ms_per_frame": 1000 * (wall1 - wall0) / len(ms),
           "stage_ms_mean": {k: statistics.mean(s.get(k, 0.0) for s in stages) for k in stages[0]},
           "peak_rss_mb": peak_rss_mb(tracker),
           "images": f"{len(cams)} views {cams[0].width}x{cams[0].height}"}
    if prof is not None:
        import pstats
        prof.disable()
        st = pstats.Stats(prof)
        rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:spec.get("profile_rows", 20)]
        n = len(ms)
        out["profile"] = [{"function": f"{Path(k[0]).name}:{k[1]}({k[2]})", "calls_per_frame": v[1] / n,
                           "own_ms_per_frame": 1000 * v[2] / n, "cumulative_ms_per_frame": 1000 * v[3] / n}
                          for k, v in rows]
    return out


# ---------------------------------------------------------------------------------------------- the driver
def summary(res: dict) -> dict:
    ms = sorted(res.pop("ms"))
    per = res["B"]
    res.update({"mean_ms_per_frame": statistics.mean(ms), "median_ms_per_frame": statistics.median(ms),
                "p95_ms_per_frame": ms[min(len(ms) - 1, math.ceil(0.95 * len(ms)) - 1)],
                "max_ms_per_frame": ms[-1]})
    res["mean_ms_per_frame_per_problem"] = res["mean_ms_per_frame"] / per
    return res


OVERRIDES: list = []      # --set KEY=VALUE: settings of this checkout's tracker only (``for_tree``)
BASELINE_OVERRIDES: list = []   # --baseline-set KEY=VALUE: settings of the baseline's tracker only
ENV: dict = {}            # --env NAME=VALUE: environment of this checkout's processes only (``tree_env``)


def for_tree(name: str, spec: dict) -> dict:
    """The run spec of tree ``name``: this checkout ("current") with the ``--set`` overrides, the baseline with the
    ``--baseline-set`` ones."""
    return dict(spec, set=list(OVERRIDES if name == "current" else BASELINE_OVERRIDES))


def tree_env(tree: Path) -> dict:
    """The environment of a worker process of ``tree``: its package first on the path; this checkout's with the
    ``--env`` variables."""
    return dict(os.environ, PYTHONPATH=str(tree), **(ENV if Path(tree) == ROOT else {}))


def run(tree: Path, spec: dict) -> dict:
    """One worker on the source tree ``tree`` (this checkout or the baseline's worktree)."""
    env = tree_env(tree)
    t0 = time.time()
    proc = subprocess.run([sys.executable, __file__, "--_worker", json.dumps(spec)], env=env, capture_output=True,
                          text=True, cwd=tree)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark worker failed ({tree}, {spec}):\n{proc.stderr[-3000:]}")
    res = summary(json.loads(proc.stdout.strip().splitlines()[-1]))
    res["wall_s"] = time.time() - t0
    return res


def paired(trees: dict, spec: dict, chunk: int) -> dict:
    """Both trees track the same frames in two live worker processes that take turns, ``chunk`` frames each
    (the first of each pair alternating), so that the machine's drift, which is slow against a chunk, falls on
    both alike. Frames 1 and 2 are warm-up. Returns per tree the summary of its timed frames, and the ratio
    baseline / current of the chunks' total ms: its median over the chunks, its quartiles, and over all; and the
    largest difference between the two trees' poses at the last frame (0 where they compute the same)."""
    if spec["frames"] <= 3:
        raise ValueError(f"paired: frames 3.. are timed, so frames must exceed 3 (got {spec['frames']})")
    procs = {}
    for name, tree in trees.items():
        env = tree_env(tree)
        arg = json.dumps(for_tree(name, spec))
        procs[name] = subprocess.Popen([sys.executable, __file__, "--_paired_worker", arg], env=env,
                                       cwd=tree, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(name: str, req: str | None = None) -> dict:
        proc = procs[name]
        if req is not None:
            proc.stdin.write(req + "\n")
            proc.stdin.flush()
        out = proc.stdout.readline()
        if not out:
            raise RuntimeError(f"paired worker {name} ({trees[name]}) died; exit code {proc.wait()}")
        return json.loads(out)

    try:
        for name in procs:
            ask(name)
        for name in procs:                                                          # warm-up
            ask(name, "1 3")
        ms = {name: [] for name in procs}
        wall = {name: 0.0 for name in procs}
        chunks = []
        order = list(procs)
        for k, a in enumerate(range(3, spec["frames"], chunk)):
            b = min(a + chunk, spec["frames"])
            got = {}
            for name in (order if k % 2 == 0 else order[::-1]):
                got[name] = ask(name, f"{a} {b}")
                ms[name] += got[name]["ms"]
                wall[name] += got[name]["wall_ms"]
            chunks.append({name: sum(g["ms"]) for name, g in got.items()})
    finally:
        for proc in procs.values():
            proc.stdin.close()
            proc.wait()
    first, last = (got[name]["pose"] for name in (order[0], order[-1]))          # the last chunk's answers
    out = {"chunk_frames": chunk, "chunks": chunks,
           "last_pose_max_abs_diff": max(abs(x - y) for rx, ry in zip(first, last) for x, y in zip(rx, ry))}
    for name in procs:
        out[name] = summary({"B": spec["B"], "frames_timed": len(ms[name]), "ms": ms[name],
                             "wall_ms_per_frame": wall[name] / len(ms[name]),
                             "peak_rss_mb": got[name]["peak_rss_mb"]})
    if "baseline" in procs:
        r = sorted(c["baseline"] / c["current"] for c in chunks)
        q = lambda f: r[min(len(r) - 1, int(f * len(r)))]
        out["speedup"] = {"median_chunk": statistics.median(r), "quartiles": [q(0.25), q(0.75)],
                          "total": sum(c["baseline"] for c in chunks) / sum(c["current"] for c in chunks)}
    return out


def paired_lines(label: str, pr: dict) -> str:
    """The console summary of a ``paired`` result."""
    sp = pr["speedup"]
    rows = [f"{label} {name}: {pr[name]['mean_ms_per_frame']:.0f} ms/frame mean, {pr[name]['median_ms_per_frame']:.0f} "
            f"median, {pr[name]['p95_ms_per_frame']:.0f} p95, wall {pr[name]['wall_ms_per_frame']:.0f} ms/frame, "
            f"peak RSS {pr[name]['peak_rss_mb']:.0f} MB"
            for name in ("current", "baseline")]
    rows.append(f"{label}: the last frame's poses differ by at most {pr['last_pose_max_abs_diff']:.3g}; speed-up "
                f"(baseline / this, per chunk of {pr['chunk_frames']} frames): median {sp['median_chunk']:.2f}x, "
                f"quartiles {sp['quartiles'][0]:.2f}-{sp['quartiles'][1]:.2f}x, all frames {sp['total']:.2f}x")
    return "\n".join(rows)


def reference_ms(repeats: int = 5) -> float:
    """Milliseconds of a fixed single-thread workload (20 float32 256×256 matrix products and a 1e6-element
    sort), the best of ``repeats``: how fast the host is right now."""
    import torch

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    a, x = torch.randn(256, 256, generator=g), torch.randn(1_000_000, generator=g)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(20):
            a = torch.tanh(a @ a)
        torch.sort(x)
        best = min(best, time.perf_counter() - t)
    return 1000 * best


def worktree(ref: str) -> Path:
    """A detached ``git worktree`` of ``ref`` in a temporary folder (removed by ``drop_worktree``)."""
    path = Path(tempfile.mkdtemp(prefix="torchtrack-baseline-"))
    shutil.rmtree(path)
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), ref], check=True,
                   capture_output=True, text=True)
    return path


def drop_worktree(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)
    shutil.rmtree(path, ignore_errors=True)


def line(name: str, r: dict) -> str:
    return (f"{name}: {r['mean_ms_per_frame']:.0f} ms/frame mean, {r['median_ms_per_frame']:.0f} median, "
            f"{r['p95_ms_per_frame']:.0f} p95 ({r['mean_ms_per_frame_per_problem']:.0f} per problem at B={r['B']}), "
            f"{r['lm_iterations_per_frame']:.1f} LM iterations/frame, wall {r['wall_ms_per_frame']:.0f} ms/frame, "
            f"peak RSS {r['peak_rss_mb']:.0f} MB, "
            + (f"CPU {r['cpu_ms_per_frame']['this_process']:.0f} + {r['cpu_ms_per_frame']['hypothesis_processes']:.0f}"
               f" ms/frame ({r['cores_busy']:.2f} cores busy), " if "cpu_ms_per_frame" in r else "") +
            f"{r['images']} ({r['wall_s']:.0f} s)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="S4-synth data set folder (torchtrack synth --out DATA)")
    ap.add_argument("--out", default="bench_tracking.json")
    ap.add_argument("--frames", type=int, default=200, help="frames 0..frames-1 of DATA (B = 1)")
    ap.add_argument("--baseline", default=None, help="a commit to time against (git worktree), e.g. main~5")
    ap.add_argument("--rounds", type=int, default=2, help="alternating runs of this checkout and the baseline")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--batch", type=int, default=0, help="also B copies in one batched solve (0 = no)")
    ap.add_argument("--batch-frames", type=int, default=40)
    ap.add_argument("--recording", default=None, help="also a recording folder at its working scale")
    ap.add_argument("--recording-frames", type=int, default=60)
    ap.add_argument("--scaling", action="store_true", help="also 1/2/4/8 views and 0.5x/1x/2x resolution")
    ap.add_argument("--scaling-frames", type=int, default=23)
    ap.add_argument("--profile-frames", type=int, default=40, help="cProfile this many frames (0 = no profile)")
    ap.add_argument("--paired", type=int, default=0, metavar="CHUNK",
                    help="also time both trees side by side on frames 0..frames-1 (and the batch's and the "
                         "recording's), taking turns every CHUNK frames (needs --baseline; 0 = no)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a tracker setting of this checkout only (track.toml / recording.toml [track] keys, e.g. "
                         "tracker.correspondence_iters=3); the baseline keeps its defaults. Repeatable")
    ap.add_argument("--baseline-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a tracker setting of the baseline only (keys it knows). Repeatable")
    ap.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                    help="an environment variable of this checkout's processes only (e.g. LP_NUM_THREADS=1, "
                         "Mesa's rasteriser threads). Repeatable")
    ap.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_paired_worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._worker is not None:
        print(json.dumps(run_worker(json.loads(args._worker))))
        return 0
    if args._paired_worker is not None:
        paired_worker(json.loads(args._paired_worker))
        return 0
    OVERRIDES[:] = args.set
    BASELINE_OVERRIDES[:] = args.baseline_set
    for item in args.env:
        name, sep, value = item.partition("=")
        if not sep or not name:
            ap.error(f"--env: expected NAME=VALUE, got {item!r}")
        ENV[name] = value
    if args.paired and not args.baseline:
        ap.error("--paired needs --baseline")
    if args.data is None and args.recording is None and not args.scaling:
        ap.error("nothing to time: give --data, --recording or --scaling")
    trees = {"current": ROOT}
    base = worktree(args.baseline) if args.baseline else None
    if base is not None:
        trees["baseline"] = base
    report = {"machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                          "load_avg_1min_start": os.getloadavg()[0], "reference_ms_start": reference_ms()},
              "threads": args.threads, "baseline": args.baseline, "set": args.set,
              "baseline_set": args.baseline_set, "env": ENV, "runs": {}}
    try:
        if args.data:
            spec = {"kind": "dataset", "path": str(Path(args.data).resolve()), "frames": args.frames, "B": 1,
                    "threads": args.threads}
            rounds = []
            for k in range(args.rounds):
                order = list(trees) if k % 2 == 0 else list(trees)[::-1]
                got = {}
                for name in order:
                    got[name] = run(trees[name], for_tree(name, spec))
                    print(line(f"round {k + 1} {name}", got[name]), flush=True)
                rounds.append(got)
            report["runs"]["s4_b1"] = {"spec": spec, "rounds": rounds}
            if base is not None and rounds:
                ratios = [r["baseline"]["mean_ms_per_frame"] / r["current"]["mean_ms_per_frame"] for r in rounds]
                med = [r["baseline"]["median_ms_per_frame"] / r["current"]["median_ms_per_frame"] for r in rounds]
                report["speedup_mean"] = {"median": statistics.median(ratios), "per_round": ratios}
                report["speedup_median_frame"] = {"median": statistics.median(med), "per_round": med}
                print(f"speed-up (baseline / this, mean ms per frame): {statistics.median(ratios):.2f}x "
                      f"(rounds: {', '.join(f'{x:.2f}' for x in ratios)})", flush=True)
            if args.paired:
                report["runs"]["s4_b1_paired"] = pr = dict(paired(trees, spec, args.paired), spec=spec)
                print(paired_lines("paired", pr), flush=True)
            if args.profile_frames:
                pspec = dict(spec, frames=args.profile_frames + 3, profile=True)
                report["profile"] = {name: run(tree, for_tree(name, pspec)) for name, tree in trees.items()}
        def each_tree(key: str, label: str, spec: dict) -> None:
            report["runs"][key] = {"spec": spec, "results": {}}
            for name, tree in trees.items():
                report["runs"][key]["results"][name] = r = run(tree, for_tree(name, spec))
                print(line(f"{label} {name}", r), flush=True)

        if args.batch:
            bspec = {"kind": "dataset", "path": str(Path(args.data).resolve()), "frames": args.batch_frames,
                     "B": args.batch, "threads": args.threads}
            if args.paired:
                report["runs"]["s4_batch_paired"] = pr = dict(paired(trees, bspec, args.paired), spec=bspec)
                print(paired_lines(f"B={args.batch} paired", pr), flush=True)
            else:
                each_tree("s4_batch", f"B={args.batch}", bspec)
        if args.recording:
            rspec = {"kind": "recording", "path": str(Path(args.recording).resolve()),
                     "frames": args.recording_frames, "B": 1, "threads": args.threads}
            if args.paired:
                report["runs"]["recording_paired"] = pr = dict(paired(trees, rspec, args.paired), spec=rspec)
                print(paired_lines("recording paired", pr), flush=True)
            else:
                each_tree("recording", "recording", rspec)
        if args.scaling:
            rows = []
            for views, scale in ((1, 1.0), (2, 1.0), (4, 1.0), (8, 1.0), (4, 0.5), (4, 2.0)):
                sspec = {"kind": "scene", "views": views, "scale": scale, "frames": args.scaling_frames, "B": 1,
                         "threads": args.threads}
                r = run(ROOT, sspec)
                rows.append({"views": views, "scale": scale, **r})
                print(line(f"scene {views} views x{scale}", r), flush=True)
            report["runs"]["scaling"] = rows
    finally:
        if base is not None:
            drop_worktree(base)
    report["machine"].update({"load_avg_1min_end": os.getloadavg()[0], "reference_ms_end": reference_ms()})
    tmp = Path(args.out).with_name(Path(args.out).name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
