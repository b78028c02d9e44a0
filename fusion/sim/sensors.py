"""Sensor error models of the simulator (no IO). Each takes the true motion and a numpy ``Generator``.

IMU (seed model ``a_IMU = a + beta(t) + eps(t)``): ``beta(t) = beta_0 + lambda t + L(T(t)) + b_rw(t)``, with
``b_rw`` a random walk of density ``*_random_walk`` and ``eps`` white noise of density ``*_noise_density``
(discrete std ``density * sqrt(rate)``, the Kalibr convention).
GNSS: the antenna ``p + R l`` converted to geodetic, noise by fix quality, multipath bias (first-order
Gauss-Markov) and outliers, outages, random dropouts, uncompensated latency, Doppler speed and course.
Wheel speed: forward body speed times ``1 + scale_error``, noise, CAN quantisation; per-wheel speeds from
the yaw rate and the track width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.imu_model import SensorErrorModel, TemperatureTable
from fusion.core.geodesy import Datum, ned_to_geodetic
from fusion.sim.config import FaultKind, GnssSimConfig, ImuSimConfig, ScenarioConfig, WheelSimConfig
from fusion.sim.motion import Motion


@dataclass(frozen=True)
class ImuOutput:
    t: np.ndarray
    accel: np.ndarray  # measured specific force [m/s^2]
    gyro: np.ndarray  # measured rate [rad/s]
    temperature_c: np.ndarray
    accel_bias: np.ndarray  # true total bias [m/s^2]
    gyro_bias: np.ndarray  # [rad/s]


def temperature_table(coeff_per_c, reference_c: float) -> TemperatureTable:
    """The document's ``L(T)`` table for a linear coefficient, sampled every 5 deg C over -40..85 deg C."""
    T = np.arange(-40.0, 86.0, 5.0)
    off = np.outer(T - reference_c, coeff_per_c)
    return TemperatureTable(temperature_c=T.tolist(), offset=[tuple(map(float, o)) for o in off])


def error_models(cfg: ImuSimConfig, scale: float = 1.0) -> tuple[SensorErrorModel, SensorErrorModel]:
    """The deterministic part of the bias (static, aging, temperature) as the calibration model."""
    tc = cfg.temperature_coefficients
    acc = SensorErrorModel(static_bias=tuple(scale * np.asarray(cfg.accel_static_bias)),
                           aging_rate=cfg.accel_aging_rate,
                           temperature_table=temperature_table(scale * np.asarray(tc.accel_per_c), tc.reference_c))
    gyr = SensorErrorModel(static_bias=tuple(scale * np.asarray(cfg.gyro_static_bias)),
                           aging_rate=cfg.gyro_aging_rate,
                           temperature_table=temperature_table(scale * np.asarray(tc.gyro_per_c), tc.reference_c))
    return acc, gyr


def specific_force_at(motion: Motion, r_m) -> np.ndarray:
    """The specific force (body frame) at the body-frame point ``r``: the rigid-body relation
    ``f_r = f_0 + dw/dt x r + w x (w x r)`` (``w`` the body rate)."""
    r = np.asarray(r_m, float)
    w = motion.gyro
    dw = np.gradient(w, motion.t, axis=0)
    return motion.specific_force + np.cross(dw, r) + np.cross(w, np.cross(w, r))


