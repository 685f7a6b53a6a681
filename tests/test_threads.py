"""``torchtrack.core.threads``: background threads at a lower priority."""

import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from torchtrack.core.threads import BACKGROUND_NICE, lower_priority


def _nice() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priorities are Linux's")
def test_a_background_thread_yields_and_its_caller_keeps_its_priority():
    """An executor's thread started with ``lower_priority`` runs BACKGROUND_NICE steps nicer than its caller
    (at most 19); the caller's own priority is unchanged; a second call in the same thread lowers it further."""
    own = _nice()
    with ThreadPoolExecutor(1, initializer=lower_priority) as pool:
        assert pool.submit(_nice).result() == min(19, own + BACKGROUND_NICE)
        assert pool.submit(lambda: (lower_priority(3), _nice())[1]).result() == min(19, own + BACKGROUND_NICE + 3)
    assert _nice() == own


def test_lower_priority_is_quiet_elsewhere(monkeypatch):
    """Where per-thread priorities do not exist, nothing happens (and nothing is raised)."""
    monkeypatch.setattr(sys, "platform", "darwin")
    calls = []
    monkeypatch.setattr(os, "setpriority", lambda *a: calls.append(a))
    with ThreadPoolExecutor(1, initializer=lower_priority) as pool:
        pool.submit(lambda: None).result()
    assert calls == []
