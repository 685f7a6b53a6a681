"""Region-based multi-view tracking: modalities, batched Levenberg-Marquardt solver, per-frame tracker."""

# region modality, colour models and the per-frame tracker (issue 3 items 2-3)
from torchtrack.tracking.colour import ColourConfig, ColourModel  # noqa: E402
from torchtrack.tracking.modalities.region import RegionConfig, RegionModality  # noqa: E402
from torchtrack.tracking.tracker import FrameInfo, Tracker, TrackerConfig, config_from_dict  # noqa: E402