def simulate_imu(motion: Motion, cfg: ImuSimConfig, rng: np.random.Generator, *, noiseless: bool,
                 bias_scale: float = 1.0, position_m=(0.0, 0.0, 0.0)) -> ImuOutput:
    """One IMU at ``position_m`` in the body frame (axes aligned with the body)."""
    t = motion.t
    n = len(t)
    dt = 1.0 / cfg.rate_hz
    tp = cfg.temperature
    temp = tp.start_c + (tp.end_c - tp.start_c) * (1.0 - np.exp(-t / tp.tau_s))
    acc_model, gyr_model = error_models(cfg, bias_scale)
    ba = acc_model.bias(t, 0.0, temp)
    bg = gyr_model.bias(t, 0.0, temp)
    noise = np.zeros((4, n, 3)) if noiseless else rng.standard_normal((4, n, 3))
    # random walks: b_k+1 = b_k + sigma_rw sqrt(dt) w_k, starting at 0
    ba = ba + np.cumsum(noise[0] * cfg.accelerometer_random_walk * np.sqrt(dt), axis=0)
    bg = bg + np.cumsum(noise[1] * cfg.gyroscope_random_walk * np.sqrt(dt), axis=0)
    f = motion.specific_force if not np.any(position_m) else specific_force_at(motion, position_m)
    acc = f + ba + noise[2] * cfg.accelerometer_noise_density / np.sqrt(dt)
    gyr = motion.gyro + bg + noise[3] * cfg.gyroscope_noise_density / np.sqrt(dt)
    if cfg.accel_saturation_mps2:
        acc = np.clip(acc, -cfg.accel_saturation_mps2, cfg.accel_saturation_mps2)
    if cfg.gyro_saturation_radps:
        gyr = np.clip(gyr, -cfg.gyro_saturation_radps, cfg.gyro_saturation_radps)
    return ImuOutput(t, acc, gyr, temp, ba, bg)


def apply_imu_faults(out: ImuOutput, faults, sensor_id: str) -> ImuOutput:
    """The IMU faults of ``sensor_id`` over [t0, t1) (times from the start): ``imu_stuck`` repeats the last
    sample before t0, ``imu_dropout`` removes the samples, ``imu_bias_step`` adds ``magnitude`` to the
    accelerometer x axis."""
    t, acc, gyr = out.t, out.accel.copy(), out.gyro.copy()
    keep = np.ones(len(t), bool)
    for f in faults:
        if f.sensor != sensor_id:
            continue
        m = (t >= f.t0_s) & (t < f.t1_s)
        if f.kind == FaultKind.IMU_STUCK and m.any():
            k = max(int(np.flatnonzero(m)[0]) - 1, 0)
            acc[m], gyr[m] = acc[k], gyr[k]
        elif f.kind == FaultKind.IMU_DROPOUT:
            keep &= ~m
        elif f.kind == FaultKind.IMU_BIAS_STEP:
            acc[m, 0] += f.magnitude
    return ImuOutput(t[keep], acc[keep], gyr[keep], out.temperature_c[keep], out.accel_bias[keep], out.gyro_bias[keep])


@dataclass(frozen=True)
class GnssOutput:
    t: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    fix_quality: np.ndarray
    num_sats: np.ndarray
    hdop: np.ndarray
    sigma_ned_m: np.ndarray
    speed_mps: np.ndarray
    course_rad: np.ndarray
    antenna_ned: np.ndarray  # true antenna position at the validity time [m]
    error_ned: np.ndarray  # injected error (noise + bias + outliers + faults) [m]


def _grid(t_end: float, rate_hz: float) -> np.ndarray:
    """``k / rate`` (division, not accumulation: 3/10 == 30/100 exactly, so grids of different rates meet)."""
    return np.arange(int(np.floor(t_end * rate_hz + 1e-9)) + 1) / rate_hz


def _sample_motion(motion: Motion, t: np.ndarray):
    """Position and velocity at times ``t`` (linear interpolation), rotation at the nearest output sample."""
    p = np.column_stack([np.interp(t, motion.t, motion.position[:, k]) for k in range(3)])
    v = np.column_stack([np.interp(t, motion.t, motion.velocity[:, k]) for k in range(3)])
    i = np.clip(np.round(np.interp(t, motion.t, np.arange(len(motion.t)))).astype(int), 0, len(motion.t) - 1)
    return p, v, motion.ned_R_body[i]


