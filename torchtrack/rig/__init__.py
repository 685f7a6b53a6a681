"""Humanoid rig: URDF -> pytorch-kinematics chain, pose vector, named points, tree Jacobians, surface mesh."""

from torchtrack.rig.rig import (BODY_LINKS, DEFAULT_URDF, FEATURE_POINT_NAMES, MARKER_NAMES, PARAM_NAMES, SPHERICAL,
                                Rig, table_path_for)
from torchtrack.rig.mesh import RigMesh

__all__ = ["Rig", "RigMesh", "PARAM_NAMES", "FEATURE_POINT_NAMES", "MARKER_NAMES", "BODY_LINKS", "SPHERICAL",
           "DEFAULT_URDF", "table_path_for"]
