"""Time the batched Levenberg–Marquardt solver on point-to-line problems with the real rig (P = 34).

Usage: .venv/bin/python scripts/bench_solver.py [--out bench_solver.json] [--points 1000] [--iters 15]
       [--repeats 3] [--batches 1 8] [--threads N]

Each problem: ``--points`` mesh points (3 rows each: 1000 points ≈ 3000 rows) seen in 4 views, lines through
their true positions plus 3 mm noise, a start 10° off on eight joints, Huber loss on pixel-scaled residuals.
Reported per batch size B (median over the iterations of ``--repeats`` runs, convergence disabled so every run
does ``--iters`` iterations):
- ``ms_per_iteration``: one full LM iteration (modality residuals + rig Jacobian at the trial pose, IRLS
  normal equations, batched Cholesky solve, accept/reject), from the callback timestamps;
- the parts, timed separately: ``residuals_jacobian_ms`` (PointToLineModality.residuals with J, i.e.
  rig.jacobian + cross products), ``normal_equations_ms``, ``solve_ms`` (float64 Cholesky of B 34×34 systems);
- ``lm_result``: iterations to convergence and the final pose error with convergence enabled.
Writes a JSON record and prints it.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time

import torch

from torchtrack.core import atomic_write_json
from torchtrack.rig import Rig
from torchtrack.tracking.modalities import PointToLineModality, plucker_through
from torchtrack.tracking.solver import evaluate_modalities, levenberg_marquardt, normal_equations, solve_damped

PERTURBED = ("chest_x", "right_hip_x", "right_knee", "left_hip_z", "left_knee", "right_shoulder_z", "left_elbow",
             "neck_y")


def make_problem(rig: Rig, B: int, n_points: int, seed: int = 0):
    """Point-to-line modality, start pose (B, P) and true pose (B, P) for B random problems (float32)."""
    g = torch.Generator().manual_seed(seed)
    mesh = rig.mesh
    vid = torch.randperm(mesh.vertices.shape[0], generator=g)[:n_points]
    link_idx, local = mesh.vertex_link[vid], mesh.vertices[vid].float()[None]
    P = len(rig.param_names)
    truth = torch.zeros(B, P)
    truth[:, :3] = torch.tensor([0.0, 0.0, 0.9]) + 0.2 * torch.randn(B, 3, generator=g)
    truth[:, 3] = 2 * math.pi * torch.rand(B, generator=g)
    truth[:, 6:] = 0.2 * torch.randn(B, P - 6, generator=g)
    lo, hi = rig.lower.float(), rig.upper.float()
    truth = torch.minimum(torch.maximum(truth, lo + 0.05), hi - 0.05)
    X = rig.bound_points(truth, link_idx, local.expand(B, -1, -1))
    ang = torch.arange(4) * (math.pi / 2) + 0.25 * math.pi
    centres = torch.stack([3.5 * torch.cos(ang), 3.5 * torch.sin(ang), torch.full((4,), 2.2)], -1)
    C = centres[torch.arange(n_points) % 4].expand(B, -1, -1)
    n, m = plucker_through(C, X + 0.003 * torch.randn(X.shape, generator=g))
    start = truth.clone()
    names = list(rig.param_names)
    sign = torch.where(torch.rand(B, len(PERTURBED), generator=g) < 0.5, -1.0, 1.0)
    start[:, [names.index(j) for j in PERTURBED]] += math.radians(10) * sign
    start[:, :3] += 0.03
    start = torch.minimum(torch.maximum(start, lo), hi)
    mod = PointToLineModality(rig, link_idx, local, n, m, centers=C, focal=1000.0, pose=start, loss="huber",
                              loss_scale=2.0)
    return mod, start, truth, (lo, hi)


def time_ms(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t))
    return statistics.median(ts)


def bench(rig: Rig, B: int, n_points: int, iters: int, repeats: int) -> dict:
    mod, start, truth, (lo, hi) = make_problem(rig, B, n_points)
    stamps: list[list[float]] = []

    def cb(_state):
        stamps[-1].append(time.perf_counter())

    per_iter = []
    for _ in range(repeats + 1):                                          # first run = warm-up
        stamps.append([])
        t0 = time.perf_counter()
        stamps[-1].append(t0)
        levenberg_marquardt(start, [mod], iters, lower=lo, upper=hi, step_tol=-1.0, cost_tol=-1.0,
                            callback=cb)
        per_iter.append([1e3 * (b - a) for a, b in zip(stamps[-1][1:-1], stamps[-1][2:])])
    it_ms = [t for run in per_iter[1:] for t in run]

    blocks = evaluate_modalities([mod], start)
    H, g = normal_equations(blocks, [mod])
    lam = torch.full((B,), 1e-3, dtype=torch.float64)
    parts = {
        "residuals_jacobian_ms": time_ms(lambda: mod.residuals(start), 10 * repeats),
        "residuals_only_ms": time_ms(lambda: mod.residuals(start, with_jacobian=False), 10 * repeats),
        "rig_jacobian_ms": time_ms(lambda: rig.jacobian(start, mod.link_idx, mod.local), 10 * repeats),
        "normal_equations_ms": time_ms(lambda: normal_equations(blocks, [mod]), 10 * repeats),
        "solve_ms": time_ms(lambda: solve_damped(H, g, lam), 10 * repeats),
    }
    pose, info = levenberg_marquardt(start, [mod], 50, lower=lo, upper=hi)
    Xe = rig.bound_points(pose, mod.link_idx, mod.local.expand(B, -1, -1)) - \
        rig.bound_points(truth, mod.link_idx, mod.local.expand(B, -1, -1))
    return {
        "B": B, "rows_per_problem": 3 * n_points, "P": len(rig.param_names),
        "ms_per_iteration": round(statistics.median(it_ms), 2),
        "ms_per_iteration_per_problem": round(statistics.median(it_ms) / B, 2),
        **{k: round(v, 3) for k, v in parts.items()},
        "lm_result": {"iterations": info.iterations.tolist(), "converged": info.converged.tolist(),
                      "mean_point_error_mm": round(1e3 * Xe.norm(dim=-1).mean().item(), 3)},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_solver.json")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rig = Rig.load()
    results = [bench(rig, B, args.points, args.iters, args.repeats) for B in args.batches]
    with open("/proc/loadavg") as f:
        load = float(f.read().split()[0])
    record = {"torch": torch.__version__, "torch_threads": torch.get_num_threads(), "loadavg_1min": load,
              "machine": platform.processor() or platform.machine(), "dtype": "float32 (solve float64)",
              "iters_per_run": args.iters, "repeats": args.repeats, "results": results}
    atomic_write_json(args.out, record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
