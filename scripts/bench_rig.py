#!/usr/bin/env python
"""Time the rig's FK and analytic Jacobian for B = 1 and B = 64 poses on 3000 mesh vertices (default).

Usage: ``.venv/bin/python scripts/bench_rig.py [--out bench_rig.json] [--repeats 20] [--dtype float32]``
Prints one line per batch size and writes the numbers as JSON (median milliseconds).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from torchtrack.rig import Rig


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return 1000 * times[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--points", type=int, default=3000, help="mesh vertices used as points (0: all)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    rig = Rig.load(dtype=dtype)
    link_idx, local = rig.mesh.vertex_link, rig.mesh.vertices.unsqueeze(0)
    if 0 < args.points < len(link_idx):
        pick = torch.randperm(len(link_idx), generator=torch.Generator().manual_seed(0))[:args.points]
        link_idx, local = link_idx[pick], local[:, pick]
    N = int(link_idx.shape[0])
    out = {"points": N, "dtype": args.dtype, "threads": torch.get_num_threads(), "results": []}
    for B in (1, 64):
        pose = torch.zeros(B, rig.n_params, dtype=dtype)
        pose[:, 6:] = 0.2 * torch.randn(B, rig.n_params - 6, generator=torch.Generator().manual_seed(0))
        fk = median_ms(lambda: rig.link_transforms(pose), args.repeats)
        pts = median_ms(lambda: rig.bound_points(pose, link_idx, local), args.repeats)
        jac = median_ms(lambda: rig.jacobian(pose, link_idx, local), args.repeats)
        row = {"B": B, "fk_links_ms": fk, "fk_points_ms": pts, "fk_plus_jacobian_ms": jac}
        out["results"].append(row)
        print(f"B={B:3d} N={N}: FK (all links) {fk:.2f} ms, FK+points {pts:.2f} ms, "
              f"FK+points+Jacobian {jac:.2f} ms ({args.dtype}, {out['threads']} threads)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
