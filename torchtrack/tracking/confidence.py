"""Per-frame tracking confidence from the images alone (no ground truth).

The tracker records, per frame and body link, the *silhouette agreement* a_l(t): the mean posterior p_f of the
pixels the link covers at the tracked pose, under the colour models learned up to the previous frame
(``RegionModality.link_agreement``, ``FrameInfo.agreement``). A limb on the person covers pixels of its own
colours (a_l near its frame-0 value, where the first pose is given); a limb that slid onto the background or
onto another limb covers pixels the models give to the background, and a_l drops.

    r_l(t) = a_l(t) / a_l(0)                         relative agreement, (T, L)
    c(t)   = Σ_l w_l min(r_l(t), 1) / Σ_l w_l         confidence of the frame, w_l = frame-0 pixels of link l

so c = 1 where every link is as well explained as at the start, and c drops with the share of the body
(by area) that left the person. A track is flagged as *likely lost* where c stays below ``threshold`` for at
least ``min_frames`` frames (``[confidence]`` in configs/track.toml).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ConfidenceConfig:
    """``[confidence]`` in configs/track.toml.

    Attributes:
        threshold: frames with confidence below this are flagged; a run of ``min_frames`` of them is a
            likely lost track (warned about, listed in metrics.json).
        min_frames: shortest run of low-confidence frames that counts as lost.
    """

    threshold: float = 0.8
    min_frames: int = 3


def relative_agreement(agreement: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """r_l(t) = a_l(t) / a_l(0): agreement (T, L) over reference (L,) (the frame-0 row). Links without
    frame-0 pixels get 1. Returns (T, L)."""
    a = np.asarray(agreement, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    ok = ref > 0
    return np.where(ok[None, :], a / np.where(ok, ref, 1.0)[None, :], 1.0)


def confidence_at(agreement: np.ndarray, reference: np.ndarray, pixels0: np.ndarray) -> np.ndarray:
    """c(t) of the module docstring for agreement rows (..., L) against the frame-0 agreement (L,) and pixel
    counts (L,). Returns (...) in [0, 1]."""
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
    return confidence_at(a, a[0], n[0])


def weakest_links(agreement: np.ndarray, names: list[str], frames: np.ndarray, k: int = 3) -> list[str]:
    """The ``k`` links of lowest mean relative agreement over ``frames`` (e.g. a lost run), weakest first."""
    r = relative_agreement(agreement, np.asarray(agreement)[0])[np.asarray(frames)]
    order = np.argsort(r.mean(0))
    return [names[i] for i in order[:k]]


def low_runs(confidence: np.ndarray, threshold: float, min_frames: int) -> list[tuple[int, int]]:
    """Maximal runs [start, end] (inclusive) of at least ``min_frames`` consecutive frames with confidence
    below ``threshold``."""
    low = np.asarray(confidence) < threshold
    runs, start = [], None
    for t, b in enumerate(np.append(low, False)):
        if b and start is None:
            start = t
        elif not b and start is not None:
            if t - start >= min_frames:
                runs.append((start, t - 1))
            start = None
    return runs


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
