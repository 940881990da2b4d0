"""Cameras: the pinhole model, lens distortion, calibration files."""
