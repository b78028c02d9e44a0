"""Kalibr ``imu.yaml`` (the noise file of Kalibr and allan_variance_ros): read and format.

Keys: ``accelerometer_noise_density`` [m/s^2/sqrt(Hz)], ``accelerometer_random_walk`` [m/s^3/sqrt(Hz)],
``gyroscope_noise_density`` [rad/s/sqrt(Hz)], ``gyroscope_random_walk`` [rad/s^2/sqrt(Hz)], ``update_rate``
[Hz], ``rostopic``. Continuous-time densities, SI units.
"""

from __future__ import annotations

import math
from pathlib import Path

from fusion.errors import ConfigError
from fusion.fileio.yamlfile import read_mapping

KEYS = ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
        "gyroscope_random_walk")


def read_kalibr_imu(path: str | Path) -> dict[str, float]:
    path = Path(path)
    raw = read_mapping(path, "IMU noise file", " (Kalibr imu.yaml)")
    out = {}
    for k in KEYS:
        v = raw.get(k)
        if v is None:
            raise ConfigError(f"{path}: key '{k}': missing (Kalibr imu.yaml needs {', '.join(KEYS)})")
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: key '{k}': not a number ({v!r})") from None
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{path}: key '{k}': must be positive and finite, is {v}")
        out[k] = v
    return out


def format_kalibr_imu(noise: dict[str, float], rate_hz: float, topic: str = "/imu0", comment: str = "") -> str:
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines += [f"{k}: {noise[k]:.6e}" for k in KEYS]
    lines += [f"update_rate: {rate_hz:.6g}", f"rostopic: {topic}"]
    return "\n".join(lines) + "\n"
