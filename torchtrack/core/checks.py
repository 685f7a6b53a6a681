"""Validation of user-facing inputs: one clear error naming the file and the field."""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np
import torch


class InputError(ValueError):
    """A user-facing input is wrong. The message names the source (file) and the field."""

    def __init__(self, source: str | None, field: str | None, problem: str):
        self.source, self.field, self.problem = source, field, problem
        where = ": ".join(str(s) for s in (source, field) if s)
        super().__init__(f"{where}: {problem}" if where else problem)


def known_keys(section: Mapping, allowed: Iterable[str], source: str | None, table: str) -> dict:
    """``section`` (a config file's table) as a dict, after checking that it has no key outside ``allowed``; an
    unknown key raises InputError naming ``source`` (the file) and the key as ``table.key`` (the first unknown one;
    the message lists them all and the keys allowed)."""
    allowed = sorted(allowed)
    out = dict(section)
    unknown = sorted(set(out) - set(allowed))
    if unknown:
        raise InputError(source, f"{table}.{unknown[0]}", f"unknown key{'s' if len(unknown) > 1 else ''} {unknown}; "
                                                          f"expected some of {allowed}")
    return out


def check_shape(x, shape: Sequence[int | None], field: str, source: str | None = None):
    """Raise InputError unless ``x`` (tensor or array) has ``shape``; ``None`` matches any size, and a leading
    ``...`` (Ellipsis) matches any number of leading dimensions."""
    got = tuple(x.shape)
    want = list(shape)
    if want and want[0] is Ellipsis:
        want = want[1:]
        if len(got) < len(want):
            raise InputError(source, field, f"expected shape (..., {_fmt(want)}), got {got}")
        got_tail = got[len(got) - len(want):]
    else:
        if len(got) != len(want):
            raise InputError(source, field, f"expected shape ({_fmt(want)}), got {got}")
        got_tail = got
    for g, w in zip(got_tail, want):
        if w is not None and g != w:
            raise InputError(source, field, f"expected shape ({_fmt(shape)}), got {got}")
    return x


def check_finite(x, field: str, source: str | None = None):
    """Raise InputError if ``x`` holds NaN or infinite values."""
    ok = torch.isfinite(x).all().item() if isinstance(x, torch.Tensor) else np.isfinite(np.asarray(x)).all()
    if not ok:
        raise InputError(source, field, "contains NaN or infinite values")
    return x


def _fmt(shape) -> str:
    return ", ".join("..." if s is Ellipsis else ("*" if s is None else str(s)) for s in shape)
