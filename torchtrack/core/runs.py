"""Maximal runs of True in a sequence of flags (the MT priors' regions, the lost-track stretches)."""

from __future__ import annotations

from typing import Iterable


def true_runs(flags: Iterable[bool], min_length: int = 1) -> list[tuple[int, int]]:
    """Maximal runs of True of at least ``min_length`` elements: [(first, last), ...], both inclusive."""
    out, start = [], None
    flags = [bool(f) for f in flags]
    for c, on in enumerate(flags + [False]):
        if on and start is None:
            start = c
        elif not on and start is not None:
            if c - start >= min_length:
                out.append((start, c - 1))
            start = None
    return out
