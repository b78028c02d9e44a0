"""Calibration: IMU error model (static bias, aging, temperature table) and camera intrinsics files."""