def simulate_gnss(motion: Motion, scen: ScenarioConfig, datum: Datum, rng: np.random.Generator) -> GnssOutput:
    cfg: GnssSimConfig = scen.gnss
    noiseless = scen.noiseless
    step = 1.0 / cfg.rate_hz
    t = _grid(motion.t[-1], cfg.rate_hz)
    t_valid = np.maximum(t - cfg.latency_s, 0.0)
    p, v, R = _sample_motion(motion, t_valid)
    antenna = p + np.einsum("nij,j->ni", R, np.asarray(cfg.lever_arm_m))
    n = len(t)
    q = np.full(n, cfg.fix_quality, dtype=np.int64)
    nominal = cfg.quality_noise.get(cfg.fix_quality)
    if nominal is None:
        raise ValueError(f"gnss.quality_noise has no entry for fix_quality {cfg.fix_quality}")
    sh = np.full(n, nominal.sigma_horizontal_m)
    sv = np.full(n, nominal.sigma_vertical_m)
    hdop = np.full(n, nominal.hdop)
    sats = np.full(n, float(nominal.num_sats))
    z = np.zeros((n, 3)) if noiseless else rng.standard_normal((n, 3))
    err = np.column_stack([z[:, 0] * sh, z[:, 1] * sh, z[:, 2] * sv])
    for mp in cfg.multipath:
        m = (t >= mp.t0_s) & (t < mp.t1_s)
        if not m.any():
            continue
        q[m], hdop[m], sats[m] = mp.fix_quality, mp.hdop, mp.num_sats
        qn = cfg.quality_noise.get(mp.fix_quality, nominal)
        sh[m], sv[m] = qn.sigma_horizontal_m * mp.hdop / qn.hdop, qn.sigma_vertical_m * mp.hdop / qn.hdop
        if not noiseless:
            idx = np.flatnonzero(m)
            a = np.exp(-step / mp.bias_tau_s)
            w = rng.standard_normal((len(idx), 2)) * mp.bias_sigma_m * np.sqrt(1 - a * a)
            b = np.zeros((len(idx), 2))
            b[0] = rng.standard_normal(2) * mp.bias_sigma_m
            for k in range(1, len(idx)):
                b[k] = a * b[k - 1] + w[k]
            err[idx, :2] = z[idx, :2] * sh[idx, None] + b
            out = rng.random(len(idx)) < mp.outlier_probability
            mag = rng.uniform(mp.outlier_min_m, mp.outlier_max_m, len(idx))
            ang = rng.uniform(0, 2 * np.pi, len(idx))
            err[idx[out], 0] += mag[out] * np.cos(ang[out])
            err[idx[out], 1] += mag[out] * np.sin(ang[out])
    for f in scen.faults:
        m = (t >= f.t0_s) & (t < f.t1_s)
        if f.kind == FaultKind.GNSS_JUMP:
            err[m] += np.asarray(f.offset_ned_m)
        elif f.kind == FaultKind.GNSS_FREEZE and m.any():
            first = np.flatnonzero(m)[0]
            err[m] = antenna[first] + err[first] - antenna[m]
    measured = antenna + err
    lat, lon, alt = ned_to_geodetic(measured, datum)
    speed = np.hypot(v[:, 0], v[:, 1])
    zv = np.zeros((n, 2)) if noiseless else rng.standard_normal((n, 2))
    speed_meas = np.abs(speed + zv[:, 0] * cfg.velocity_sigma_mps)
    course = np.arctan2(v[:, 1], v[:, 0]) + zv[:, 1] * cfg.velocity_sigma_mps / np.maximum(speed, 0.1)
    course = np.where(speed > 0.5, np.mod(course, 2 * np.pi), np.nan)
    keep = np.ones(n, bool)
    for o in cfg.outages:
        keep &= ~((t >= o.t0_s) & (t < o.t1_s))
    if cfg.dropout_probability > 0 and not noiseless:
        keep &= rng.random(n) >= cfg.dropout_probability
    sigma = np.column_stack([sh, sh, sv]) if cfg.report_sigma else np.full((n, 3), np.nan)
    k = keep
    return GnssOutput(t[k], lat[k], lon[k], alt[k], q[k], sats[k], hdop[k], sigma[k], speed_meas[k], course[k],
                      antenna[k], err[k])


