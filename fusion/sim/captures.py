"""Simulated calibration captures with known truth (no IO): static IMU logs and chessboard views.

Static logs use the scenario's IMU error model (``imu``: white noise, bias random walk, static bias,
aging, temperature coefficients) on a vehicle at rest on a floor tilted by ``floor_tilt_deg``:

- ``heading_000`` .. ``heading_270``: the document's 4 headings, at the calibration temperature, for each
  calibration session (``session_days``; the aging term grows with the time since day 0);
- ``temp_<T>c``: one heading at each sweep temperature (day 0);
- ``gyro_static``: a longer stationary log (day 0).

The simulated Earth does not rotate (as in the driving scenarios), so the gyro truth at rest is its bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.core.frames import GRAVITY_MPS2, euler_zyx_to_rot
from fusion.sim.config import ImuSimConfig, ScenarioConfig
from fusion.sim.sensors import error_models

DAY_S = 86400.0


@dataclass(frozen=True)
class StaticLog:
    name: str
    t: np.ndarray  # seconds since the day-0 calibration
    accel: np.ndarray  # (N, 3) [m/s^2]
    gyro: np.ndarray  # (N, 3) [rad/s]
    temperature_c: np.ndarray
    heading_deg: float
    session_day: float
    accel_bias: np.ndarray  # (N, 3) true total bias (deterministic + random walk)
    gyro_bias: np.ndarray


def capture_imu(scen: ScenarioConfig) -> ImuSimConfig:
    """The scenario's IMU with the capture's aging rates and temperature coefficients."""
    cap = scen.static_imu
    tc = scen.imu.temperature_coefficients.model_copy(update={"accel_per_c": cap.accel_per_c,
                                                               "gyro_per_c": cap.gyro_per_c})
    return scen.imu.model_copy(update={"accel_aging_rate": cap.accel_aging_rate, "gyro_aging_rate": cap.gyro_aging_rate,
                                       "temperature_coefficients": tc})


def _static_log(scen: ScenarioConfig, rng: np.random.Generator, name: str, t0: float, duration: float,
                heading_deg: float, temperature_c: float, day: float) -> StaticLog:
    imu = capture_imu(scen)
    cap = scen.static_imu
    dt = 1.0 / imu.rate_hz
    t = t0 + np.arange(int(round(duration * imu.rate_hz))) * dt
    n = len(t)
    tilt_n, tilt_e = np.radians(cap.floor_tilt_deg)
    # the floor: roll about north, pitch about east; the vehicle yawed on it
    ned_R_body = euler_zyx_to_rot(0.0, tilt_e, tilt_n) @ euler_zyx_to_rot(np.radians(heading_deg), 0.0, 0.0)
    f_true = ned_R_body.T @ np.array([0.0, 0.0, -GRAVITY_MPS2])
    acc_model, gyr_model = error_models(imu)
    temp = np.full(n, temperature_c)
    noise = np.zeros((4, n, 3)) if scen.noiseless else rng.standard_normal((4, n, 3))
    ba = acc_model.bias(t, 0.0, temp) + np.cumsum(noise[0] * imu.accelerometer_random_walk * np.sqrt(dt), axis=0)
    bg = gyr_model.bias(t, 0.0, temp) + np.cumsum(noise[1] * imu.gyroscope_random_walk * np.sqrt(dt), axis=0)
    acc = f_true + ba + noise[2] * imu.accelerometer_noise_density / np.sqrt(dt)
    gyr = bg + noise[3] * imu.gyroscope_noise_density / np.sqrt(dt)
    return StaticLog(name, t, acc, gyr, temp, heading_deg, day, ba, bg)


def static_imu_logs(scen: ScenarioConfig, rng: np.random.Generator) -> list[StaticLog]:
    cap = scen.static_imu
    logs = []
    for day in cap.session_days:
        for k, hdg in enumerate((0.0, 90.0, 180.0, 270.0)):
            suffix = "" if day == cap.session_days[0] else f"_day{day:g}"
            logs.append(_static_log(scen, rng, f"heading_{int(hdg):03d}{suffix}", day * DAY_S + k * 2 * cap.log_s,
                                    cap.log_s, hdg, cap.calibration_temperature_c, day))
    day0 = cap.session_days[0] * DAY_S
    for k, T in enumerate(cap.temperatures_c):
        logs.append(_static_log(scen, rng, f"temp_{T:g}c", day0 + 3600.0 * (k + 1), cap.log_s, 0.0, T, 0.0))
    logs.append(_static_log(scen, rng, "gyro_static", day0 + 7200.0 * (len(cap.temperatures_c) + 1), cap.gyro_log_s,
                            0.0, cap.calibration_temperature_c, 0.0))
    return logs


def imu_truth(scen: ScenarioConfig) -> dict:
    """The true deterministic error model (what ``fusion calibrate imu-bias`` should recover), as YAML data."""
    acc, gyr = error_models(capture_imu(scen))
    return {"calibration_time_s": 0.0,
            "accelerometer": acc.model_dump(mode="json"), "gyroscope": gyr.model_dump(mode="json"),
            "noise": {"accelerometer_noise_density": scen.imu.accelerometer_noise_density,
                      "accelerometer_random_walk": scen.imu.accelerometer_random_walk,
                      "gyroscope_noise_density": scen.imu.gyroscope_noise_density,
                      "gyroscope_random_walk": scen.imu.gyroscope_random_walk},
            "floor_tilt_deg": list(scen.static_imu.floor_tilt_deg)}
