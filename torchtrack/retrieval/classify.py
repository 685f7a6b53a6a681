"""MT-based local classification (docs/retrieval.md §5; Baak et al. 2009, Sect. 3.2, Eqs. 5–7).

Given a template database (one quantized MT per class) and a feature sequence, compute the MT cost matrices
c^Q (Eq. 5 with the toolbox's length normalisation), the distance functions Δ_p = D_p[n_p - 1, :] by subsequence
DTW, Δ^min and Δ^arg (Eqs. 6, 7), the hits, and per-frame labels at the capture rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from torchtrack.retrieval.dtw import (
    backtrack_subsequence_path, compute_accumulated_cost_subsequence_dtw, compute_delta_min, select_hits,
)
from torchtrack.core import check_shape
from torchtrack.retrieval.features import N_FEATURES, compute_relational_features, subsample_indices
from torchtrack.retrieval.mtcost import STAR, compute_mt_cost
from torchtrack.retrieval.templates import MotionTemplate
from torchtrack.retrieval.threads import single_threaded


@dataclass
class Hit:
    """A classified segment. Frames are capture frames (inclusive); ``*30`` are the 30 Hz columns.

    ``path`` (K, 2) aligns expanded template columns (col 0) with 30 Hz sequence columns (col 1); ``origin``
    (n,) maps expanded template columns to the template's columns; ``frame_ranges`` (L30, 2) gives the first
    and last capture frame each 30 Hz column stands for."""
    class_name: str
    class_index: int
    start: int
    end: int
    cost: float
    start30: int
    end30: int
    path: np.ndarray = field(repr=False)
    origin: np.ndarray = field(repr=False)
    frame_ranges: np.ndarray = field(repr=False)
    ignored: tuple[int, ...] = ()      # 1-based features left out of the cost this hit was matched with

    def to_dict(self) -> dict:
        return {"class": self.class_name, "start": self.start, "end": self.end, "cost": round(self.cost, 6),
                "start30": self.start30, "end30": self.end30, "ignored_features": list(self.ignored)}


@dataclass
class Classification:
    """Everything classification computes (libfmp style: the intermediates are returned)."""
    class_names: list[str]
    deltas: torch.Tensor        # (P, L30) Δ_p
    starts: torch.Tensor        # (P, L30) start column of the best path ending at j
    delta_min: torch.Tensor     # (L30,) Eq. 6
    delta_arg: torch.Tensor     # (L30,) Eq. 7
    hits: list[Hit]
    labels: np.ndarray          # (T,) int: class index of the hit covering each capture frame, -1 for none
    tau: float
    fps: float
    frames30: np.ndarray        # (L30,) capture frame of each 30 Hz column


def frame_ranges_for(n_frames: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """30 Hz columns -> capture frames: (kept (L30,), ranges (L30, 2)); column j stands for capture frames
    [kept[j], kept[j+1] - 1] (the last one up to the end)."""
    kept = subsample_indices(n_frames, fps).numpy()
    last = np.append(kept[1:] - 1, n_frames - 1)
    return kept, np.stack([kept, np.maximum(kept, last)], axis=1)


def check_ignored_features(ignore: Sequence[int], where: str = "ignore") -> list[int]:
    """Validated 1-based feature numbers (docs/retrieval.md §3) to leave out of the MT cost: sorted, unique ints in
    [1, 41]; raises ValueError naming ``where`` otherwise."""
    out = []
    for f in ignore:
        if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or not 1 <= int(f) <= N_FEATURES:
            raise ValueError(f"{where}: feature numbers must be integers in [1, {N_FEATURES}], got {f!r}")
        out.append(int(f))
    return sorted(set(out))


def ignore_template_rows(values: torch.Tensor, ignore: Sequence[int]) -> torch.Tensor:
    """A quantized template (41, n) with the rows of the 1-based features ``ignore`` set to '*' (don't care), so
    that Eq. 5's cost counts neither their mismatches nor them in its normaliser."""
    if not ignore:
        return values
    out = values.clone()
    out[[f - 1 for f in ignore]] = STAR
    return out


@single_threaded
def compute_delta_functions(templates: list[MotionTemplate], features30: torch.Tensor,
                            ignore: Sequence[int] = ()) -> dict:
    """Δ_p for every template over one 30 Hz feature sequence.

    Args:
        templates: P MTs; features30: (41, L) bool.
        ignore: 1-based feature numbers treated as '*' in every template (e.g. the leg rows of a track whose legs
            the images do not pin down; ``[classify] tracked_ignore_features``).
    Returns:
        dict with deltas (P, L), starts (P, L), steps (list of (n_p, L) int8), origins (list of (n_p,) long),
        costs (list of (n_p, L)).
    """
    ignore = check_ignored_features(ignore)
    expanded = [(ignore_template_rows(v, ignore), w, o) for v, w, o in (t.expanded() for t in templates)]
    n_max = max(e[0].shape[1] for e in expanded)
    L = features30.shape[-1]
    # Pad each cost matrix at the bottom: rows beyond n_p never influence rows < n_p, so one batched DTW serves
    # templates of different lengths; Δ_p is read at row n_p - 1.
    C = torch.zeros(len(templates), n_max, L, dtype=torch.float64)
    costs = []
    for p, (vals, w, _) in enumerate(expanded):
        c = compute_mt_cost(vals, w, features30)
        C[p, : c.shape[0]] = c
        costs.append(c)
    D, step, start = compute_accumulated_cost_subsequence_dtw(C)
    rows = torch.tensor([e[0].shape[1] - 1 for e in expanded])
    pidx = torch.arange(len(templates))
    return {"deltas": D[pidx, rows], "starts": start[pidx, rows],
            "steps": [step[p, : rows[p] + 1] for p in range(len(templates))],
            "origins": [e[2] for e in expanded], "costs": costs}


@single_threaded
def classify_features(templates: list[MotionTemplate], features: torch.Tensor, fps: float,
                      tau: float, ignore: Sequence[int] = ()) -> Classification:
    """Classify a capture-rate feature sequence (41, T) bool: sub-sample to 30 Hz, Δ_p, Δ^min/Δ^arg, hits (§5),
    per-frame labels (a frame belongs to the lowest-cost hit covering it). ``ignore``: 1-based feature numbers
    left out of the cost (``compute_delta_functions``)."""
    check_shape(features, (N_FEATURES, None), "features")
    if not tau > 0:
        raise ValueError(f"tau must be positive, got {tau}")
    T = features.shape[-1]
    kept, ranges = frame_ranges_for(T, fps)
    f30 = features[..., torch.from_numpy(kept)]
    out = compute_delta_functions(templates, f30, ignore)
    deltas, starts = out["deltas"], out["starts"]
    dmin, darg = compute_delta_min(deltas)
    start_min = torch.gather(starts, 0, darg[None])[0]
    raw = select_hits(dmin, start_min, tau, darg)
    hits, ignored = [], tuple(check_ignored_features(ignore))
    for h in raw:
        path = backtrack_subsequence_path(out["steps"][h.class_index], h.end).numpy()
        if path[0, 1] != h.start:   # the propagated start and the backtracked path must agree
            raise RuntimeError(f"classify: path of the hit ending at {h.end} starts at {path[0, 1]}, not {h.start}")
        s, e = int(ranges[h.start, 0]), int(ranges[h.end, 1])
        hits.append(Hit(templates[h.class_index].name, h.class_index, s, e, h.cost, h.start, h.end, path,
                        out["origins"][h.class_index].numpy(), ranges, ignored))
    return Classification([t.name for t in templates], deltas, starts, dmin, darg, hits, frame_labels(hits, T),
                          float(tau), float(fps), kept)


def frame_labels(hits: list[Hit], n_frames: int) -> np.ndarray:
    """(T,) class index of the lowest-cost hit covering each capture frame, -1 where none does."""
    labels = np.full(n_frames, -1, dtype=np.int64)
    for h in sorted(hits, key=lambda h: h.cost):
        free = labels[h.start: h.end + 1] < 0
        labels[h.start: h.end + 1][free] = h.class_index
    return labels


def frame_overlap(hit: Hit, others: list[Hit]) -> int:
    """Number of ``hit``'s capture frames that some hit of ``others`` also covers."""
    covered = np.zeros(hit.end - hit.start + 1, dtype=bool)
    for g in others:
        a, b = max(hit.start, g.start), min(hit.end, g.end)
        if a <= b:
            covered[a - hit.start: b - hit.start + 1] = True
    return int(covered.sum())


def _check_same_sequence(a: Classification, b: Classification, where: str) -> None:
    if a.class_names != b.class_names or a.labels.shape != b.labels.shape or abs(a.fps - b.fps) > 1e-9 \
            or a.tau != b.tau:
        raise ValueError(f"{where}: the two classifications must be of the same sequence, templates, fps and tau")


def combine_classifications(primary: Classification, secondary: Classification,
                            max_overlap: float) -> Classification:
    """Hybrid classification (ours): every hit of ``primary`` (e.g. matched on all 41 features) and each hit of
    ``secondary`` (e.g. matched without the leg rows) whose capture frames overlap primary's hits on at most
    ``max_overlap`` (0-1) of its length. Where the tracked legs are good enough for the full MT cost to find a
    hit, that hit's alignment (which the leg rows sharpen) gives the priors; elsewhere the reduced matching fills
    in. Hits are ordered by cost, labels recomputed; Δ_p, Δ^min and Δ^arg are secondary's (the broader ones)."""
    _check_same_sequence(primary, secondary, "combine_classifications")
    if not 0.0 <= max_overlap <= 1.0:
        raise ValueError(f"combine_classifications: max_overlap must lie in [0, 1], got {max_overlap}")
    extra = [h for h in secondary.hits
             if frame_overlap(h, primary.hits) <= max_overlap * (h.end - h.start + 1)]
    hits = sorted(primary.hits + extra, key=lambda h: h.cost)
    return Classification(secondary.class_names, secondary.deltas, secondary.starts, secondary.delta_min,
                          secondary.delta_arg, hits, frame_labels(hits, len(secondary.labels)), secondary.tau,
                          secondary.fps, secondary.frames30)


def classify_points(templates: list[MotionTemplate], points: torch.Tensor, fps: float, tau: float,
                    up: int = 2) -> Classification:
    """Classify one motion given as points (T, 24, 3) (see ``features.POINT_NAMES``)."""
    F = compute_relational_features(points[None], fps, up)[0]
    return classify_features(templates, F, fps, tau)


def coverage(labels: np.ndarray, truth: np.ndarray, want: dict[str, set[int]]) -> dict[str, float]:
    """Fraction of the frames of each ground-truth segment kind covered by a hit of an accepted class.

    labels (T,) class indices (-1 none); truth (T,) segment names; want: segment name -> accepted class indices.
    """
    out = {}
    for kind, ok in want.items():
        m = truth == kind
        out[kind] = float(np.isin(labels[m], list(ok)).mean()) if m.any() else math.nan
    return out


def contact_lifts(heights: np.ndarray, speeds: np.ndarray, fps: float, window_s: float = 0.6,
                  margin: float = 0.03, slow: float = 0.6, slow_margin: float = 0.1,
                  min_contact_s: float = 0.1) -> list[int]:
    """Lift-off frames of one foot from ground-truth motion (for scoring, not for classification).

    Args:
        heights: (T,) height of the foot's lowest point (e.g. min of ankle and toes) in metres.
        speeds: (T,) speed of the foot (e.g. min of the ankle and toes speeds, as footHighVel uses) in m/s.
    The foot is on the ground where it is within ``margin`` of its lowest height over ±``window_s`` (every walking
    or jogging cycle has a stance inside such a window, so this follows the local ground level without a global
    threshold), or where it is slower than ``slow`` and within ``slow_margin`` of that level (a stance rolling
    onto the toes, with the heel already raised). A lift is the first frame after a contact phase of at least
    ``min_contact_s`` (shorter ones are toe-clearance dips in mid-swing). Unlike the footHighVel rising edges
    used for step segmentation (they need 3 slow 30 Hz columns, ``database.find_lifts``), this also finds the
    brief, sliding contacts of a change of gait.
    """
    h = np.asarray(heights, dtype=np.float64)
    v = np.asarray(speeds, dtype=np.float64)
    if h.shape != v.shape or h.ndim != 1:
        raise ValueError(f"contact_lifts: heights {h.shape} and speeds {v.shape} must be equal 1-D shapes")
    T = len(h)
    w = max(1, int(round(window_s * fps)))
    floor = np.lib.stride_tricks.sliding_window_view(np.pad(h, w, mode="edge"), 2 * w + 1).min(-1)
    contact = (h <= floor + margin) | ((v < slow) & (h <= floor + slow_margin))
    min_len = max(1, int(round(min_contact_s * fps)))
    lifts, run = [], 0
    for t in range(T):
        if contact[t]:
            run += 1
        else:
            if run >= min_len:
                lifts.append(t)
            run = 0
    return lifts


def starting_foot_ok(hits: list[Hit], lifts: dict[str, list[int]], tolerance: int) -> list[bool]:
    """Whether each hit's class foot (the name's last letter, L/R) is the foot that lifts at the start of the
    covered unit: the ground-truth lift nearest to the hit's first capture frame, within ``tolerance`` frames, must
    be of the class's foot (a tie with the other foot counts as wrong). ``lifts``: {"L": frames, "R": frames}."""
    out = []
    for h in hits:
        side = h.class_name[-1]
        other = "L" if side == "R" else "R"
        d = min((abs(t - h.start) for t in lifts.get(side, [])), default=math.inf)
        d_o = min((abs(t - h.start) for t in lifts.get(other, [])), default=math.inf)
        out.append(bool(d <= tolerance and d < d_o))
    return out
