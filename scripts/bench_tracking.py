"""Benchmark the tracker: median ms per frame, LM iterations per frame and peak memory for B = 1 and B = 8
problems (4 views, 656×490), each B in a fresh subprocess so that its peak RSS is its own.

    .venv/bin/python scripts/bench_tracking.py --out bench_tracking.json [--dataset data/s4] [--frames 13]

Without --dataset the scene is the rig mesh rendered over textured backgrounds walking 2 cm per frame with
swinging legs (the same kind of scene as tests/test_tracker.py, at full resolution). With --dataset the first
frames of that data set are tracked (its init pose; B copies of the sequence). The first two tracked frames
are warm-up and not timed. Memory is the subprocess's peak RSS (tracemalloc is not used: it slows the tracked
frames down).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time


def scene(width=656, height=490, frames=12):
    import torch

    from torchtrack.camera import look_at
    from torchtrack.render import Renderer
    from torchtrack.rig import Rig

    rig = Rig.load()
    f = 860.0
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    cams = [look_at(torch.tensor([6.5 * math.cos(a), 5.5 * math.sin(a), 2.3], dtype=torch.float64),
                    torch.tensor([0.0, 0.0, 0.9], dtype=torch.float64), K=K, width=width, height=height, name=f"C{i}")
            for i, a in enumerate(math.pi / 4 + math.pi / 2 * k for k in range(4))]
    g = torch.Generator().manual_seed(0)
    pal = torch.tensor([[0.55, 0.52, 0.48], [0.35, 0.40, 0.30], [0.65, 0.60, 0.50], [0.22, 0.26, 0.38],
                        [0.70, 0.70, 0.72], [0.55, 0.25, 0.20]])
    idx = torch.randint(0, len(pal), (4, height // 16 + 1, width // 16 + 1), generator=g)
    bg = pal[idx].repeat_interleave(16, 1).repeat_interleave(16, 2)[:, :height, :width]
    bg = ((bg + 0.05 * torch.randn(bg.shape, generator=g)).clamp(0, 1) * 255).round().to(torch.uint8)
    colours = {"skin": [0.80, 0.62, 0.50], "shirt": [0.55, 0.25, 0.20], "trousers": [0.22, 0.26, 0.38],
               "shoes": [0.15, 0.13, 0.12]}
    m = rig.mesh
    cols = torch.tensor([colours[gname] for gname in m.group_names])[m.vertex_group]
    names = list(rig.param_names)
    r = Renderer(width, height)
    poses, images = [], []
    for t in range(frames):
        p = torch.zeros(rig.n_params)
        p[names.index("root_tz")] = 0.9
        p[names.index("root_tx")] = 0.02 * t
        p[names.index("left_shoulder_x")], p[names.index("right_shoulder_x")] = 0.3, -0.3
        p[names.index("left_hip_z")] = 0.4 * math.sin(0.3 * t)
        p[names.index("right_hip_z")] = -0.4 * math.sin(0.3 * t)
        p[names.index("left_knee")] = -0.3 - 0.3 * math.sin(0.3 * t) ** 2
        poses.append(p)
        images.append(r.render(rig.mesh_vertices(p), m.faces, cams, colors=cols, background=bg, outputs=("rgb",))["rgb"])
    r.release()
    return rig, cams, poses[0], images


def bench_one(batch: int, frames: int, dataset: str | None, threads: int) -> dict:
    import torch

    from torchtrack.core import load_config
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import Tracker, config_from_dict

    torch.set_num_threads(threads)
    if dataset:
        from torchtrack.data import load_dataset
        rig = Rig.load()
        ds = load_dataset(dataset, param_names=rig.param_names)
        cams, pose0 = ds.cameras, ds.init_pose
        images = [ds.frames(t) for t in range(frames)]
        ds.close()
    else:
        rig, cams, pose0, images = scene(frames=frames)
    tc, rc, cc = config_from_dict(load_config(None, "track.toml"))
    tracker = Tracker(rig, cams, tc, rc, cc)
    tracker.start(pose0[None].repeat(batch, 1), images[0][None].repeat(batch, 1, 1, 1, 1))
    ms, iters, stages = [], [], []
    for t in range(1, frames):
        _, info = tracker.step(images[t][None].repeat(batch, 1, 1, 1, 1))
        if t > 2:
            ms.append(info.ms)
            iters.append(float(info.lm_iterations.float().mean()))
            stages.append(info.timing)
    ms.sort()
    mean = sum(ms) / len(ms)
    return {"B": batch, "frames_timed": len(ms), "median_ms_per_frame": ms[len(ms) // 2],
            "median_ms_per_frame_per_problem": ms[len(ms) // 2] / batch,
            # the mean includes the leg-hypothesis frames (every tracker.leg_hypothesis_every-th), the median not
            "mean_ms_per_frame": mean, "mean_ms_per_frame_per_problem": mean / batch,
            "lm_iterations_per_frame": sum(iters) / len(iters),
            "stage_ms_mean": {k: sum(s[k] for s in stages) / len(stages) for k in stages[0]},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "threads": threads}


def reference_ms(repeats: int = 5) -> float:
    """Milliseconds of a fixed single-thread workload (20 float32 256×256 matrix products and a 1e6-element
    sort), the best of ``repeats``: how fast the host is right now, since this VM's speed drifts ~2.5× between
    runs; divide a frame time by it to compare runs."""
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_tracking.json")
    ap.add_argument("--dataset", default=None)
    ap.add_argument("--frames", type=int, default=13)   # 10 timed frames, 2 of them leg-hypothesis frames
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--_one", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._one is not None:
        print(json.dumps(bench_one(args._one, args.frames, args.dataset, args.threads)))
        return 0
    ref_before = reference_ms()
    results = []
    for b in (int(x) for x in args.batches.split(",")):
        cmd = [sys.executable, __file__, "--_one", str(b), "--frames", str(args.frames), "--threads", str(args.threads)]
        if args.dataset:
            cmd += ["--dataset", args.dataset]
        t0 = time.time()
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        results.append(json.loads(out.strip().splitlines()[-1]))
        print(f"B={b}: {results[-1]['median_ms_per_frame']:.0f} ms/frame median, "
              f"{results[-1]['mean_ms_per_frame']:.0f} mean "
              f"({results[-1]['median_ms_per_frame_per_problem']:.0f} per problem), "
              f"{results[-1]['lm_iterations_per_frame']:.1f} LM iterations/frame, "
              f"peak RSS {results[-1]['peak_rss_mb']:.0f} MB ({time.time() - t0:.0f} s)")
    report = {"machine": {"cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
                          "python": platform.python_version(), "reference_ms_before": ref_before,
                          "reference_ms_after": reference_ms()},
              "images": "4 views 656x490", "source": args.dataset or "rendered rig scene", "results": results}
    with open(args.out, "w") as f:
        json.dump(report, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
