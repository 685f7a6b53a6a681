"""The hypothesis process's shared file (``torchtrack.tracking.parallel._SharedArena``); the process itself is
tested with the tracker (``tests/test_tracker.py``: its results equal those of one process)."""

import os

import pytest
import torch

from torchtrack.tracking.parallel import _SharedArena

pytestmark = pytest.mark.skipif(not _SharedArena.available(), reason="no os.memfd_create on this system")


def test_the_arena_hands_tensors_over_and_grows():
    """What the caller puts is what the other side gets (dtypes, shapes, None), at aligned places; a bigger job
    grows the file and the other side maps it anew; a job that fits reuses it."""
    fd = os.memfd_create("torchtrack-test")
    caller, worker = _SharedArena(fd), _SharedArena(os.dup(fd))
    g = torch.Generator().manual_seed(0)
    try:
        for scale in (1, 3, 2):
            job = {"images": None,
                   "cells": torch.randint(-1, 4096, (2, 4, 7 * scale, 9), generator=g, dtype=torch.int16),
                   "hist": torch.rand(2, 4, 5, 33, generator=g),
                   "odd": torch.arange(5, dtype=torch.int8)[::2]}              # not contiguous: copied as it reads
            where = caller.put(job)
            got = worker.get(where)
            assert got["images"] is None and set(got) == set(job)
            for k in ("cells", "hist", "odd"):
                assert got[k].dtype == job[k].dtype and torch.equal(got[k], job[k]), k
            assert all(p is None or p[0] % 64 == 0 for p in where["places"].values())
            assert worker.size == caller.size == where["size"]
            if scale == 2:
                assert where["size"] == size_3                             # the bigger file is kept
            size_3 = where["size"]
        got["hist"].zero_()                                                # one memory: the caller sees it
        assert float(caller.buf.view(torch.uint8).sum()) > 0
        off = where["places"]["hist"][0]
        assert caller.buf[off:off + 4 * 1320].view(torch.float32).abs().sum() == 0
    finally:
        caller.close()
        worker.close()
