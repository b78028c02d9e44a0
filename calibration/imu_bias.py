"""Static IMU calibration (no IO): biases from standstill logs, the temperature table, the aging rate.

The document's procedure (seed, "IMU Calibration"): the vehicle stands on a flat surface in 4 directions
along 2 orthogonal axes; the mean of each log is taken and the means are averaged. The gravity handling
that makes this work, in the body frame FRD (at rest the accelerometer reads ``f = R^T (0, 0, -g)``):

- **x, y.** A floor tilt projects gravity onto x and y: ``f_x = g sin(pitch)``, ``f_y = -g cos(pitch)
  sin(roll)``. Turning the vehicle by 180 deg flips the sign of the floor's pitch and roll as seen by the
  body, so in the average of opposite headings the floor tilt cancels and the bias remains. With 4 headings
  90 deg apart both floor axes cancel. What does *not* cancel is a tilt that turns with the vehicle (the
  IMU's mounting misalignment): it is indistinguishable from a bias here, and is left in it.
- **z.** Gravity does not cancel: ``f_z = -g cos(tilt) + b_z``. The bias is ``mean(f_z) + g cos(tilt)``,
  with each log's tilt computed from its own x/y means once the x/y biases are known. ``g`` must be the
  local gravity: an error in ``g`` goes one to one into ``b_z``.
- **Gyroscope.** At rest the gyro reads its bias plus the Earth rate. Over the 4 headings the horizontal
  Earth rate (``Omega cos(lat)`` north) cancels like the floor tilt; the vertical part
  (``-Omega sin(lat)`` on z for a level FRD body) does not, and is removed when the latitude is given.

Uncertainty of a log's mean: the samples are not independent (bias drift), so it is the spread of 1-s
block means divided by the square root of the block count, not ``std / sqrt(N)``.
The temperature table ``L(T)`` is relative to the calibration temperature (``L(T_cal) = 0``), so the static
bias from the 4 headings and the table add up; it is held constant outside the measured range.
The aging rate is the weighted least-squares slope of the static biases of repeated calibrations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.imu_model import ImuCalibration, SensorErrorModel, TemperatureTable
from fusion.core.frames import GRAVITY_MPS2

EARTH_RATE_RADPS = 7.2921150e-5


@dataclass(frozen=True)
class LogStats:
    """Mean and its standard error of one static log."""

    name: str
    n: int
    t_mean_s: float
    duration_s: float
    accel_mean: np.ndarray  # (3,) [m/s^2]
    accel_se: np.ndarray
    gyro_mean: np.ndarray  # (3,) [rad/s]
    gyro_se: np.ndarray
    temperature_c: float  # NaN when the log has none
    accel_std: np.ndarray  # sample std (noise level, for the report)
    gyro_std: np.ndarray


def _mean_se(x: np.ndarray, t: np.ndarray, block_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    idx = np.floor((t - t[0]) / block_s).astype(np.int64)
    counts = np.bincount(idx)
    ok = counts > 0
    sums = np.stack([np.bincount(idx, weights=x[:, k]) for k in range(x.shape[1])], 1)[ok]
    means = sums / counts[ok, None]
    nb = len(means)
    if nb < 4:  # too short for blocks: fall back to the white-noise formula
        return x.mean(0), x.std(0, ddof=1) / np.sqrt(len(x))
    return x.mean(0), means.std(0, ddof=1) / np.sqrt(nb)


def log_stats(name: str, t: np.ndarray, accel: np.ndarray, gyro: np.ndarray,
              temperature_c: np.ndarray | None = None) -> LogStats:
    t = np.asarray(t, float)
    if len(t) < 10:
        raise ValueError(f"{name}: a static log needs at least 10 samples, has {len(t)}")
    am, ase = _mean_se(np.asarray(accel, float), t)
    gm, gse = _mean_se(np.asarray(gyro, float), t)
    temp = float(np.nanmean(temperature_c)) if temperature_c is not None and np.isfinite(temperature_c).any() \
        else float("nan")
    return LogStats(name, len(t), float(t.mean()), float(t[-1] - t[0]), am, ase, gm, gse, temp,
                    np.asarray(accel).std(0), np.asarray(gyro).std(0))


@dataclass(frozen=True)
class BiasEstimate:
    accel: np.ndarray  # (3,) [m/s^2]
    accel_se: np.ndarray
    gyro: np.ndarray  # (3,) [rad/s]
    gyro_se: np.ndarray
    tilt_deg: np.ndarray  # (n_logs,) floor tilt seen by each log, after removing the bias
    temperature_c: float
    t_mean_s: float
    warnings: tuple[str, ...]


def static_bias(logs: list[LogStats], gravity_mps2: float = GRAVITY_MPS2,
                latitude_deg: float | None = None) -> BiasEstimate:
    """The document's average over headings, with the gravity handling of the module docstring."""
    if not logs:
        raise ValueError("no static logs")
    warnings = []
    A = np.array([s.accel_mean for s in logs])
    Ase = np.array([s.accel_se for s in logs])
    G = np.array([s.gyro_mean for s in logs])
    Gse = np.array([s.gyro_se for s in logs])
    n = len(logs)
    if n % 2:
        warnings.append(f"{n} logs: the floor tilt cancels only between opposite headings (use 2 or 4)")
    bxy = A[:, :2].mean(0)
    # each log's tilt from what remains on x, y: sin^2(tilt) = (f_x^2 + f_y^2) / g^2
    h = np.linalg.norm(A[:, :2] - bxy, axis=1) / gravity_mps2
    tilt = np.arcsin(np.clip(h, 0.0, 1.0))
    bz = float(np.mean(A[:, 2] + gravity_mps2 * np.cos(tilt)))
    if np.any(np.degrees(tilt) > 5):
        warnings.append(f"floor tilt up to {np.degrees(tilt).max():.1f} deg: is the vehicle level and at rest?")
    gyro = G.mean(0)
    if latitude_deg is not None:
        gyro = gyro + np.array([0.0, 0.0, EARTH_RATE_RADPS * np.sin(np.radians(latitude_deg))])
    # standard error of an average of n independent means; the floor tilt's scatter between headings is not
    # noise (it cancels), so the x/y error is the propagated per-log error, not the scatter of the means
    accel_se = np.sqrt((Ase**2).sum(0)) / n
    gyro_se = np.sqrt((Gse**2).sum(0)) / n
    temps = np.array([s.temperature_c for s in logs])
    if np.isfinite(temps).sum() > 1 and np.nanmax(temps) - np.nanmin(temps) > 2.0:
        warnings.append(f"temperatures differ by {np.nanmax(temps) - np.nanmin(temps):.1f} deg C across the logs")
    return BiasEstimate(np.array([*bxy, bz]), accel_se, gyro, gyro_se, np.degrees(tilt),
                        float(np.nanmean(temps)) if np.isfinite(temps).any() else float("nan"),
                        float(np.mean([s.t_mean_s for s in logs])), tuple(warnings))


