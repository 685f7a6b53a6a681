"""Ablation of the beyond-the-paper prior options (issue 5): confidence-weighted priors and the safeguard,
each on/off, one prior-stabilised iteration from a shared initial step, written as JSON.

    python scripts/ablation.py DATA --initial RUN0 --out runs/ablation_s4 [--frames 600]

RUN0 is a finished run (its iter0 is reused: tracking is causal, so its first FRAMES frames are exactly the
initial step of the shortened sequence). Each variant is a full `torchtrack track ... --iterations 1` run in
OUT/<variant>; the summary (mean/σ/max mm of the initial step and of iteration 1 per variant) goes to
OUT/ablation.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchtrack.cli import main as cli
from torchtrack.core import atomic_write_json

VARIANTS = {
    "baseline": [],
    "confidence": ["priors.confidence.tau_margin=true", "priors.confidence.agreement=true"],
    "safeguard": ["priors.safeguard.enabled=true"],
    "confidence+safeguard": ["priors.confidence.tau_margin=true", "priors.confidence.agreement=true",
                             "priors.safeguard.enabled=true"],
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--initial", required=True, help="run folder whose iter0 is the shared initial step")
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=None, help="track frames 0..FRAMES-1 (default: all)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of " + ",".join(VARIANTS))
    args = ap.parse_args()
    out = Path(args.out)
    summary = {"data": args.data, "initial": args.initial, "frames": args.frames, "variants": {}}
    for name in args.variants.split(","):
        run = out / name
        cmd = ["track", args.data, "--out", str(run), "--overwrite", "--iterations", "1", "--initial", args.initial,
               "--no-progress", "--no-tb"]
        if args.frames:
            cmd += ["--frames", f"0:{args.frames}"]
        for s in VARIANTS[name]:
            cmd += ["--set", s]
        print("$ torchtrack " + " ".join(cmd), flush=True)
        if cli(cmd):
            return 1
        doc = json.loads((run / "metrics.json").read_text())
        summary["variants"][name] = {
            "settings": VARIANTS[name],
            **{f"iter{r['iteration']}": {k: round(r[k], 1) for k in ("mean_mm", "std_mm", "max_mm")}
               for r in doc["iterations"]},
            "priors": doc["timing"]["iterations"][1].get("priors"),
            "hits": doc["timing"]["iterations"][1].get("hits"),
        }
        atomic_write_json(out / "ablation.json", summary)
    for name, v in summary["variants"].items():
        print(f"{name:>22}: initial {v['iter0']['mean_mm']:.1f} -> iteration 1 {v['iter1']['mean_mm']:.1f} mm "
              f"(σ {v['iter1']['std_mm']:.1f}, max {v['iter1']['max_mm']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
