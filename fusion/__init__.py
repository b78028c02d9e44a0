"""IMU + GNSS + camera trajectory estimation. See the README and docs/ for the conventions."""

__version__ = "0.1.0"
