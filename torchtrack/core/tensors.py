"""Tensor helpers for the hot paths.

``small_sum``: a sum over a dimension of two to four entries (the x, y, z of a point, a 3×3 row) as one add per
entry. ATen's reduction kernel adds so few entries one after another, so the values are the same to the bit, but
its set-up costs more than the adds: on the CPU, summing the last dimension of (1440, 3) float64 products takes
~43 µs against ~11 µs, of (1440, 3, 3) ~116 µs against ~15 µs (``tests/test_tensors.py`` checks the equality).

``index_dtype``: int32 for indices into tables that it can address (half the memory traffic of int64 on the
tracker's (lines × samples) index arrays; ``index_select`` takes them, ``torch.take`` does not), int64 beyond.
"""

from __future__ import annotations

import torch

SMALL_SUM_MAX = 4       # up to this many entries ATen's sum adds in order (beyond it, in another order)


def small_sum(x: torch.Tensor, dim: int = -1, keepdim: bool = False) -> torch.Tensor:
    """``x.sum(dim, keepdim)``, as sequential adds where ``x.shape[dim]`` ≤ ``SMALL_SUM_MAX`` (the same values);
    ``x.sum`` itself otherwise. x: any floating tensor."""
    n = x.shape[dim]
    if not 2 <= n <= SMALL_SUM_MAX:
        return x.sum(dim, keepdim=keepdim)
    parts = x.unbind(dim)
    acc = parts[0] + parts[1]
    for p in parts[2:]:
        acc = acc + p
    return acc.unsqueeze(dim) if keepdim else acc


def index_dtype(*numels: int) -> torch.dtype:
    """torch.int32 where every table of these numbers of entries can be indexed by it, else torch.int64."""
    return torch.int32 if max(numels) < (1 << 31) else torch.long
