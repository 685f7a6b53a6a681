"""Reading pose files for classification and writing its results (JSON, npz, Fig. 9 / Fig. 4-style PNGs)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import torch

from torchtrack.core import InputError, atomic_save_npz, atomic_write_bytes, atomic_write_json
from torchtrack.retrieval.classify import Classification
from torchtrack.retrieval.features import FEATURE_NAMES
from torchtrack.retrieval.templates import STAR, MotionTemplate


def read_pose_file(path: str | Path, param_names: tuple[str, ...]) -> dict:
    """Read a ``groundtruth.npz`` or a run's ``poses.npz``: ``pose (T, P)``, ``param_names (P,)``, ``fps``; an
    optional ``labels (T,)`` (ground truth) is passed through, an optional ``frames (T,)`` (a run's data-set
    frame numbers, consecutive) gives ``first_frame``. Every problem is an InputError naming the field."""
    path = Path(path)
    src = str(path)
    if path.is_dir():
        for name in ("groundtruth.npz", "poses.npz"):
            if (path / name).is_file():
                path, src = path / name, str(path / name)
                break
    if not path.is_file():
        raise InputError(src, None, "file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise InputError(src, None, f"not a readable .npz file: {e}") from None
    for key in ("pose", "param_names", "fps"):
        if key not in data:
            raise InputError(src, key, "missing field")
    pose = data["pose"]
    if pose.ndim != 2 or pose.shape[0] < 2 or not np.issubdtype(pose.dtype, np.floating):
        raise InputError(src, "pose", f"expected a float array (T >= 2, P), got {pose.dtype} {pose.shape}")
    if not np.isfinite(pose).all():
        bad = int(np.nonzero(~np.isfinite(pose).all(1))[0][0])
        raise InputError(src, "pose", f"contains NaN or infinite values (first at frame {bad})")
    names = [str(s) for s in np.atleast_1d(data["param_names"])]
    if tuple(names) != tuple(param_names):
        raise InputError(src, "param_names", f"expected the rig's {len(param_names)} parameters "
                                             f"{list(param_names)[:3]}..., got {names[:3]}... ({len(names)})")
    if pose.shape[1] != len(names):
        raise InputError(src, "pose", f"has {pose.shape[1]} columns but param_names has {len(names)}")
    try:
        fps = float(np.asarray(data["fps"]).reshape(-1)[0])
    except (ValueError, IndexError):
        raise InputError(src, "fps", "not a number") from None
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(src, "fps", f"must be positive, got {fps}")
    first = 0
    if "frames" in data:      # a run's poses.npz: the data-set frame number of every row
        frames = np.asarray(data["frames"]).reshape(-1)
        if len(frames) != pose.shape[0] or not np.array_equal(frames, frames[0] + np.arange(len(frames))):
            raise InputError(src, "frames", "expected consecutive frame numbers, one per pose row")
        first = int(frames[0])
    out = {"source": src, "pose": torch.from_numpy(pose.astype(np.float64)), "fps": fps, "first_frame": first}
    if "labels" in data and len(data["labels"]) == pose.shape[0]:
        out["labels"] = np.asarray([str(s) for s in data["labels"]])
    return out


def label_runs(labels: list[str]) -> list[dict]:
    """Run-length summary [{label, start, end}] of per-frame labels ("" = none)."""
    runs = []
    for t, lab in enumerate(labels):
        if runs and runs[-1]["label"] == lab:
            runs[-1]["end"] = t
        else:
            runs.append({"label": lab, "start": t, "end": t})
    return runs


def write_classification(stem: Path, result: Classification, extra: dict, priors: list[dict],
                         first_frame: int = 0) -> list[Path]:
    """{stem}.json (hits, tau, per-frame labels, transferred priors) and {stem}.npz (Δ_p, Δ^min, Δ^arg).

    Hit and prior frames are capture frames numbered from ``first_frame`` (a run's first data-set frame; 0 for
    a ground truth); ``labels`` has one entry per input row."""
    names = result.class_names
    labels = ["" if k < 0 else names[k] for k in result.labels]
    hits = [h.to_dict() for h in result.hits]
    for h in hits:
        h["start"] += first_frame
        h["end"] += first_frame
    priors = [{**p, "start": p["start"] + first_frame, "end": p["end"] + first_frame} for p in priors]
    doc = {**extra, "tau": result.tau, "fps": result.fps, "n_frames": len(labels), "first_frame": first_frame,
           "classes": names, "hits": hits, "labels": labels, "label_runs": label_runs(labels), "priors": priors}
    p_json = atomic_write_json(stem.with_suffix(".json"), doc)
    p_npz = atomic_save_npz(stem.with_suffix(".npz"), deltas=result.deltas.numpy(),
                            delta_min=result.delta_min.numpy(), delta_arg=result.delta_arg.numpy(),
                            starts=result.starts.numpy(), frames30=result.frames30,
                            class_names=np.asarray(names, dtype=str), tau=np.asarray(result.tau),
                            labels=result.labels)
    return [p_json, p_npz]


# tab20's pairs: the gait classes first (L/R of a class in one hue), then the action classes
CLASS_COLOURS = ["#1f77b4", "#aec7e8", "#d62728", "#ff9896", "#2ca02c", "#98df8a", "#9467bd", "#c5b0d5", "#8c564b",
                 "#c49c94", "#e377c2", "#f7b6d2", "#7f7f7f", "#c7c7c7", "#bcbd22", "#dbdb8d", "#17becf", "#9edae5",
                 "#ff7f0e", "#ffbb78", "#393b79", "#6b6ecf", "#637939", "#b5cf6b", "#8c6d31", "#e7ba52", "#843c39",
                 "#d6616b", "#7b4173", "#ce6dbd"]   # then tab20b's


def plot_fig9(path: Path, result: Classification, truth: np.ndarray | None = None, title: str = "") -> Path:
    """Paper Fig. 9: Δ^min over the sequence, colour-coded by Δ^arg, blank above τ, hits marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = result.frames30
    d = result.delta_min.numpy()
    arg = result.delta_arg.numpy()
    fig, ax = plt.subplots(figsize=(12, 4.0), dpi=110)
    for p, name in enumerate(result.class_names):
        y = np.where((arg == p) & (d <= result.tau), d, np.nan)
        ax.plot(x, y, ".", ms=3, color=CLASS_COLOURS[p % len(CLASS_COLOURS)], label=name)
    ax.plot(x, np.where(d > result.tau, np.nan, d), "-", lw=0.4, color="0.6", zorder=0)
    ax.axhline(result.tau, color="k", lw=0.6, ls="--")
    for h in result.hits:
        c = CLASS_COLOURS[h.class_index % len(CLASS_COLOURS)]
        lane = h.class_index % 2                      # L and R classes on two lanes: overlapping hits stay visible
        ax.axvspan(h.start, h.end + 1, ymin=0.005 + 0.045 * lane, ymax=0.045 + 0.045 * lane, color=c, lw=0)
        ax.plot([h.end], [h.cost], "v", color=c, ms=5, mec="k", mew=0.4)
    if truth is not None:
        kinds = list(dict.fromkeys(truth.tolist()))
        grey = {k: str(0.35 + 0.5 * i / max(1, len(kinds) - 1)) for i, k in enumerate(kinds)}
        for run in label_runs(truth.tolist()):
            ax.axvspan(run["start"], run["end"] + 1, ymin=0.94, ymax=1.0, color=grey[run["label"]], lw=0)
            ax.text((run["start"] + run["end"]) / 2, result.tau * 1.12, run["label"], ha="center", va="bottom",
                    fontsize=7)
    ax.set_xlim(0, result.labels.shape[0])
    ax.set_ylim(0, result.tau * 1.3)
    ax.set_xlabel("capture frame")
    ax.set_ylabel("Δ^min")
    ax.set_title(title or f"Δ^min (colour = Δ^arg class; blank above τ = {result.tau}); bars: hits")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=7, ncol=min(len(result.class_names), 10),
              markerscale=3, frameon=False)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_fig4(path: Path, template: MotionTemplate) -> Path:
    """Paper Fig. 4: a quantized MT (white 0, black 1, grey *) with its marked MT priors outlined."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    q = template.quantized.numpy()
    img = np.where(q == STAR, 0.55, 1.0 - q)
    fig, ax = plt.subplots(figsize=(7, 8), dpi=110)
    ax.imshow(img, cmap="gray", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
    colours = {"foot_on_ground": "tab:red", "foot_to_front": "tab:orange", "hand_to_front": "tab:green",
               "elbow_bent": "tab:blue"}
    for p in template.priors:
        ax.add_patch(Rectangle((p.start - 0.5, p.feature - 1.5), p.end - p.start + 1, 1.0, fill=False,
                               ec=colours[p.kind], lw=2))
    ax.set_yticks(range(len(FEATURE_NAMES)))
    ax.set_yticklabels([f"{i + 1} {n}" for i, n in enumerate(FEATURE_NAMES)], fontsize=6)
    ax.set_xlabel("template column (30 Hz)")
    handles = [Rectangle((0, 0), 1, 1, fill=False, ec=c, lw=2) for c in colours.values()]
    ax.legend(handles, list(colours), loc="upper center", fontsize=7, bbox_to_anchor=(0.5, -0.05), ncol=4)
    ax.set_title(f"{template.name}: quantized MT (white 0, black 1, grey *), MT priors outlined", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
