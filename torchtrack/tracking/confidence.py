"""Per-frame tracking confidence from the images alone (no ground truth).

The tracker records, per frame and body link, the *silhouette agreement* a_l(t): the mean posterior p_f of the
pixels the link covers at the tracked pose, under the colour models learned up to the previous frame
(``RegionModality.link_agreement``, ``FrameInfo.agreement``). A limb on the person covers pixels of its own
colours; a limb that slid onto the background or onto another limb covers pixels the models give to the
background, and a_l drops. The reference is the start of the track, where the first pose is given:

    ā_l    = median of a_l(t) over frames 1..REFERENCE_FRAMES  (frame 0's models are fitted to frame 0 itself)
    r_l(t) = min(a_l(t) / ā_l, 1)                               relative agreement, (T, L)
    c(t)   = Σ_l w_l r_l(t),  w_l = link l's share of frame 0's silhouette pixels

so c = 1 where every link is explained as well as at the start, and c drops with the share of the body (by
area) that left the person. A track is flagged as *likely lost* where c stays below ``threshold`` for at least
``min_frames`` frames (``[confidence]`` in configs/track.toml).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchtrack.core import true_runs

REFERENCE_FRAMES = 10


@dataclass
class ConfidenceConfig:
    """``[confidence]`` in configs/track.toml.

    Attributes:
        threshold: frames with confidence below this are flagged; a run of ``min_frames`` of them is a
            likely lost track (warned about, listed in metrics.json).
        min_frames: shortest run of low-confidence frames that counts as lost.
    """

    threshold: float = 0.95
    min_frames: int = 3


def reference_agreement(agreement: np.ndarray) -> np.ndarray:
    """ā_l of the module docstring from the agreement rows (T, L) recorded so far (frame 0 first): the median
    over frames 1..REFERENCE_FRAMES, frame 0's row while there is no other. Returns (L,)."""
    a = np.asarray(agreement, dtype=np.float64)
    return a[0] if a.shape[0] < 2 else np.median(a[1:REFERENCE_FRAMES + 1], axis=0)


