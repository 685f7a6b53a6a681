"""Humanoid rig: URDF -> pytorch-kinematics chain, pose vector, named points, tree Jacobians, surface mesh."""
