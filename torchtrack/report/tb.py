"""TensorBoard scalars of a tracking run (``RUN/tb``), through ``torch.utils.tensorboard``.

Tags: ``error/frame_mm`` (when ground truth is known), ``lm/cost``, ``lm/initial_cost``, ``lm/iterations``,
``region/lines``, ``region/abs_mu_px``, ``confidence/frame`` (``tracking/confidence.py``), ``time/frame_ms`` and
per-stage ``time/<stage>``; on leg-hypothesis frames ``hypotheses/gain`` (the best hypothesis's relative gain in
region energy) and ``hypotheses/kept`` (the index of the one kept in ``[tracker] leg_hypotheses``, −1 = none), with
``[loop] hypothesis_veto`` also ``hypotheses/vetoed`` (how many the priors refused).
The step is the frame.
Every ``image_every`` frames also the image ``overlay/views``: all views side by side with the tracked mesh
outline and skeleton drawn (``report.overlay``), so a long run can be watched while it runs.
"""

from __future__ import annotations

from pathlib import Path


class TrackingBoard:
    """Thin wrapper of ``SummaryWriter``; ``enabled=False`` makes every call a no-op."""

    def __init__(self, log_dir: str | Path, enabled: bool = True, image_every: int = 25):
        self.writer = None
        self.image_every = int(image_every) if enabled else 0
        if enabled:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(log_dir=str(log_dir))

    def frame(self, t: int, info, error_mm: float | None = None, problem: int = 0,
              confidence: float | None = None) -> None:
        """Log one tracked frame's ``FrameInfo`` (problem ``problem`` of the batch), its error and confidence."""
        if self.writer is None:
            return
        w = self.writer
        if error_mm is not None:
            w.add_scalar("error/frame_mm", float(error_mm), t)
        w.add_scalar("lm/cost", float(info.cost[problem]), t)
        w.add_scalar("lm/initial_cost", float(info.initial_cost[problem]), t)
        w.add_scalar("lm/iterations", float(info.lm_iterations[problem]), t)
        w.add_scalar("region/lines", float(info.lines[problem]), t)
        w.add_scalar("region/abs_mu_px", float(info.abs_mu_px[problem]), t)
        if confidence is not None:
            w.add_scalar("confidence/frame", float(confidence), t)
        w.add_scalar("time/frame_ms", float(info.ms), t)
        for k, v in info.timing.items():
            w.add_scalar(f"time/{k}", float(v), t)
        hyp = info.hypotheses
        if hyp is not None:
            w.add_scalar("hypotheses/gain", float(hyp.gain[problem]), t)
            w.add_scalar("hypotheses/kept", float(hyp.kept_kind[problem]), t)   # position in leg_hypotheses
            if hyp.vetoed is not None:                                          # [loop] hypothesis_veto
                w.add_scalar("hypotheses/vetoed", float(hyp.vetoed[:, problem].sum()), t)

    def wants_image(self, t: int) -> bool:
        """Whether frame ``t`` gets an overlay image."""
        return self.writer is not None and self.image_every > 0 and t % self.image_every == 0

    def overlay(self, t: int, views) -> None:
        """Log the drawn views (C images (H, W, 3) uint8) of frame ``t`` side by side as ``overlay/views``."""
        if self.writer is None:
            return
        import numpy as np

        self.writer.add_image("overlay/views", np.concatenate(list(views), axis=1), t, dataformats="HWC")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()
