"""Time the renderer: 4 views at 656×490 of a ~5k-triangle capsule figure, per set of outputs.

Usage: .venv/bin/python scripts/bench_render.py [--out bench_render.json] [--repeats 20] [--rig]
``--rig`` also times the bundled rig's surface mesh (rest pose, feet on the ground) with all outputs.
Writes a JSON record (median and min milliseconds per render call of all views) and prints it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time

import numpy as np
import torch
import trimesh

from torchtrack.camera import look_at
from torchtrack.core import atomic_write_json
from torchtrack.render import Renderer


def capsule_figure(target_faces: int = 5000) -> tuple[torch.Tensor, torch.Tensor]:
    """Torso, limbs (capsules) and a head (sphere), z up, about 1.75 m tall; ≈ target_faces triangles."""
    segs = [([0, 0, 0.9], [0, 0, 1.4], 0.15), ([0.1, -0.1, 0.9], [0.15, -0.1, 0.1], 0.07),
            ([-0.1, 0.1, 0.9], [-0.05, 0.1, 0.1], 0.07), ([0, -0.2, 1.35], [0.35, -0.35, 1.0], 0.05),
            ([0, 0.2, 1.35], [0.3, 0.05, 1.1], 0.05)]
    count = max(4, int(round(math.sqrt((target_faces - 1280) / (2 * len(segs))))))
    parts = []
    for a, b, r in segs:
        a, b = np.asarray(a, float), np.asarray(b, float)
        cap = trimesh.creation.capsule(height=np.linalg.norm(b - a), radius=r, count=[count, count])
        T = trimesh.geometry.align_vectors([0, 0, 1], (b - a) / np.linalg.norm(b - a))
        T[:3, 3] = (a + b) / 2
        parts.append(cap.apply_transform(T))
    parts.append(trimesh.creation.icosphere(subdivisions=3, radius=0.11).apply_translation([0, 0, 1.65]))
    mesh = trimesh.util.concatenate(parts)
    return torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces, dtype=torch.long)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_render.json")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--rig", action="store_true", help="also time the bundled rig's mesh")
    args = ap.parse_args()
    W, H = 656, 490
    verts, faces = capsule_figure()
    cams = [look_at((3.2 * math.cos(a), 3.2 * math.sin(a), 2.2), (0, 0, 0.9), fov=math.radians(50), width=W,
                    height=H, name=f"cam{i}") for i, a in enumerate(np.linspace(0.25 * math.pi, 2.25 * math.pi, 4,
                                                                                 endpoint=False))]
    colors = torch.rand(len(verts), 3)
    bg = torch.randint(0, 256, (4, H, W, 3), dtype=torch.uint8)
    t0 = time.perf_counter()
    r = Renderer(W, H)
    t_ctx = time.perf_counter() - t0
    cases = {"all": ("rgb", "mask", "depth", "tri_id"), "mask": ("mask",), "tri_id+depth": ("tri_id", "depth"),
             "rgb+bg": ("rgb",)}
    results = {}
    for name, outputs in cases.items():
        kw = dict(colors=colors, background=bg) if "rgb" in outputs else {}
        r.render(verts, faces, cams, outputs=outputs, **kw)            # warm-up: shader compile, allocation
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            r.render(verts, faces, cams, outputs=outputs, **kw)
            times.append(1e3 * (time.perf_counter() - t))
        results[name] = {"outputs": list(outputs), "median_ms": round(statistics.median(times), 2),
                         "min_ms": round(min(times), 2)}
    if args.rig:
        from torchtrack.rig import Rig
        rig = Rig.load()
        rv = rig.mesh_vertices(torch.zeros(len(rig.param_names))).float()
        rv = rv - torch.tensor([0.0, 0.0, rv[:, 2].min().item()])
        rf = rig.mesh.faces
        rc = torch.rand(len(rv), 3)
        r.render(rv, rf, cams, colors=rc, background=bg)
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            r.render(rv, rf, cams, colors=rc, background=bg)
            times.append(1e3 * (time.perf_counter() - t))
        results["rig_mesh_all"] = {"outputs": list(cases["all"]), "vertices": len(rv), "triangles": len(rf),
                                   "median_ms": round(statistics.median(times), 2), "min_ms": round(min(times), 2)}
    record = {"load_average_1min": round(os.getloadavg()[0], 2), "views": 4, "width": W, "height": H, "vertices": len(verts), "triangles": len(faces),
              "context_s": round(t_ctx, 3), "repeats": args.repeats, "torch_threads": torch.get_num_threads(),
              "gl_renderer": r.ctx.info["GL_RENDERER"], "machine": platform.processor() or platform.machine(),
              "results": results}
    cover = r.render(verts, faces, cams, outputs=("mask",))["mask"].float().mean().item()
    record["mask_fraction"] = round(cover, 3)
    atomic_write_json(args.out, record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
