"""S4-synth's difficulty plan per seed, without rendering a frame: which room draw and focal length
``torchtrack synth`` takes for a seed, and the colour overlap and subject height it predicts for them
(docs/benchmark.md §4's ranges are met by construction: ``synth.generate.prepare_scene``).

    python scripts/synth_plan.py --seeds 0,1,2,3 [--out plan.json]

Prints one row per seed (the noise does not enter the plan: the figures are taken on noise-free images) and
writes JSON.
"""

from __future__ import annotations

import argparse
import time

import torch

from torchtrack.core import atomic_write_json, load_config
from torchtrack.synth import generate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    print("| seed | room draw | own room's overlap C1-C4 | planned overlap C1-C4 | height span | focal px |")
    print("|---|---|---|---|---|---|")
    for seed in [int(s) for s in args.seeds.split(",")]:
        cfg = load_config(None, "s4_synth.toml")
        cfg["seed"] = seed
        t0 = time.perf_counter()
        plan = generate.prepare_scene(cfg).plan
        pred = plan["predicted"]
        row = {"seed": seed, "room_draw": plan["room_draw"], "focal_px": plan["focal_px"],
               "own_room_overlap": plan["candidates"][0]["bhattacharyya_rgb16"],
               "overlap": list(pred["bhattacharyya_rgb16"].values()), "height_span": pred["height_span_median"],
               "plan_s": time.perf_counter() - t0}
        rows.append(row)
        print(f"| {seed} | {row['room_draw']} | {' '.join(f'{x:.2f}' for x in row['own_room_overlap'])} | "
              f"{' '.join(f'{x:.2f}' for x in row['overlap'])} | {row['height_span']:.3f} | {row['focal_px']:.0f} |",
              flush=True)
    if args.out:
        atomic_write_json(args.out, {"rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
