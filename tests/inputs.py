"""Helpers of the input-validation tests: the InputError check and a PyAV re-mux that makes bad videos."""

from __future__ import annotations

import av
import pytest

from torchtrack.core import InputError


def assert_input_error(fn, source, field, *words):
    """``fn()`` raises one InputError naming ``source`` and ``field`` (both in the message), whose problem
    contains every one of ``words``; returns it."""
    with pytest.raises(InputError) as ei:
        fn()
    e = ei.value
    assert e.source == str(source) and str(source) in str(e), str(e)
    assert e.field == field and (field is None or field in str(e)), str(e)
    for w in words:
        assert w in e.problem, str(e)
    return e


def remux(src, dst, n_frames=None, slow_down=1):
    """Copy the first ``n_frames`` packets of ``src``'s video into ``dst`` (PyAV, no re-encoding), timestamps
    × slow_down (the demo's H.264 has no B-frames, so packets are frames)."""
    with av.open(str(src)) as inp, av.open(str(dst), "w") as out:
        ist = inp.streams.video[0]
        ost = out.add_stream_from_template(ist)
        k = 0
        for p in inp.demux(ist):
            if p.size == 0 or (n_frames is not None and k >= n_frames):
                continue
            p.pts, p.dts, p.duration = p.pts * slow_down, p.dts * slow_down, (p.duration or 0) * slow_down
            p.stream = ost
            out.mux(p)
            k += 1
    return dst