def relative_agreement(agreement: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """r_l(t) before the clip at 1: agreement (T, L) over reference (L,). Links without reference agreement
    get 1. Returns (T, L)."""
    a = np.asarray(agreement, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    ok = ref > 0
    return np.where(ok[None, :], a / np.where(ok, ref, 1.0)[None, :], 1.0)


def confidence_at(agreement: np.ndarray, reference: np.ndarray, pixels0: np.ndarray) -> np.ndarray:
    """c(t) of the module docstring for agreement rows (..., L) against the reference agreement (L,) and frame
    0's pixel counts (L,). Returns (...) in [0, 1]."""
    r = np.minimum(relative_agreement(np.atleast_2d(agreement), reference), 1.0)
    w = np.asarray(pixels0, dtype=np.float64)
    c = np.clip(r @ (w / max(float(w.sum()), 1.0)), 0.0, 1.0)
    return c.reshape(np.shape(agreement)[:-1])


def frame_confidence(agreement: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """c(t) of the module docstring from the recorded agreement (T, L) and pixel counts (T, L), frame 0 first.
    Returns (T,) in [0, 1]."""
    a = np.asarray(agreement, dtype=np.float64)
    n = np.asarray(pixels, dtype=np.float64)
    if a.ndim != 2 or a.shape != n.shape or a.shape[0] == 0:
        raise ValueError(f"agreement and pixels must be (T, L) alike, got {a.shape} and {n.shape}")
    return confidence_at(a, reference_agreement(a), n[0])


def weakest_links(agreement: np.ndarray, names: list[str], frames: np.ndarray, k: int = 3) -> list[str]:
    """The ``k`` links of lowest mean relative agreement over ``frames`` (e.g. a lost run), weakest first."""
    r = relative_agreement(agreement, reference_agreement(agreement))[np.asarray(frames)]
    order = np.argsort(r.mean(0))
    return [names[i] for i in order[:k]]


def low_runs(confidence: np.ndarray, threshold: float, min_frames: int) -> list[tuple[int, int]]:
    """Maximal runs [start, end] (inclusive) of at least ``min_frames`` consecutive frames with confidence
    below ``threshold``."""
    return true_runs((np.asarray(confidence) < threshold).tolist(), min_frames)


def summarize_confidence(agreement: np.ndarray, pixels: np.ndarray, names: list[str],
                         cfg: ConfidenceConfig | None = None) -> dict:
    """The metrics.json entry of one pass: per-frame confidence, its mean and minimum, the likely lost runs
    with their weakest links, and the share of frames flagged."""
    cfg = cfg or ConfidenceConfig()
    c = frame_confidence(agreement, pixels)
    runs = low_runs(c, cfg.threshold, cfg.min_frames)
    lost = [{"frames": [a, b], "min_confidence": float(c[a:b + 1].min()),
             "weakest_links": weakest_links(agreement, names, np.arange(a, b + 1))} for a, b in runs]
    flagged = sum(b - a + 1 for a, b in runs)
    return {"per_frame": [round(float(x), 4) for x in c], "mean": float(c.mean()), "min": float(c.min()),
            "threshold": cfg.threshold, "min_frames": cfg.min_frames, "lost": lost,
            "lost_frames": int(flagged), "lost_share": flagged / len(c)}


class LowConfidenceGate:
    """Opens after ``frames`` frames in a row of confidence below ``gate`` (the lost-track rule, counted from
    frame REFERENCE_FRAMES + 1 on, where the reference is fixed); ``gate`` ≤ 0 = always open. The pose prior of
    ``[pose_model]`` acts only at frames where it is open (``torchtrack.pipeline.track_pass``).

    Use per frame t: ``is_open()`` decides frame t from the frames before it, then ``update(t, c(t))``."""

    def __init__(self, gate: float, frames: int):
        self.gate, self.frames = float(gate), int(frames)
        self.low_run = 0                       # frames in a row, up to the last one updated, below the gate

    def is_open(self) -> bool:
        return self.gate <= 0 or self.low_run >= self.frames

    def update(self, t: int, confidence: float) -> None:
        if self.gate > 0 and t > REFERENCE_FRAMES:
            self.low_run = self.low_run + 1 if confidence < self.gate else 0


def gate_open_frames(confidence: np.ndarray, gate: float, frames: int) -> np.ndarray:
    """(T,) bool: the frames t ≥ 1 at which a ``LowConfidenceGate`` fed with ``confidence`` (T,) is open."""
    g = LowConfidenceGate(gate, frames)
    out = np.zeros(len(confidence), dtype=bool)
    for t, c in enumerate(np.asarray(confidence, dtype=np.float64)):
        out[t] = t > 0 and g.is_open()
        g.update(t, float(c))
    return out


# --- per limb ---------------------------------------------------------------------------------------------------
#
# The body's c(t) drops when any part leaves the person, and then says nothing of which. Per joint j, the same sum
# over the links of j's *limb* only,
#
#     c_j(t) = Σ_{l ∈ limb(j)} w_l r_l(t) / Σ_{l ∈ limb(j)} w_l,
#
# tells a lost leg from a well-tracked arm. limb(j) = the links moved by the topmost joint above j (j itself
# included) whose moved links form one unbranched chain: a hip's, knee's or ankle's limb is thigh, shin and foot;
# a joint whose own moved links branch (the chest: both arms and the head) keeps those.


def _is_chain(links: np.ndarray, parent: list[int]) -> bool:
    children = np.bincount([parent[l] for l in np.flatnonzero(links) if parent[l] >= 0 and links[parent[l]]],
                           minlength=len(parent))
    return bool((children <= 1).all())


def joint_limbs(moves: np.ndarray, parent: list[int]) -> np.ndarray:
    """limb(j) of the block comment above. moves: (J, L) bool, joint j moves link l (``Rig.moved_links``);
    parent: (L,) each link's parent among the L (−1 for none, ``Rig.link_parents``). Returns (J, L) bool."""
    moves = np.asarray(moves, dtype=bool)
    out = moves.copy()
    for j in range(len(moves)):
        above = [q for q in range(len(moves))
                 if moves[j].any() and (moves[q] >= moves[j]).all() and _is_chain(moves[q], parent)]
        if above:
            out[j] = moves[max(above, key=lambda q: moves[q].sum())]
    return out


def limb_confidence(agreement: np.ndarray, reference: np.ndarray, pixels0: np.ndarray,
                    limbs: np.ndarray) -> np.ndarray:
    """c_j(t) of the block comment above for agreement rows (..., L), the reference agreement (L,), frame 0's
    pixel counts (L,) and the limbs (J, L) of ``joint_limbs``. A limb without pixels at frame 0 gets 1.
    Returns (..., J) in [0, 1]."""
    r = np.minimum(relative_agreement(np.atleast_2d(agreement), reference), 1.0)
    w = np.asarray(limbs, dtype=np.float64) * np.asarray(pixels0, dtype=np.float64)[None, :]   # (J, L)
    tot = w.sum(1)
    c = np.where(tot > 0, (r @ w.T) / np.where(tot > 0, tot, 1.0), 1.0)
    return np.clip(c, 0.0, 1.0).reshape(*np.shape(agreement)[:-1], len(w))
