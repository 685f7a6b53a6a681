"""Table 1 of Baak et al. 2009 and the figures of a run (Figs. 9-12): per-frame error of each iteration,
Δ^min with the hits and the allocated priors, and pose overlays on the images."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from torchtrack.core import InputError, atomic_write_bytes, read_json_object

PAPER = {  # Table 1 of the paper (HumanEva-II S4), mean / σ / max mm
    "no noise": {0: (79.1, 26.2, 165.9), 1: (51.8, 18.5, 134.1), 3: (47.9, 12.8, 105.8)},
    "noise 40": {0: (75.2, 28.2, 184.0), 1: (65.0, 24.2, 144.4), 3: (51.0, 15.5, 139.0)},
}


def load_metrics(run: str | Path, scored: bool = True) -> dict:
    """A run's metrics.json; with ``scored`` it must hold scored iterations (a data set with ground truth)."""
    path = Path(run) / "metrics.json"
    doc = read_json_object(path, "'iterations' (is this a tracking run folder?)")
    if not isinstance(doc.get("iterations"), list):
        raise InputError(str(path), "iterations", "missing: not the metrics.json of a tracking run")
    if scored and not doc["iterations"]:
        raise InputError(str(path), "iterations", "no scored iteration (was the data set without ground truth?)")
    return doc


def run_iterations(doc: dict) -> list[int]:
    """The iterations a run tracked (scored or not): from its timing records, else its error rows."""
    its = [t["iteration"] for t in doc.get("timing", {}).get("iterations", []) if "iteration" in t]
    return sorted(set(its or [r["iteration"] for r in doc["iterations"]]))


def iteration_summary(run: str | Path) -> dict:
    """A run's iterations as the seed and spread scripts record them: ``{"iterations": [{iteration, mean_mm,
    std_mm, max_mm}, ...], "total_s": ..., "ratio_last_to_initial": last mean / initial mean}`` (the ratio only
    with more than one iteration)."""
    doc = load_metrics(run)
    its = [{k: it[k] for k in ("iteration", "mean_mm", "std_mm", "max_mm")} for it in doc["iterations"]]
    out = {"iterations": its, "total_s": doc.get("timing", {}).get("total_s")}
    if len(its) > 1:
        out["ratio_last_to_initial"] = its[-1]["mean_mm"] / its[0]["mean_mm"]
    return out


def table1(runs: Sequence[tuple[str, dict]]) -> str:
    """The paper's Table 1 layout: rows initial step / iteration 1 / last iteration, mean / σ / max mm, one
    column block per run (e.g. without and with noise)."""
    rows = sorted({r["iteration"] for _, doc in runs for r in doc["iterations"]})
    pick = [k for k in (0, 1) if k in rows] + ([rows[-1]] if rows and rows[-1] > 1 else [])
    head = f"{'':<16}" + "".join(f"| {name:^26} " for name, _ in runs)
    sub = f"{'':<16}" + "".join(f"| {'mean':>8}{'σ':>8}{'max':>9} " for _ in runs)
    lines = [head, sub, "-" * len(sub)]
    for k in pick:
        label = "initial step" if k == 0 else f"iteration {k}"
        cells = []
        for _, doc in runs:
            r = next((r for r in doc["iterations"] if r["iteration"] == k), None)
            cells.append(f"| {r['mean_mm']:8.1f}{r['std_mm']:8.1f}{r['max_mm']:9.1f} " if r else f"| {'–':>25} ")
        lines.append(f"{label:<16}" + "".join(cells))
    base = [next(r for r in doc["iterations"] if r["iteration"] == 0)["mean_mm"] for _, doc in runs]
    last = [next(r for r in doc["iterations"] if r["iteration"] == pick[-1])["mean_mm"] for _, doc in runs]
    lines.append(f"{'last / initial':<16}" + "".join(f"| {b and l / b:25.2f} " for b, l in zip(base, last)))
    return "\n".join(lines)


