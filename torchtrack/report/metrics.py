"""HumanEva error of tracked markers against ground truth (Sigal, Balan & Black, IJCV 2010; docs/benchmark.md §7).

Per frame t, D_t = (1/M) Σ_m ‖m̂_t,m − m_t,m‖ in millimetres (M = 15 virtual markers at joint centres and limb
ends, absolute world positions); the sequence is scored by the mean, the standard deviation (population, over
frames) and the maximum of D_t — the three numbers of the paper's Table 1 — and by the per-frame curve
(the paper's Fig. 11).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from torchtrack.core import InputError


def per_frame_error_mm(est, gt, est_names: Sequence[str] | None = None,
                       gt_names: Sequence[str] | None = None) -> np.ndarray:
    """D_t = mean over markers of the Euclidean distance, in mm.

    Args:
        est, gt: (T, M, 3) marker positions in metres (arrays or tensors).
        est_names, gt_names: marker names; when both are given, ``gt`` is reordered to ``est_names``
            (an InputError if a name is missing).
    Returns:
        (T,) float64 errors in millimetres.
    """
    est = np.asarray(est.detach().cpu() if isinstance(est, torch.Tensor) else est, dtype=np.float64)
    gt = np.asarray(gt.detach().cpu() if isinstance(gt, torch.Tensor) else gt, dtype=np.float64)
    if est_names is not None and gt_names is not None:
        gt_names = [str(n) for n in gt_names]
        missing = [n for n in est_names if n not in gt_names]
        if missing:
            raise InputError("groundtruth", "marker_names", f"missing markers {missing}")
        gt = gt[:, [gt_names.index(str(n)) for n in est_names]]
    if est.ndim != 3 or est.shape[-1] != 3 or est.shape != gt.shape:
        raise InputError(None, "markers", f"expected two (T, M, 3) arrays of one shape, got {est.shape} and {gt.shape}")
    return 1000.0 * np.linalg.norm(est - gt, axis=-1).mean(-1)


def summarize(per_frame_mm) -> dict:
    """{"mean_mm", "std_mm", "max_mm", "per_frame_mm"} of a (T,) error curve (σ over frames, population)."""
    e = np.asarray(per_frame_mm, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise InputError(None, "per_frame_mm", "no frames to score")
    return {"mean_mm": float(e.mean()), "std_mm": float(e.std()), "max_mm": float(e.max()),
            "per_frame_mm": [float(x) for x in e]}


def humaneva_error(est, gt, est_names=None, gt_names=None) -> dict:
    """``summarize(per_frame_error_mm(est, gt, ...))``: mean / σ / max in mm and the per-frame curve."""
    return summarize(per_frame_error_mm(est, gt, est_names, gt_names))


def error_by_segment(per_frame_mm, labels: Sequence[str]) -> dict:
    """Mean / max error per segment label (walk, walk2jog, jog, balance): {label: {"mean_mm", "max_mm", "n"}}."""
    e = np.asarray(per_frame_mm, dtype=np.float64)
    lab = np.asarray([str(x) for x in labels][: e.size])
    out = {}
    for name in dict.fromkeys(lab.tolist()):
        sel = e[lab == name]
        out[name] = {"mean_mm": float(sel.mean()), "max_mm": float(sel.max()), "n": int(sel.size)}
    return out


def error_by_marker(est, gt) -> np.ndarray:
    """Mean over frames of each marker's distance, (M,) mm (which limbs fail)."""
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    return 1000.0 * np.linalg.norm(est - gt, axis=-1).mean(0)
