"""TensorBoard scalars of a tracking run (``RUN/tb``), through ``torch.utils.tensorboard``.

Tags: ``error/frame_mm`` (when ground truth is known), ``lm/cost``, ``lm/initial_cost``, ``lm/iterations``,
``region/lines``, ``region/abs_mu_px``, ``time/frame_ms`` and per-stage ``time/<stage>``; the step is the frame.
"""

from __future__ import annotations

from pathlib import Path


class TrackingBoard:
    """Thin wrapper of ``SummaryWriter``; ``enabled=False`` makes every call a no-op."""

    def __init__(self, log_dir: str | Path, enabled: bool = True):
        self.writer = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(log_dir=str(log_dir))

    def frame(self, t: int, info, error_mm: float | None = None, problem: int = 0) -> None:
        """Log one tracked frame's ``FrameInfo`` (problem ``problem`` of the batch) and its error."""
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
        w.add_scalar("time/frame_ms", float(info.ms), t)
        for k, v in info.timing.items():
            w.add_scalar(f"time/{k}", float(v), t)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()
