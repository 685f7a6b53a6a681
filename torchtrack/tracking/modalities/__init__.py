"""Residual sources for the solver: point-to-line incidence (here), region contours and priors (later).

Every modality follows the ``torchtrack.tracking.modality.Modality`` protocol.
"""

from torchtrack.tracking.modalities.points import (
    PointToLineModality,
    cross_columns,
    incidence_residual,
    pixel_scale_from_depth,
    plucker_through,
)

__all__ = ["PointToLineModality", "cross_columns", "incidence_residual", "pixel_scale_from_depth", "plucker_through"]
