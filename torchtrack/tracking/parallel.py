"""Leg hypotheses solved in a second Python process (``[tracker] parallel = "process"``).

Most of a hypothesis's solve is Python between small torch kernels, and threads share one interpreter, so
hypothesis threads (``tracker._HypothesisWorkers``) wait for each other much of the time; a process has an
interpreter of its own (docs/results.md, "Speed of the initial step"). ``HypothesisProcess`` starts a worker
process (``main``), which builds a shadow ``Tracker`` of the same rig, cameras and configs (with its own renderer)
and then, per job, takes the frame's state — the colour cells of the images (the images themselves only where
they are not quantised yet), the colour histograms, the frame's modalities and the solver settings — and start
poses (or poses and leg-hypothesis kinds, whose start poses it makes itself: ``Tracker.leg_hypothesis``, with the
pose model where a kind needs it), and answers each start's ``Tracker.solve_and_score``. It runs with the caller's
number of torch threads on the same inputs, so its results are the ones the calling process would get
(``tests/test_tracker.py``).

The frame's modalities (priors, the temporal term, the pose model) travel as copies, pickled with the tracker's
region modality and rig as references (``dump_modalities``): the receiver puts its own in. The tracker solves
hypotheses it keeps in this process on such copies too (``copy_modalities``), so that a hypothesis never
changes the state (the correspondences) the frame's own solve left in its modalities.

The two talk over a socket pair (``multiprocessing.connection.Connection``, pickled messages); the worker stops
at a "close" message or when the caller's end closes (also when the caller exits).
"""

from __future__ import annotations

import io
import os
import pickle
import socket
import subprocess
import sys
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Optional

import torch

REGION, RIG = "region", "rig"      # the persistent ids of the tracker's region modality and rig in a modality list
_WORKER = "import sys; from torchtrack.tracking.parallel import main; sys.exit(main(sys.argv[1:]))"


def _send(conn: Connection, msg) -> None:
    """Send ``msg`` pickled whole (tensors by value: ``Connection.send``'s pickler would pass torch's storages
    through shared memory, which needs a multiprocessing authkey this worker does not have)."""
    conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))


def _recv(conn: Connection):
    return pickle.loads(conn.recv_bytes())


class _ModalityPickler(pickle.Pickler):
    """Pickles a modality list with the objects of ``shared`` (id -> persistent id) as references."""

    def __init__(self, file, shared: dict):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.shared = shared

    def persistent_id(self, obj):
        return self.shared.get(id(obj))


class _ModalityUnpickler(pickle.Unpickler):
    def __init__(self, file, shared: dict):
        super().__init__(file)
        self.shared = shared

    def persistent_load(self, pid):
        return self.shared[pid]


def dump_modalities(tracker) -> bytes:
    """``tracker.modalities`` pickled, with its region modality and rig (wherever a modality refers to them, e.g. a
    prior that defers to the images, or a nested prior) left as references for ``load_modalities``."""
    buf = io.BytesIO()
    _ModalityPickler(buf, {id(tracker.region): REGION, id(tracker.rig): RIG}).dump(list(tracker.modalities))
    return buf.getvalue()


def load_modalities(tracker, data: bytes) -> list:
    """``dump_modalities``' list, with ``tracker``'s own region modality and rig put in for the references."""
    return _ModalityUnpickler(io.BytesIO(data), {REGION: tracker.region, RIG: tracker.rig}).load()


def copy_modalities(tracker) -> list:
    """Copies of ``tracker.modalities`` that share its region modality and rig: what a hypothesis process gets of
    them, for solving hypotheses in this process without changing the frame's own."""
    return load_modalities(tracker, dump_modalities(tracker))


def frame_state(tracker) -> dict:
    """What a shadow tracker needs of ``tracker`` (a ``Tracker``) to solve hypotheses on its current frame, as
    picklable values: the modalities as ``dump_modalities`` bytes (the shadow puts its own region modality and
    rig in, ``load_state``). The images are left out where their colour cells are made (the solves read the
    cells; a third of the bytes)."""
    src = tracker.region
    return {"images": src.images if src.cells is None else None, "cells": src.cells, "hist": src.colour.hist,
            "modalities": dump_modalities(tracker), "cfg": tracker.cfg,
            "tikhonov": tracker.tikhonov, "free_mask": tracker.free_mask, "lower": tracker.lower,
            "upper": tracker.upper}