def temperature_tables(logs: list[LogStats], calibration_temperature_c: float
                       ) -> tuple[TemperatureTable, TemperatureTable]:
    """``L(T)`` for accel and gyro from static logs at different temperatures, all in one orientation:
    the log means at their temperatures, minus the mean interpolated at the calibration temperature."""
    pts = sorted((s for s in logs if np.isfinite(s.temperature_c)), key=lambda s: s.temperature_c)
    if len(pts) < 2:
        raise ValueError("a temperature table needs at least 2 logs with a temperature column")
    T = np.array([s.temperature_c for s in pts])
    if np.any(np.diff(T) < 0.5):
        raise ValueError(f"temperature logs must be at distinct temperatures (found {np.round(T, 1).tolist()})")
    tables = []
    for means in (np.array([s.accel_mean for s in pts]), np.array([s.gyro_mean for s in pts])):
        ref = np.array([np.interp(calibration_temperature_c, T, means[:, k]) for k in range(3)])
        off = means - ref
        tables.append(TemperatureTable(temperature_c=T.tolist(), offset=[tuple(map(float, o)) for o in off]))
    return tables[0], tables[1]


@dataclass(frozen=True)
class AgingFit:
    rate: np.ndarray  # (3,) [unit / s]
    rate_se: np.ndarray


def aging_rate(times_s: np.ndarray, biases: np.ndarray, ses: np.ndarray) -> AgingFit:
    """Weighted least-squares slope of ``biases`` (K, 3) against calibration times (K,), per axis."""
    t = np.asarray(times_s, float)
    B, S = np.asarray(biases, float), np.asarray(ses, float)
    if len(t) < 2 or np.ptp(t) <= 0:
        raise ValueError("the aging rate needs calibrations at 2 or more distinct times")
    rate, se = np.empty(3), np.empty(3)
    for k in range(3):
        w = 1.0 / np.maximum(S[:, k], 1e-12) ** 2
        X = np.column_stack([np.ones_like(t), t - t.mean()])
        cov = np.linalg.inv(X.T @ (X * w[:, None]))
        beta = cov @ (X.T @ (w * B[:, k]))
        res = B[:, k] - X @ beta
        dof = len(t) - 2
        # scale by the residual scatter when there are spare degrees of freedom (the SEs may be optimistic)
        scale = max(1.0, float(np.sum(w * res**2) / dof)) if dof > 0 else 1.0
        rate[k], se[k] = beta[1], np.sqrt(cov[1, 1] * scale)
    return AgingFit(rate, se)


def calibration_model(bias: BiasEstimate, accel_table: TemperatureTable | None = None,
                      gyro_table: TemperatureTable | None = None, aging: tuple[AgingFit, AgingFit] | None = None
                      ) -> ImuCalibration:
    """The ``ImuCalibration`` that pre-processing subtracts, with the calibration time as aging origin."""
    acc_rate = tuple(map(float, aging[0].rate)) if aging else (0.0, 0.0, 0.0)
    gyr_rate = tuple(map(float, aging[1].rate)) if aging else (0.0, 0.0, 0.0)
    return ImuCalibration(
        calibration_time_s=bias.t_mean_s,
        accelerometer=SensorErrorModel(static_bias=tuple(map(float, bias.accel)), aging_rate=acc_rate,
                                       temperature_table=accel_table),
        gyroscope=SensorErrorModel(static_bias=tuple(map(float, bias.gyro)), aging_rate=gyr_rate,
                                   temperature_table=gyro_table))
