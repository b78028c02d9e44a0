"""The document's IMU error model and its compensation (seed, "IMU pre-processing").

``a_IMU = a + beta(t) + eps(t)`` with ``beta(t) = beta_0 + lambda * (t - t_cal) + L(T)``. The compensation is
``a_preproc = LPF[a_IMU] - beta_0 - lambda * dt - L(T)`` and the same for the gyroscope, where ``dt`` is
the time since the calibration (the document's aging term) and ``L(T)`` a table of offsets against
temperature, interpolated linearly inside the table and held at the end values outside it (a table never
extrapolates a trend it did not measure).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fusion.errors import ConfigError
from fusion.fileio.yamlfile import read_mapping

Vec3 = tuple[float, float, float]


class TemperatureTable(BaseModel):
    """``L(T)``: offsets [unit of the sensor] at increasing temperatures [deg C]."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    temperature_c: list[float]
    offset: list[Vec3]

    @model_validator(mode="after")
    def _check(self):
        if len(self.temperature_c) != len(self.offset) or not self.temperature_c:
            raise ValueError("temperature_c and offset need the same, non-zero length")
        if np.any(np.diff(self.temperature_c) <= 0):
            raise ValueError("temperature_c must be strictly increasing")
        return self

    def __call__(self, temperature_c: np.ndarray) -> np.ndarray:
        """Offsets at ``temperature_c`` (N,) -> (N, 3); NaN temperatures give zero offset."""
        T = np.asarray(temperature_c, float)
        tt, off = np.asarray(self.temperature_c), np.asarray(self.offset)
        out = np.column_stack([np.interp(np.nan_to_num(T, nan=tt[0]), tt, off[:, k]) for k in range(3)])
        out[~np.isfinite(T)] = 0.0
        return out


class SensorErrorModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    static_bias: Vec3 = Field((0.0, 0.0, 0.0), description="beta_0 [m/s^2 or rad/s]")
    aging_rate: Vec3 = Field((0.0, 0.0, 0.0), description="lambda [m/s^2/s or rad/s/s]")
    temperature_table: TemperatureTable | None = None
    static_bias_sd: Vec3 | None = Field(None, description="1-sigma of beta_0 from the calibration data")
    aging_rate_sd: Vec3 | None = Field(None, description="1-sigma of lambda")

    def bias(self, stamp_s: np.ndarray, calibration_time_s: float, temperature_c: np.ndarray | None) -> np.ndarray:
        """``beta_0 + lambda * (t - t_cal) + L(T)`` at each sample, (N, 3)."""
        t = np.asarray(stamp_s, float)
        b = np.asarray(self.static_bias) + np.outer(t - calibration_time_s, self.aging_rate)
        if self.temperature_table is not None and temperature_c is not None:
            b = b + self.temperature_table(temperature_c)
        return b


class ImuCalibration(BaseModel):
    """What ``fusion calibrate imu-bias`` writes and pre-processing subtracts."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    calibration_time_s: float = Field(0.0, description="master-clock time of the calibration, origin of the aging term [s]")
    calibration_temperature_c: float | None = Field(None, description="temperature of the calibration logs; L(T) is 0 there")
    accelerometer: SensorErrorModel = SensorErrorModel()
    gyroscope: SensorErrorModel = SensorErrorModel()


def load_imu_calibration(path: str | Path) -> ImuCalibration:
    path = Path(path)
    raw = read_mapping(path, "IMU calibration file")
    try:
        return ImuCalibration.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: invalid IMU calibration: {exc}") from None
