"""The results table of finished runs on data sets with ground truth, as Markdown and JSON: per run the mean /
σ / max error (mm) of the initial step, iteration 1 and the last iteration, the last-to-initial ratio, and the
mean per segment (walk, walk2jog, jog, balance) of the initial step and the last iteration.

    python scripts/results_table.py RUN [RUN ...] [--names "A;B;..."] [--out table.json]

Reads RUN/metrics.json only (``torchtrack track`` writes it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SEGMENTS = ("walk", "walk2jog", "jog", "balance")


def row(run: Path, name: str) -> dict:
    doc = json.loads((run / "metrics.json").read_text())
    its = {r["iteration"]: r for r in doc["iterations"]}
    if not its:
        raise SystemExit(f"{run}/metrics.json: no scored iterations (no ground truth?)")
    first, last = its[min(its)], its[max(its)]
    conf = {c["iteration"]: c for c in doc.get("confidence", [])}
    return {"name": name, "run": str(run), "iterations": sorted(its),
            "mms": {k: [its[k]["mean_mm"], its[k]["std_mm"], its[k]["max_mm"]] for k in sorted(its)},
            "ratio_last_to_initial": last["mean_mm"] / first["mean_mm"],
            "segments_initial": {s: first["by_segment"].get(s, {}).get("mean_mm") for s in SEGMENTS},
            "segments_last": {s: last["by_segment"].get(s, {}).get("mean_mm") for s in SEGMENTS},
            "lost_share": {k: conf[k]["lost_share"] for k in conf}}


def markdown(rows: list[dict]) -> str:
    def f(x):
        return "–" if x is None else f"{x:.1f}"

    lines = ["| run | initial (mean / σ / max) | iteration 1 | last | last / initial | walk | walk2jog | jog | "
             "balance |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["mms"]
        k0, kl = r["iterations"][0], r["iterations"][-1]
        it1 = " / ".join(f(x) for x in m[1]) if 1 in m else "–"
        seg = [f"{f(r['segments_initial'][s])} → {f(r['segments_last'][s])}" for s in SEGMENTS]
        lines.append(f"| {r['name']} | {' / '.join(f(x) for x in m[k0])} | {it1} | "
                     f"{' / '.join(f(x) for x in m[kl])} (iter {kl}) | {r['ratio_last_to_initial']:.2f}× | "
                     + " | ".join(seg) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--names", default=None, help="semicolon-separated (default: the folder names)")
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args()
    names = args.names.split(";") if args.names else [r.name for r in args.runs]
    if len(names) != len(args.runs):
        raise SystemExit("--names: one name per run")
    rows = [row(r, n) for r, n in zip(args.runs, names)]
    print(markdown(rows))
    if args.out:
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(rows, indent=1))
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
