"""Tracking priors from MT priors (docs/retrieval.md §6; Baak et al. 2009, Sect. 3.3): a hit's DTW path aligns template
columns with sequence frames, so a marked MT region (feature row, template columns) becomes a capture-frame
range of the classified sequence, e.g. "frames 812–840: left foot on ground".

Data only: the result is a list of tuples that the pipeline turns into tracker modalities; nothing here imports
the tracker.
"""

from __future__ import annotations

import numpy as np

from torchtrack.retrieval.classify import Hit
from torchtrack.retrieval.templates import MotionTemplate


def transfer_priors(hit: Hit, template: MotionTemplate) -> list[tuple[str, str, int, int]]:
    """Transfer ``template``'s MT priors along ``hit``'s alignment path.

    For a prior on template columns [c0, c1], the sequence columns aligned (by the path) to an expanded template
    column whose origin lies in [c0, c1] span [j0, j1] at 30 Hz; the prior holds on capture frames
    [first frame of j0, last frame of j1].

    Returns:
        list of (kind, side, start, end) in capture frames (inclusive), ordered as the template's priors; a prior
        with no aligned column (impossible for a complete path) is left out.
    """
    if template.name != hit.class_name:
        raise ValueError(f"transfer_priors: hit of class {hit.class_name!r} with template {template.name!r}")
    cols = hit.origin[hit.path[:, 0]]      # template column of each path step
    frames = hit.path[:, 1]
    out = []
    for p in template.priors:
        on = (cols >= p.start) & (cols <= p.end)
        if not on.any():
            continue
        j0, j1 = int(frames[on].min()), int(frames[on].max())
        out.append((p.kind, p.side, int(hit.frame_ranges[j0, 0]), int(hit.frame_ranges[j1, 1])))
    return out


def transfer_all_priors(hits: list[Hit], templates: list[MotionTemplate]) -> list[dict]:
    """``transfer_priors`` for every hit, as JSON-ready dicts (hit index, class, kind, side, start, end)."""
    by_name = {t.name: t for t in templates}
    out = []
    for k, h in enumerate(hits):
        for kind, side, s, e in transfer_priors(h, by_name[h.class_name]):
            out.append({"hit": k, "class": h.class_name, "kind": kind, "side": side, "start": s, "end": e})
    return out


def prior_frame_mask(priors: list[tuple[str, str, int, int]], n_frames: int, kind: str, side: str) -> np.ndarray:
    """(T,) bool: frames where some transferred prior of (kind, side) holds."""
    m = np.zeros(n_frames, dtype=bool)
    for k, s, a, b in priors:
        if k == kind and s == side:
            m[a: b + 1] = True
    return m