def hit_coverage(hits: Sequence[dict], labels: Sequence[str]) -> dict:
    """How a classification's hits (dicts with inclusive frames ``start``, ``end`` and ``class``) lie on the
    ground-truth segment labels (T,): ``{"hits": n, "coverage": {label: share of its frames inside some hit},
    "reaching": {label: [[class, start, end, frames of that label], ...]}}`` (the issue's check: hits cover walking
    and jogging, none lies in the balancing). Reads labels only to report."""
    lab = np.asarray(list(labels))
    covered = np.zeros(lab.shape[0], dtype=bool)
    reaching: dict = {}
    for h in hits:
        a, b = int(h["start"]), int(h["end"]) + 1
        covered[a:b] = True
        for name, n in zip(*np.unique(lab[a:b], return_counts=True)):
            reaching.setdefault(str(name), []).append([h.get("class"), a, b - 1, int(n)])
    return {"hits": len(hits), "coverage": {str(k): float(covered[lab == k].mean()) for k in dict.fromkeys(lab)},
            "reaching": reaching}


def format_coverage(cov: dict) -> str:
    """One line: the hit count and each label's covered share."""
    return f"{cov['hits']} hits; " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in cov["coverage"].items())


def prior_effect(doc: dict, run: str | Path) -> list[dict]:
    """Where the priors helped: for every iteration k ≥ 1 and prior kind, the frames that kind acted on
    (RUN/iter<k>/priors.json) and the mean change of the per-frame error there against the initial step and
    against iteration k−1 (mm; negative = better), plus the same for the frames where no prior acted.

    Returns rows {"iteration", "kind", "frames", "vs_initial_mm", "vs_previous_mm"} (kind "none" = no prior)."""
    its = {r["iteration"]: r for r in doc["iterations"]}
    if 0 not in its:
        return []
    first = its[0].get("frames", [0])[0]
    err = {k: np.asarray(r["per_frame_mm"], dtype=float) for k, r in its.items()}
    T = len(err[0])
    rows = []
    for k in sorted(k for k in its if k > 0 and k - 1 in its):
        path = Path(run) / f"iter{k}" / "priors.json"
        if not path.is_file():
            continue
        specs = read_json_object(path, "'priors'").get("priors", [])
        masks: dict[str, np.ndarray] = {}
        for sp in specs:
            m = masks.setdefault(sp["kind"], np.zeros(T, dtype=bool))
            lo, hi = max(int(sp["start"]) - first, 0), min(int(sp["end"]) + 1 - first, T)
            if hi > lo:
                m[lo:hi] = True
        acted = np.zeros(T, dtype=bool)
        for m in masks.values():
            acted |= m
        masks["none"] = ~acted
        for kind, m in masks.items():
            n = int(m.sum())
            rows.append({"iteration": k, "kind": kind, "frames": n,
                         "vs_initial_mm": float(np.mean(err[k][m] - err[0][m])) if n else None,
                         "vs_previous_mm": float(np.mean(err[k][m] - err[k - 1][m])) if n else None})
    return rows


def format_prior_effect(rows: Sequence[dict]) -> str:
    """``prior_effect`` rows as a text table."""
    lines = [f"{'iteration':>9} {'prior kind':<16}{'frames':>7}{'vs initial':>12}{'vs previous':>13}  (mm)"]
    for r in rows:
        f = lambda x: f"{x:+12.1f}" if x is not None else f"{'–':>12}"   # noqa: E731
        lines.append(f"{r['iteration']:>9} {r['kind']:<16}{r['frames']:>7}{f(r['vs_initial_mm'])}"
                     f"{f(r['vs_previous_mm'])[1:]:>13}")
    return "\n".join(lines)


