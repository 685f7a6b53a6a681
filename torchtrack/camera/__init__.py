"""Calibrated pinhole cameras (OpenCV convention), projection, Plücker rays, calibration I/O."""

from torchtrack.camera.camera import Camera, CameraSet, check_calibration, look_at
from torchtrack.camera.io import load_cameras, save_cameras
from torchtrack.camera.lines import incidence_residual, plucker_lines

__all__ = ["Camera", "CameraSet", "check_calibration", "look_at", "load_cameras", "save_cameras",
           "plucker_lines", "incidence_residual"]
