"""Calibrated pinhole cameras (OpenCV convention), projection, Plücker rays, calibration I/O, lens distortion."""

from torchtrack.camera.camera import Camera, CameraSet, check_calibration, look_at
from torchtrack.camera.io import load_cameras, save_cameras
from torchtrack.camera.lines import incidence_residual, plucker_lines
from torchtrack.camera.distortion import (distort_normalized, project_distorted, remap_bilinear,
                                          undistort_map, undistort_normalized, undistort_pixels)
from torchtrack.camera.calibration import (CalibratedCamera, load_calibration, match_cameras,
                                           read_easymocap_calibration, read_toml_calibration)

__all__ = ["Camera", "CameraSet", "check_calibration", "look_at", "load_cameras", "save_cameras",
           "plucker_lines", "incidence_residual",
           "distort_normalized", "undistort_normalized", "project_distorted", "undistort_pixels", "undistort_map",
           "remap_bilinear",
           "CalibratedCamera", "load_calibration", "read_toml_calibration", "read_easymocap_calibration",
           "match_cameras"]