def _fig_bytes(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_errors(doc: dict, path: str | Path, labels: Optional[Sequence[str]] = None, title: str = "") -> Path:
    """Paper Fig. 11: the per-frame error (mm) of every iteration, segments shaded."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(12, 3.8), dpi=110)
    first = doc["iterations"][0].get("frames", [0])[0]
    if labels is not None:
        _shade_segments(ax, labels, first)
    for r in doc["iterations"]:
        e = np.asarray(r["per_frame_mm"])
        ax.plot(first + np.arange(e.size), e, lw=0.9,
                label=f"{'initial' if r['iteration'] == 0 else 'iteration %d' % r['iteration']}: "
                      f"{r['mean_mm']:.1f} mm")
    ax.set_xlabel("frame")
    ax.set_ylabel("error (mm)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title or "HumanEva error per frame (mean over 15 markers)")
    fig.tight_layout()
    return atomic_write_bytes(path, _fig_bytes(fig))


def plot_confidence(doc: dict, path: str | Path, labels: Optional[Sequence[str]] = None, title: str = "") -> Path:
    """The per-frame tracking confidence of every iteration (``tracking/confidence.py``; needs no ground
    truth), the warning threshold dotted and the likely lost stretches of the last iteration shaded."""
    plt = _plt()
    confs = doc.get("confidence", [])
    if not confs:
        raise ValueError("the run's metrics.json has no per-frame confidence (tracked before it was recorded)")
    fig, ax = plt.subplots(figsize=(12, 3.4), dpi=110)
    if labels is not None:
        _shade_segments(ax, labels)
    for c in confs:
        y = np.asarray(c["per_frame"])
        ax.plot(np.arange(y.size), y, lw=0.9,
                label=f"{'initial' if c['iteration'] == 0 else 'iteration %d' % c['iteration']}: mean {c['mean']:.2f}, "
                      f"{c['lost_frames']} frames likely lost")
    for a, b in (x["frames"] for x in confs[-1]["lost"]):
        ax.axvspan(a, b + 1, color="0.8", alpha=0.6, lw=0, zorder=0)
    ax.axhline(confs[-1]["threshold"], color="0.3", ls=":", lw=0.8)
    low = min(min(c["min"] for c in confs), confs[-1]["threshold"])
    ax.set_ylim(max(0.0, low - 0.2 * (1 - low) - 0.01), 1.005)
    ax.set_xlabel("frame")
    ax.set_ylabel("confidence")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(title or "tracking confidence per frame (share of the body explained as well as at frame 0)")
    fig.tight_layout()
    return atomic_write_bytes(path, _fig_bytes(fig))


def _shade_segments(ax, labels: Sequence[str], first: int = 0) -> None:
    lab = list(labels)
    start = 0
    for t in range(1, len(lab) + 1):
        if t == len(lab) or lab[t] != lab[start]:
            if start >= first:
                ax.axvspan(start, t, color={"walk": "#f0f0ff", "walk2jog": "#fff0e0", "jog": "#ffe8e8"}
                           .get(lab[start], "#f0fff0"), lw=0, zorder=0)
                ax.text((start + t) / 2, 0.98, lab[start], transform=ax.get_xaxis_transform(), ha="center",
                        va="top", fontsize=7, color="0.4")
            start = t


KIND_ROWS = ["foot_on_ground", "foot_to_front", "hand_to_front", "elbow_bent", "pose"]


def plot_priors(priors_json: str | Path, path: str | Path, n_frames: int, labels: Optional[Sequence[str]] = None,
                title: str = "") -> Path:
    """The allocated priors of one iteration as bars over the frames (one lane per kind and side),
    opacity = confidence."""
    doc = json.loads(Path(priors_json).read_text())
    specs = doc["priors"] if isinstance(doc, dict) else doc
    plt = _plt()
    lanes = [(k, s) for k in KIND_ROWS for s in (("left", "right") if k != "pose" else ("both",))]
    fig, ax = plt.subplots(figsize=(12, 3.4), dpi=110)
    if labels is not None:
        _shade_segments(ax, labels)
    for p in specs:
        if (p["kind"], p["side"]) not in lanes:
            continue
        y = lanes.index((p["kind"], p["side"]))
        ax.barh(y, p["end"] - p["start"] + 1, left=p["start"], height=0.7,
                color="#1f77b4" if p["side"] != "left" else "#d62728", alpha=0.25 + 0.75 * p["confidence"], lw=0)
    ax.set_yticks(range(len(lanes)), [f"{k} {s}" for k, s in lanes], fontsize=7)
    ax.set_xlim(0, n_frames)
    ax.invert_yaxis()
    ax.set_xlabel("frame")
    ax.set_title(title or "allocated priors")
    fig.tight_layout()
    return atomic_write_bytes(path, _fig_bytes(fig))