@dataclass(frozen=True)
class WheelOutput:
    t: np.ndarray
    speed_mps: np.ndarray
    wheels_mps: np.ndarray


def simulate_wheel(motion: Motion, cfg: WheelSimConfig, rng: np.random.Generator, *, noiseless: bool) -> WheelOutput:
    t = _grid(motion.t[-1], cfg.rate_hz)
    p, v, R = _sample_motion(motion, t)
    fwd = np.einsum("ni,ni->n", R[:, :, 0], v)  # body-x component of the velocity
    r = np.interp(t, motion.t, motion.gyro[:, 2])
    half = 0.5 * cfg.track_width_m
    wheels = np.column_stack([fwd - r * half, fwd + r * half, fwd - r * half, fwd + r * half])
    z = np.zeros((len(t), 5)) if noiseless else rng.standard_normal((len(t), 5))
    scale = 1.0 + cfg.scale_error
    speed = fwd * scale + z[:, 0] * cfg.sigma_mps
    wheels = wheels * scale + z[:, 1:] * cfg.sigma_mps
    if cfg.resolution_mps > 0:
        speed = np.round(speed / cfg.resolution_mps) * cfg.resolution_mps
        wheels = np.round(wheels / cfg.resolution_mps) * cfg.resolution_mps
    return WheelOutput(t, speed, wheels)


def simulate_ahrs(motion: Motion, cfg, rng: np.random.Generator, *, noiseless: bool):
    """(t, ned_q_body with a magnetic heading, sigma roll/pitch/yaw [rad]) at ``cfg.rate_hz``."""
    from fusion.core.frames import euler_zyx_to_rot, rot_to_euler_zyx, rot_to_quat_wxyz

    t = _grid(motion.t[-1], cfg.rate_hz)
    _, _, R = _sample_motion(motion, t)
    e = rot_to_euler_zyx(R)
    z = np.zeros((len(t), 3)) if noiseless else rng.standard_normal((len(t), 3))
    yaw = e[:, 0] - np.radians(cfg.declination_deg) + np.radians(cfg.heading_bias_deg) \
        + np.radians(cfg.sigma_heading_deg) * z[:, 0]
    pitch = e[:, 1] + np.radians(cfg.sigma_tilt_deg) * z[:, 1]
    roll = e[:, 2] + np.radians(cfg.sigma_tilt_deg) * z[:, 2]
    q = np.stack([rot_to_quat_wxyz(euler_zyx_to_rot(a, b, c)) for a, b, c in zip(yaw, pitch, roll)])
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    sig = np.tile(np.radians([cfg.sigma_tilt_deg, cfg.sigma_tilt_deg, cfg.sigma_heading_deg]), (len(t), 1))
    return t, q, np.maximum(sig, 1e-6)


def simulate_odometry(motion: Motion, cfg, rng: np.random.Generator, *, noiseless: bool):
    """(t, body velocity FRD, sigma) at ``cfg.rate_hz``: ``v = (1 + scale_error + scale_noise n) R^T v_true
    + sigma n'``; the reported sigma is the white noise and the scale noise at the true speed."""
    t = _grid(motion.t[-1], cfg.rate_hz)
    _, v, R = _sample_motion(motion, t)
    vb = np.einsum("nji,nj->ni", R, v)
    z = np.zeros((len(t), 4)) if noiseless else rng.standard_normal((len(t), 4))
    scale = 1.0 + cfg.scale_error + cfg.scale_noise * z[:, :1]
    meas = vb * scale + cfg.sigma_mps * z[:, 1:]
    sig = np.sqrt(cfg.sigma_mps**2 + (cfg.scale_noise * vb) ** 2)
    return t, meas, np.maximum(sig, 1e-3)
