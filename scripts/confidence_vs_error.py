"""Does the per-frame confidence flag the badly tracked frames? For runs on a data set with ground truth
(S4-synth): the correlation of the confidence with the true per-frame error, and the share of frames with error
> ``--bad-mm`` that the lost-track warning catches (and of the good frames it flags falsely).

    python scripts/confidence_vs_error.py RUN [RUN ...] [--iteration K] [--out confidence_vs_error.json]
        [--plot confidence_vs_error.png]

Reads RUN/metrics.json (the per-frame error) and RUN/iter<K>/agreement.npz (what the tracker recorded), computes
the confidence and the lost stretches as ``track`` does (``tracking/confidence.py``, ``[confidence]`` of
configs/track.toml unless ``--threshold`` / ``--min-frames``), and writes JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchtrack.core import load_config
from torchtrack.tracking.confidence import ConfidenceConfig, summarize_confidence


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def study(run: Path, iteration: int | None, bad_mm: float, cfg: ConfidenceConfig) -> dict:
    doc = json.loads((run / "metrics.json").read_text())
    rows = {r["iteration"]: r for r in doc["iterations"]}
    k = iteration if iteration is not None else max(rows)
    err = np.asarray(rows[k]["per_frame_mm"], dtype=np.float64)
    first = rows[k].get("frames", [0, len(err)])[0]
    with np.load(run / f"iter{k}" / "agreement.npz") as z:      # as recorded by the tracker
        conf = summarize_confidence(z["agreement"], z["pixels"], [str(n) for n in z["link_names"]], cfg)
    c = np.asarray(conf["per_frame"], dtype=np.float64)
    lost = np.zeros(len(c), dtype=bool)
    for a, b in (x["frames"] for x in conf["lost"]):
        lost[a:b + 1] = True
    c, lost = c[first:first + len(err)], lost[first:first + len(err)]
    confs = {k: conf}
    bad = err > bad_mm
    return {"run": str(run), "iteration": k, "frames": int(len(err)), "pearson": float(np.corrcoef(c, err)[0, 1]),
            "spearman": spearman(c, err), "bad_mm": bad_mm, "bad_frames": int(bad.sum()),
            "bad_caught": float(lost[bad].mean()) if bad.any() else None,
            "good_flagged": float(lost[~bad].mean()) if (~bad).any() else None,
            "flagged_frames": int(lost.sum()), "mean_error_flagged_mm": float(err[lost].mean()) if lost.any() else None,
            "mean_error_unflagged_mm": float(err[~lost].mean()) if (~lost).any() else None,
            "threshold": confs[k]["threshold"], "min_frames": confs[k]["min_frames"],
            "_c": c, "_err": err, "_lost": lost}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--iteration", type=int, default=None, help="default: the last iteration with both")
    ap.add_argument("--bad-mm", type=float, default=100.0)
    ap.add_argument("--threshold", type=float, default=None, help="default: [confidence] of configs/track.toml")
    ap.add_argument("--min-frames", type=int, default=None, help="default: [confidence] of configs/track.toml")
    ap.add_argument("--out", type=Path, default=Path("confidence_vs_error.json"))
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args()
    defaults = load_config(None, "track.toml").get("confidence", {})
    cfg = ConfidenceConfig(threshold=args.threshold if args.threshold is not None else defaults["threshold"],
                           min_frames=args.min_frames if args.min_frames is not None else defaults["min_frames"])
    res = [study(r, args.iteration, args.bad_mm, cfg) for r in args.runs]
    for r in res:
        print(f"{r['run']} iter {r['iteration']}: pearson {r['pearson']:+.2f}, spearman {r['spearman']:+.2f}; "
              f"frames > {r['bad_mm']:.0f} mm: {r['bad_frames']}, caught {r['bad_caught']}; good frames flagged "
              f"{r['good_flagged']}")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(len(res), 2, figsize=(13, 3.2 * len(res)), squeeze=False,
                                 gridspec_kw={"width_ratios": [3, 1]})
        for (a0, a1), r in zip(axes, res):
            t = np.arange(r["frames"])
            a0.plot(t, r["_err"], lw=0.8, color="tab:red", label="true error (mm)")
            a0.fill_between(t, 0, r["_err"].max(), where=r["_lost"], color="0.85", label="flagged lost")
            a0.set_ylabel("mm")
            b = a0.twinx()
            b.plot(t, r["_c"], lw=0.8, color="tab:blue", label="confidence")
            b.set_ylim(max(0.0, min(r["_c"].min(), r["threshold"]) - 0.02), 1.005)
            b.axhline(r["threshold"], color="tab:blue", ls=":", lw=0.8)
            a0.set_title(f"{Path(r['run']).name} iteration {r['iteration']}")
            a0.legend(loc="upper left", fontsize=7)
            a1.scatter(r["_c"], r["_err"], s=3, alpha=0.5)
            a1.set_xlabel("confidence")
            a1.set_ylabel("error (mm)")
            a1.set_title(f"spearman {r['spearman']:+.2f}")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    out = [{k: v for k, v in r.items() if not k.startswith("_")} for r in res]
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
