"""`make demo`: the main job on built-in data.

Synthesizes a shortened S4-synth (walk, walk-to-jog, jog and balance from real motion capture, 4 cameras at
656×490) and writes a contact sheet with the ground-truth markers drawn. Later stages (tracking, retrieval,
the prior-stabilised iterations) extend this script as they land.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from torchtrack.cli import main as cli


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="output folder")
    ap.add_argument("--segments", default="walk:90,walk2jog:30,jog:90,balance:150",
                    help="segment lengths of the short S4-synth")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    data = out / "s4_short"
    t0 = time.perf_counter()
    rc = cli(["synth", "--out", str(data), "--segments", args.segments, "--seed", str(args.seed), "--overwrite"])
    if rc:
        return rc
    rc = cli(["sheet", str(data), "--out", str(out / "contact_sheet.png")])
    if rc:
        return rc
    print(f"demo done in {time.perf_counter() - t0:.0f} s: look at {out / 'contact_sheet.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
