"""Compiled tensor kernels: ``kernel(fn, enabled)`` is ``torch.compile(fn, dynamic=True)`` or ``fn`` itself.

A few pure tensor functions of the tracker's hot path (the region modality's line distributions, line targets
and contour residuals, with ``[region] compile = true``) are each a few dozen small operations. Eager PyTorch
dispatches every one of them separately and writes every intermediate to memory; inductor fuses them into a few
C++ loop nests (docs/results.md, "Int32 triangle ids (exact), and compiled kernels (an option)"). The compiled
function computes the same thing up to floating-point rounding (its sums may add in another order), so a tracked
sequence with and without compilation parts after some frames, as under any perturbation of that size.

Costs and fall-backs:
- the first call of each kernel in a process traces and compiles it; inductor keeps the C++ on disk
  (``TORCHINDUCTOR_CACHE_DIR``, by default under the system's temporary folder), so later processes skip the
  build but still trace: a tracking run takes 13 s longer with that cache filled, 36 s with it empty;
- sizes are symbolic (``dynamic=True``): a new number of lines does not recompile (a size of 1 does: the finest
  scale's one sample per segment compiles the line distribution once more);
- where compilation fails (no C++ compiler, an inductor bug on this platform) the kernel warns once and runs
  eagerly from then on; ``TORCHTRACK_COMPILE=0`` in the environment turns every kernel eager.
"""

from __future__ import annotations

import os
import warnings
from typing import Callable

import torch

_COMPILED: dict = {}          # fn -> its compiled wrapper
_FAILED: set = set()          # fns whose compilation failed in this process (they run eagerly)


def compile_enabled(enabled: bool = True) -> bool:
    """Whether kernels asked for with ``enabled`` compile here: not when ``TORCHTRACK_COMPILE`` is ``0``."""
    return bool(enabled) and os.environ.get("TORCHTRACK_COMPILE", "1").strip() not in ("0", "false", "no", "off")


def kernel(fn: Callable, enabled: bool = True) -> Callable:
    """``fn`` compiled by ``torch.compile(dynamic=True)`` (kept per process), or ``fn`` itself when ``enabled`` is
    false, ``TORCHTRACK_COMPILE=0`` or its compilation failed before. Call the result as ``fn``."""
    if not compile_enabled(enabled) or fn in _FAILED:
        return fn
    if fn not in _COMPILED:
        _COMPILED[fn] = _Guarded(fn, torch.compile(fn, dynamic=True))
    return _COMPILED[fn]


class _Guarded:
    """Calls the compiled ``fn``; where that raises from dynamo or inductor, calls ``fn`` eagerly: an error of
    the inputs (a wrong shape) then raises from there, as without compilation; otherwise the compilation failed,
    and the kernel warns once and runs eagerly from then on."""

    def __init__(self, fn: Callable, compiled: Callable):
        self.fn, self.compiled = fn, compiled
        self.__name__ = getattr(fn, "__name__", "kernel")
        self.__doc__ = fn.__doc__

    def __call__(self, *args, **kwargs):
        if self.fn in _FAILED:
            return self.fn(*args, **kwargs)
        try:
            return self.compiled(*args, **kwargs)
        except Exception as exc:        # noqa: BLE001 — sorted below
            if not _is_compile_error(exc):
                raise
            out = self.fn(*args, **kwargs)      # an error of fn's own inputs raises here; compilation stays on
            _FAILED.add(self.fn)
            _COMPILED.pop(self.fn, None)
            first = (str(exc).strip().splitlines() or [""])[0][:200]
            warnings.warn(f"torchtrack: compiling {self.__name__} failed ({type(exc).__name__}: {first}); "
                          "it runs eagerly from now on (slower, the same results up to rounding)", RuntimeWarning,
                          stacklevel=2)
            return out


def _is_compile_error(exc: BaseException) -> bool:
    """Whether ``exc`` comes from dynamo or inductor (tracing, code generation, the C++ compiler), not from the
    traced function's own checks."""
    mods = {type(e).__module__ for e in _chain(exc)}
    return any(m.startswith(("torch._dynamo", "torch._inductor", "torch.fx", "torch._subclasses")) for m in mods)


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__
