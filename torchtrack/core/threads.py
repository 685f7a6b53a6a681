"""Background threads that yield: the frame's tail thread and the frame reader run at a lower priority than the
frame's own thread and the hypothesis process, on whatever CPU those leave free."""

from __future__ import annotations

import os
import sys
import threading

BACKGROUND_NICE = 10   # nice increment of the background threads (Linux; 19 at most)


def lower_priority(increment: int = BACKGROUND_NICE) -> None:
    """Raise the calling thread's nice value by ``increment`` (on Linux a thread has its own); a
    ``ThreadPoolExecutor`` initializer. Elsewhere (where ``setpriority`` takes process ids only) nothing."""
    if not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(increment)))
    except OSError:
        pass
