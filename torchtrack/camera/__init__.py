"""Calibrated pinhole cameras, projection, Plücker rays, calibration I/O."""