def load_state(shadow, state: dict):
    """Put ``frame_state``'s ``state`` into the shadow ``Tracker``; returns it."""
    dst = shadow.region
    dst.images, dst.cells, dst._renders, dst._contour = state["images"], state["cells"], [], None
    dst.colour.hist = state["hist"]
    shadow.modalities = load_modalities(shadow, state["modalities"])
    shadow.cfg, shadow.tikhonov, shadow.free_mask = state["cfg"], state["tikhonov"], state["free_mask"]
    shadow.lower, shadow.upper = state["lower"], state["upper"]
    return shadow


class HypothesisProcess:
    """A worker process that solves some of a frame's leg hypotheses while the calling process solves the rest.

    Args:
        tracker: the calling ``Tracker``; the worker builds a shadow of its rig, cameras and configs.

    ``submit(tracker, starts)`` sends the frame's state and the start poses (each (B, P)) and returns at once;
    ``results()`` waits for their (pose (B, P), score (B,)) in order. One job at a time. ``submit(tracker, poses,
    kinds)``: the worker makes each start itself, leg hypothesis ``kinds[i]`` from ``poses[i]``
    (``Tracker.leg_hypothesis``, the same start poses), so that the caller does not wait for them (the
    "uncrossed" start is an LM fit of its own).
    """

    def __init__(self, tracker):
        ours, theirs = socket.socketpair()
        root = str(Path(__file__).resolve().parents[2])          # the folder that holds the torchtrack package
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        # Mesa's CPU rasteriser draws in the worker's own thread: with this process busy too, its helper threads
        # only compete for the cores (docs/results.md, "Leg hypotheses from the prediction"; a user's value stays)
        env.setdefault("LP_NUM_THREADS", "0")
        try:
            self.proc = subprocess.Popen([sys.executable, "-c", _WORKER, str(theirs.fileno())],
                                         pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL)
        finally:
            theirs.close()
        self.conn = Connection(ours.detach())
        r = tracker.region
        _send(self.conn, ("init", (tracker.rig, r.cams, tracker.cfg, r.cfg, r.colour.cfg), torch.get_num_threads()))
        self.pending = False

    def submit(self, tracker, starts: list, kinds: Optional[list] = None) -> None:
        if self.pending:
            raise RuntimeError("HypothesisProcess.submit: the last job's results were not collected")
        if kinds is not None and len(kinds) != len(starts):
            raise ValueError(f"HypothesisProcess.submit: {len(kinds)} kinds for {len(starts)} poses")
        # the pose model (~80 kB pickled) travels with the jobs that start from it only
        model = tracker.pose_model if kinds and any(k.startswith("model_") for k in kinds) else None
        try:
            _send(self.conn, ("solve", frame_state(tracker), list(starts), None if kinds is None else list(kinds),
                              model))
        except OSError:
            self._exited()
        self.pending = True

    def results(self) -> list:
        self.pending = False
        try:
            kind, value = _recv(self.conn)
        except (EOFError, OSError):
            self._exited()
        if kind == "error":
            raise RuntimeError(f"the hypothesis worker process failed:\n{value}")
        return value

    def _exited(self):
        code = self.proc.wait(timeout=10)
        raise RuntimeError(f"the hypothesis worker process exited (code {code}); its error is above") from None

    def close(self) -> None:
        """Stop the worker (it releases its renderer) and wait for it."""
        try:
            if self.pending:
                self.results()
            _send(self.conn, ("close",))
        except (OSError, EOFError, RuntimeError):
            pass
        self.conn.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def main(argv: list) -> int:
    """The worker process, ``python -c _WORKER FD`` with FD the inherited socket's descriptor."""
    conn = Connection(int(argv[0]))
    try:
        _, args, threads = _recv(conn)
    except EOFError:
        return 0
    torch.set_num_threads(int(threads))
    from torchtrack.tracking.tracker import Tracker

    shadow = Tracker(*args)
    try:
        while True:
            try:
                msg = _recv(conn)
            except EOFError:
                break
            if msg[0] == "close":
                break
            _, state, starts, kinds, model = msg
            try:
                load_state(shadow, state)
                if kinds is not None:
                    shadow.pose_model = model
                    starts = [shadow.leg_hypothesis(k, p) for k, p in zip(kinds, starts)]
                out = [shadow.solve_and_score(p) for p in starts]
            except Exception:  # the caller raises it with this traceback
                _send(conn, ("error", traceback.format_exc()))
            else:
                _send(conn, ("ok", out))
    finally:
        shadow.region.renderer.release()
        conn.close()
    return 0


