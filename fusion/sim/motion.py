"""Smooth car motion with closed-form derivatives (no IO).

Speed changes and turns are quintic S-curves ``s(x) = 10x^3 - 15x^4 + 6x^5``, whose first two derivatives
vanish at both ends, so acceleration and jerk are continuous and bounded:
``max s' = 1.875`` and ``max |s''| = 10/sqrt(3) = 5.7735``. A speed change of ``dv`` takes
``T = max(1.875 |dv| / a_max, sqrt(5.7735 |dv| / j_max))``; a turn of ``dpsi`` at speed ``v`` takes
``T = max(1.875 |dpsi| v / a_lat_max, min_turn_s)``.

Attitude: yaw from the integrated yaw rate; pitch = road grade + squat ``k_p * dv/dt``; roll = outward lean
``-k_r * v * r``. The velocity direction is the course ``yaw + slip`` along the grade. Speed, yaw rate and
their derivatives are closed-form; heading, distance and position are integrated on a grid ``oversample``
times finer than the output (trapezoid), then sampled. Angular rates in the body frame come from the
closed-form Euler-angle rates through the ZYX kinematics; specific force is ``R^T (a - g)``. Earth is flat
and does not rotate (the document's model), gravity is ``GRAVITY_MPS2`` down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid

from fusion.core.frames import GRAVITY_MPS2, euler_zyx_to_rot
from fusion.sim.config import Accelerate, Cruise, MotionConfig, Stop, Turn

S1_MAX = 1.875
S2_MAX = 10.0 / np.sqrt(3.0)


def _s(x):
    return x**3 * (10 - 15 * x + 6 * x * x)


def _ds(x):
    return 30 * x**2 * (1 - x) ** 2


def _dds(x):
    return 60 * x * (1 - x) * (1 - 2 * x)


@dataclass(frozen=True)
class Segment:
    t0: float
    duration: float
    dv: float = 0.0  # speed change over the segment [m/s]
    dpsi: float = 0.0  # heading change [rad]


@dataclass(frozen=True)
class Motion:
    """True motion at the output times. Body = FRD, world = NED; ``accel`` is kinematic (no gravity)."""

    t: np.ndarray  # (N,)
    position: np.ndarray  # (N, 3) NED [m]
    velocity: np.ndarray  # (N, 3) NED [m/s]
    accel: np.ndarray  # (N, 3) NED [m/s^2]
    euler: np.ndarray  # (N, 3) yaw, pitch, roll [rad]
    ned_R_body: np.ndarray  # (N, 3, 3)
    gyro: np.ndarray  # (N, 3) body angular rate [rad/s]
    specific_force: np.ndarray  # (N, 3) body specific force [m/s^2]
    speed: np.ndarray  # (N,) along the path [m/s]
    yaw_rate: np.ndarray  # (N,) [rad/s]
    distance: np.ndarray  # (N,) [m]


def plan_segments(cfg: MotionConfig, duration_s: float) -> list[Segment]:
    """Lay the manoeuvres out in time until ``duration_s``; a turn at standstill is an error."""
    segs: list[Segment] = []
    t, v = 0.0, 0.0
    rounds = 0
    while t < duration_s:
        progressed = False
        for m in cfg.plan:
            if t >= duration_s:
                break
            if isinstance(m, (Accelerate, Stop)):
                dv = (m.to_mps if isinstance(m, Accelerate) else 0.0) - v
                if abs(dv) > 1e-9:
                    T = max(S1_MAX * abs(dv) / cfg.max_accel_mps2, np.sqrt(S2_MAX * abs(dv) / cfg.max_jerk_mps3))
                    segs.append(Segment(t, T, dv=dv))
                    t, v = t + T, v + dv
                    progressed = True
                if isinstance(m, Stop) and m.hold_s > 0:
                    segs.append(Segment(t, m.hold_s))
                    t += m.hold_s
                    progressed = True
            elif isinstance(m, Cruise):
                segs.append(Segment(t, m.duration_s))
                t += m.duration_s
                progressed = True
            elif isinstance(m, Turn):
                if v <= 0.5:
                    raise ValueError("a turn needs the vehicle moving (put an 'accelerate' before it)")
                dpsi = np.radians(m.angle_deg)
                T = max(S1_MAX * abs(dpsi) * v / cfg.max_lateral_accel_mps2, cfg.min_turn_s)
                segs.append(Segment(t, T, dpsi=dpsi))
                t += T
                progressed = True
        rounds += 1
        if not cfg.repeat or not progressed:
            break
    if t < duration_s:
        segs.append(Segment(t, duration_s - t + 1.0))
    return segs


def _controls(segs: list[Segment], t: np.ndarray):
    """Speed v, dv/dt, d2v/dt2, yaw rate r and dr/dt at times ``t`` (closed form)."""
    v = np.zeros_like(t)
    dv = np.zeros_like(t)
    ddv = np.zeros_like(t)
    r = np.zeros_like(t)
    dr = np.zeros_like(t)
    for s in segs:
        x = np.clip((t - s.t0) / s.duration, 0.0, 1.0)
        inside = (t > s.t0) & (t < s.t0 + s.duration)
        if s.dv:
            v += s.dv * _s(x)
            dv += np.where(inside, s.dv * _ds(x) / s.duration, 0.0)
            ddv += np.where(inside, s.dv * _dds(x) / s.duration**2, 0.0)
        if s.dpsi:
            r += np.where(inside, s.dpsi * _ds(x) / s.duration, 0.0)
            dr += np.where(inside, s.dpsi * _dds(x) / s.duration**2, 0.0)
    return np.maximum(v, 0.0), dv, ddv, r, dr


def _cumtrapz(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    return cumulative_trapezoid(y, t, axis=0, initial=0.0)


def simulate_motion(cfg: MotionConfig, duration_s: float, rate_hz: float, *, oversample: int = 20) -> Motion:
    """True motion sampled at ``rate_hz`` over ``[0, duration_s]`` (times from 0)."""
    segs = plan_segments(cfg, duration_s)
    n_out = int(round(duration_s * rate_hz)) + 1
    tf = np.arange((n_out - 1) * oversample + 1) / (rate_hz * oversample)
    v, dv, ddv, r, dr = _controls(segs, tf)
    d = _cumtrapz(v, tf)
    psi = np.radians(cfg.initial_heading_deg) + _cumtrapz(r, tf)

    k = 2 * np.pi / cfg.grade_wavelength_m
    A = np.radians(cfg.grade_amplitude_deg)
    grade = A * np.sin(k * d)  # road rises when grade > 0 (nose up = positive pitch)
    dgrade = A * k * np.cos(k * d) * v

    lat = v * r  # centripetal acceleration, positive towards the right
    dlat = dv * r + v * dr
    kp, kr = np.radians(cfg.pitch_per_accel_deg), np.radians(cfg.roll_per_lateral_accel_deg)
    theta, dtheta = grade + kp * dv, dgrade + kp * ddv
    phi, dphi = -kr * lat, -kr * dlat
    ks, smax = np.radians(cfg.slip_per_lateral_accel_deg), np.radians(cfg.max_slip_deg)
    if ks > 0 and smax > 0:  # smooth bound: slip = smax tanh(ks lat / smax)
        th = np.tanh(ks * lat / smax)
        slip, dslip = smax * th, ks * (1 - th * th) * dlat
    else:
        slip, dslip = np.zeros_like(v), np.zeros_like(v)

    chi, dchi = psi + slip, r + dslip
    cg, sg, cc, sc = np.cos(grade), np.sin(grade), np.cos(chi), np.sin(chi)
    u = np.column_stack([cc * cg, sc * cg, -sg])  # unit path direction
    du = np.column_stack([-sc * cg * dchi - cc * sg * dgrade, cc * cg * dchi - sc * sg * dgrade, -cg * dgrade])
    vel = v[:, None] * u
    acc = dv[:, None] * u + v[:, None] * du
    pos = _cumtrapz(vel, tf)

    sl = slice(None, None, oversample)
    t, psi, theta, phi, dtheta, dphi, r = tf[sl], psi[sl], theta[sl], phi[sl], dtheta[sl], dphi[sl], r[sl]
    R = euler_zyx_to_rot(psi, theta, phi)
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    gyro = np.column_stack([dphi - r * st, dtheta * cp + r * sp * ct, -dtheta * sp + r * cp * ct])
    a = acc[sl]
    f = np.einsum("nji,nj->ni", R, a - np.array([0.0, 0.0, GRAVITY_MPS2]))
    return Motion(t, pos[sl], vel[sl], a, np.column_stack([psi, theta, phi]), R, gyro, f, v[sl], r, d[sl])
