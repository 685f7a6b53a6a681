"""Intra-op threading for the retrieval code's many small tensor operations.

The DTW recursions and the feature arithmetic run thousands of operations on tensors of a few thousand
elements. On a small shared CPU, torch's intra-op thread pool makes each such operation wait for a second
thread to be scheduled, which under load takes far longer than the operation itself, so the
retrieval entry points run single-threaded and restore the caller's setting afterwards.
"""

from __future__ import annotations

import contextlib
import functools

import torch


@contextlib.contextmanager
def intra_op_threads(n: int = 1):
    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if old != n:
            torch.set_num_threads(old)


def single_threaded(fn):
    """Decorator: run ``fn`` under ``intra_op_threads(1)``."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with intra_op_threads(1):
            return fn(*args, **kwargs)
    return wrapper
