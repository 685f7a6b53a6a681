"""Motion clips (T, P) in the rig's parameter order: DeepMimic loader, resampling, tiling, path bending."""

from torchtrack.motion.motion import (Motion, bend_onto_ellipse, ground_path, heading, interpolate_pose,
                                      load_deepmimic, lowest_sole_height, mean_speed, mirror, mirror_pose,
                                      tile_cycles, time_scale, with_speed)
from torchtrack.motion.deepmimic import list_clips

__all__ = ["Motion", "load_deepmimic", "list_clips", "tile_cycles", "bend_onto_ellipse", "mirror", "mirror_pose",
           "time_scale", "with_speed", "mean_speed", "heading", "ground_path", "interpolate_pose",
           "lowest_sole_height"]
