"""Initial state shared by every estimator (no IO): roll/pitch from gravity, yaw from the GNSS course.

Wait-for-motion (the single-antenna heading bootstrap): a single antenna gives no heading at standstill, so
unless ``sensors.init.heading_deg`` is set the estimators start at the first usable GNSS fix whose speed
exceeds ``sensors.init.min_speed_mps``. Before that there is no estimate.

- Tilt: the mean specific force over the first ``gravity_window_s`` gives roll and pitch
  (``f = -R^T g``, so ``roll = atan2(-f_y, -f_z)``, ``pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))``). The attitude is
  then propagated with the gyro to the start time, where the yaw is replaced by the GNSS course (the
  vehicle moves along its heading; side-slip is ignored).
- Position: the fix minus the rotated lever arm. Velocity: GNSS speed along the course, zero down.
- Gyro bias (:func:`standstill_gyro_bias`): when a speed sensor shows the vehicle standing still before the
  start, the mean gyro rate over that standstill is the bias (plus the earth rate, which the estimators do
  not model separately), known to ``noise density / sqrt(T)``. The graph takes it as its bias prior instead
  of the generic ``sensors.init.sigma_gyro_bias_radps``: without GNSS the heading drift is then the gyro's
  own, not a bias the smoother traded against the accelerometer's lateral bias.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fusion.core.frames import GRAVITY_MPS2, euler_zyx_to_rot, rot_to_euler_zyx
from fusion.errors import EstimatorError
from fusion.estimation.inputs import Inputs


@dataclass(frozen=True)
class InitialState:
    t: float
    p_ned: np.ndarray
    v_ned: np.ndarray
    ned_R_body: np.ndarray
    sigma_p: np.ndarray  # (3,) [m]
    sigma_v: np.ndarray  # (3,) [m/s]
    sigma_att: np.ndarray  # (3,) roll, pitch, yaw [rad]
    how: str
    gyro_bias: np.ndarray | None = None  # (3,) [rad/s] from a standstill before the start, else None
    sigma_gyro_bias: np.ndarray | None = None  # (3,) its 1-sigma [rad/s]
    gyro_bias_t1: float = -math.inf  # the end of that standstill [s] (the later ones are the graph's, in the run)

    @property
    def euler(self) -> np.ndarray:
        return rot_to_euler_zyx(self.ned_R_body)


def tilt_from_accel(f_mean: np.ndarray) -> tuple[float, float]:
    """Roll, pitch [rad] of a body at rest measuring specific force ``f_mean`` (FRD)."""
    fx, fy, fz = f_mean
    return float(np.arctan2(-fy, -fz)), float(np.arctan2(fx, np.hypot(fy, fz)))


CHORD_TURN_SIGMA_SHARE = 0.1  # yaw 1-sigma added per radian of turn a chord course was corrected for [-]


def chord_heading(imu, t_a: float, t_b: float, chord_course: float, chord_speed: float
                  ) -> tuple[float, float, float] | None:
    """Heading and speed at ``t_b`` from the chord between two fixes (``t_a``, ``t_b``) and the IMU between them.

    The vehicle moves along its heading (no side-slip); the gyro gives the heading relative to the one at
    ``t_b``, ``dpsi(t)``, and the forward specific force the speed relative to the one at ``t_b``,
    ``ds(t) = -int_t^t_b f_x`` (the road's pitch neglected: 1 deg is 0.17 m/s^2). The chord is then
    ``d = exp(i psi_b) int (s_b + ds(t)) exp(i dpsi(t)) dt = exp(i psi_b) (s_b A + B)``, so ``s_b`` solves
    ``|s_b A + B| = |d|`` and ``psi_b = arg d - arg(s_b A + B)``. Exact on a circular arc whatever the speed
    profile; with ``B = 0`` (no accelerometer, or a profile that would reverse) the speed is taken as constant,
    ``s = |d| / |A|``: the mean speed over the interval, not the speed at ``t_b`` (on KITTI 00 the start's
    chord said 7.6 m/s where the car, braking into a turn, drove 3.8). Returns (heading [rad], speed at
    ``t_b`` [m/s], turn over the interval [rad]), or None without the course or the IMU samples to do it.
    """
    if not (math.isfinite(chord_course) and math.isfinite(chord_speed)) or t_b <= t_a:
        return None
    w = np.flatnonzero((imu.stamp_s >= t_a) & (imu.stamp_s <= t_b))
    if len(w) < 3:
        return None
    ts, gz = imu.stamp_s[w], imu.gyro_radps[w, 2]
    dpsi = np.concatenate([[0.0], np.cumsum(0.5 * (gz[1:] + gz[:-1]) * np.diff(ts))])
    dpsi -= dpsi[-1]  # relative to the heading at t_b (the last sample; the rest of the window is < 1 IMU step)
    e = np.exp(1j * dpsi)
    dt = np.diff(ts)
    span = ts[-1] - ts[0]
    A = np.sum(0.5 * (e[1:] + e[:-1]) * dt)
    if abs(A) < 0.2 * span:  # turned most of a circle: the chord says little
        return None
    fx = imu.accel_mps2[w, 0]
    ds = np.concatenate([[0.0], np.cumsum(0.5 * (fx[1:] + fx[:-1]) * dt)])
    ds -= ds[-1]  # s(t) - s(t_b)
    B = np.sum(0.5 * (ds[1:] * e[1:] + ds[:-1] * e[:-1]) * dt) if np.isfinite(ds).all() else 0.0
    D = chord_speed * span  # the chord over the samples' span (the fixes' interval when the IMU covers it)
    speed = D / abs(A)  # constant speed
    ab = float(np.real(A * np.conj(B)))
    disc = ab * ab - abs(A) ** 2 * (abs(B) ** 2 - D * D)
    if disc >= 0.0:
        s_b = (-ab + math.sqrt(disc)) / abs(A) ** 2
        if s_b > 0.0 and s_b + float(np.min(ds)) >= 0.0:  # a profile that never drives backwards
            speed = s_b
        else:
            B = 0.0
    else:
        B = 0.0
    return (float(np.angle(np.exp(1j * (chord_course - np.angle(speed * A + B))))), float(speed),
            float(-dpsi[0]))


@dataclass(frozen=True)
class GyroBias:
    mean: np.ndarray  # (3,) [rad/s]
    sigma: np.ndarray  # (3,) [rad/s]
    t0: float  # the standstill it was averaged over [s]
    t1: float

    @property
    def how(self) -> str:
        return (f"gyro bias from the standstill {self.t0:.2f}-{self.t1:.2f} s "
                f"(+-{np.max(self.sigma):.2g} rad/s)")


def standstill_gyro_bias(imu_t: np.ndarray, gyro: np.ndarray, speed_t: np.ndarray, speed: np.ndarray,
                         t_end: float, gyro_density: float, gyro_random_walk: float, c) -> GyroBias | None:
    """The gyro bias from the last standstill before ``t_end``, or None.

    A standstill is a run of consecutive speed samples (wheel, odometry or GNSS speed, sorted by time) all at
    most ``c.standstill_speed_mps``, lasting at least ``c.standstill_min_s``, over which the gyro's mean rate
    stays below ``c.standstill_max_rate_dps`` on every axis (no turn on the spot). Its 1-sigma is the larger of
    the white-noise ``density / sqrt(T)`` and the samples' ``std / sqrt(N)`` (vibration), doubled for the
    samples' correlation, plus the bias random walk from the standstill's middle to ``t_end``."""
    if not len(speed_t) or not len(imu_t):
        return None
    o = np.argsort(speed_t, kind="stable")
    st, sp = np.asarray(speed_t, float)[o], np.abs(np.asarray(speed, float)[o])
    keep = st <= t_end
    st, sp = st[keep], sp[keep]
    still = sp <= c.standstill_speed_mps
    # runs of consecutive standstill samples, the latest first
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
    for a, b in zip(edges[::2][::-1], edges[1::2][::-1]):
        t0, t1 = float(st[a]), float(st[b - 1])
        if t1 - t0 < c.standstill_min_s:
            continue
        w = (imu_t >= t0) & (imu_t <= t1)
        n = int(w.sum())
        if n < 10:
            continue
        g = gyro[w]
        b = gyro_bias_of(g.mean(0), g.std(0), n, t0, t1, t_end, gyro_density, gyro_random_walk, c)
        if b is not None:
            return b
    return None


def gyro_bias_of(mean: np.ndarray, std: np.ndarray, n: int, t0: float, t1: float, t_end: float,
                 gyro_density: float, gyro_random_walk: float, c) -> GyroBias | None:
    """The gyro bias of a standstill ``t0..t1`` whose ``n`` gyro samples have this mean and standard deviation
    (per axis), held to ``t_end`` (:func:`standstill_gyro_bias`), or None for a turn on the spot (a mean rate
    above ``c.standstill_max_rate_dps``)."""
    if np.any(np.abs(mean) > np.radians(c.standstill_max_rate_dps)):
        return None
    span = t1 - t0
    sigma = 2.0 * np.maximum(gyro_density / np.sqrt(span), np.asarray(std, float) / np.sqrt(n))
    sigma = np.sqrt(sigma**2 + gyro_random_walk**2 * max(t_end - 0.5 * (t0 + t1), 0.0))
    return GyroBias(np.asarray(mean, float), sigma, t0, t1)


class StandstillGyro:
    """The standstills during a run, as they end (a zero angular rate update, ZARU: Groves 2013, *Principles of
    GNSS, inertial, and multisensor integrated navigation systems*, 2nd ed., sec. 15.3.3): fed the speed samples
    (wheel speed, odometry) and the gyro samples in time order, it returns through :meth:`speed` each run of
    speed samples at most ``c.standstill_speed_mps`` lasting at least ``c.standstill_min_s`` as a
    :class:`GyroBias` (the mean rate of the gyro samples between its first and last speed samples), once the
    next moving sample ends it, or each ``c.standstill_wait_s`` of a long one. Running sums: O(1) memory."""

    def __init__(self, gyro_density: float, gyro_random_walk: float, c) -> None:
        self.density, self.rw, self.c = gyro_density, gyro_random_walk, c
        self.t0 = self.t1 = math.nan  # the open run's first and last still speed samples
        self._run = self._new()  # gyro sums over [t0, t1]
        self._tail = self._new()  # gyro sums after t1 (kept once the next speed sample is still too)

    @staticmethod
    def _new() -> list:
        return [0, np.zeros(3), np.zeros(3)]  # n, sum, sum of squares

    def gyro(self, t: float, w: np.ndarray) -> None:
        if math.isfinite(self.t0) and t > self.t0:
            s = self._tail if t > self.t1 else self._run
            s[0] += 1
            s[1] += w
            s[2] += w * w

    def speed(self, t: float, v: float, t_end: float) -> GyroBias | None:
        """A speed sample [m/s] at ``t``; the ended standstill's bias, held to ``t_end``, or None."""
        c = self.c
        if abs(v) > c.standstill_speed_mps:
            out = self._close(t_end)
            self.t0 = self.t1 = math.nan
            self._run, self._tail = self._new(), self._new()
            return out
        if not math.isfinite(self.t0):
            self.t0 = self.t1 = t
            self._run, self._tail = self._new(), self._new()
            return None
        r, q = self._run, self._tail
        r[0] += q[0]
        r[1] += q[1]
        r[2] += q[2]
        self._tail = self._new()
        self.t1 = t
        if t - self.t0 >= c.standstill_wait_s:  # a long standstill: one bias per standstill_wait_s
            out = self._close(t_end)
            self.t0 = self.t1 = t
            self._run = self._new()
            return out
        return None

    def _close(self, t_end: float) -> GyroBias | None:
        n, s, ss = self._run
        if not math.isfinite(self.t0) or self.t1 - self.t0 < self.c.standstill_min_s or n < 10:
            return None
        mean = s / n
        std = np.sqrt(np.maximum(ss / n - mean * mean, 0.0))
        return gyro_bias_of(mean, std, n, self.t0, self.t1, t_end, self.density, self.rw, self.c)


def initial_state(inputs: Inputs) -> InitialState:
    return initial_state_from(inputs.imu, inputs.gnss, inputs.models)


def initial_state_from(imu, gnss, models, first_candidate: int = 0, heading_rad: float | None = None) -> InitialState:
    """The initial state from pre-processed IMU (:class:`ImuStream`) and GNSS (:class:`GnssObs` or None)
    up to now: every decision uses only data up to the chosen start, so a session can call it as data
    arrives (it raises :class:`EstimatorError` until it can start). Fixes before ``first_candidate`` were
    tried already and are not candidates again (their verdict cannot change)."""
    c = models.cfg.init
    t0 = float(imu.stamp_s[0])
    lever = models.lever_arm_m

    if gnss is None or not len(gnss):
        # the heading: configured, else the orientation stream's first yaw (``heading_rad``)
        if c.heading_deg is None and heading_rad is None:
            raise EstimatorError("no GNSS: set sensors.init.heading_deg (or give an orientation stream) to start "
                                 "without a course")
        w = imu.stamp_s <= t0 + c.gravity_window_s
        roll, pitch = tilt_from_accel(imu.accel_mps2[w].mean(0))
        yaw = np.radians(c.heading_deg) if c.heading_deg is not None else heading_rad
        how = "configured heading, origin" if c.heading_deg is not None else "orientation heading, origin"
        R = euler_zyx_to_rot(yaw, pitch, roll)
        return InitialState(t0, np.zeros(3), np.zeros(3), R, np.full(3, c.sigma_position_m),
                            np.full(3, c.sigma_velocity_mps),
                            np.radians([c.sigma_tilt_deg, c.sigma_tilt_deg, c.sigma_yaw_deg]), how)
    usable = (gnss.reason == "") & (gnss.t >= t0 + c.gravity_window_s)
    chord_fix: dict[int, tuple[float, float, float]] = {}  # fix -> gyro-corrected (course, speed, turn)
    usable[:first_candidate] = False
    if c.heading_deg is None:
        usable &= np.isfinite(gnss.course_rad) & (gnss.speed_mps >= c.min_speed_mps)
        # a velocity 0.5-3 s earlier exists, to separate the acceleration from gravity in the tilt
        has_prev = np.zeros(len(gnss), bool)
        fin = np.isfinite(gnss.course_rad) & np.isfinite(gnss.speed_mps)
        for j in np.flatnonzero(usable):
            back = (gnss.t[j] - gnss.t[:j] >= 0.5 * c.gravity_window_s) & (gnss.t[j] - gnss.t[:j] <= 3.0) & fin[:j]
            has_prev[j] = back.any()
        if len(gnss) > 1 and np.median(np.diff(gnss.t)) <= 3.0:  # sparse fixes cannot resolve it anyway
            usable &= has_prev
        # driving straight: no heading change (gyro) over the interval the course describes; a chord course
        # (from the previous fix) is corrected by the gyro's heading profile instead, up to max_chord_turn_deg
        for j in np.flatnonzero(usable):
            if gnss.course_is_chord and j > 0:
                got = chord_heading(imu, float(gnss.t[j - 1]), float(gnss.t[j]), float(gnss.course_rad[j]),
                                    float(gnss.speed_mps[j]))
                if got is not None and math.degrees(abs(got[2])) <= c.max_chord_turn_deg:
                    chord_fix[j] = got
                    break
                usable[j] = False
                continue
            w = (imu.stamp_s >= gnss.t[j] - c.gravity_window_s) & (imu.stamp_s <= gnss.t[j])
            turn = np.degrees(abs(np.sum(imu.gyro_radps[w, 2][:-1] * np.diff(imu.stamp_s[w])))) if w.sum() > 1 else np.inf
            if turn > c.max_course_change_deg:
                usable[j] = False
            else:
                break  # only the first usable fix matters
    idx = np.flatnonzero(usable)
    if not len(idx) and len(gnss) and not (gnss.reason == "").any():
        from collections import Counter

        why = ", ".join(f"{k} {v}" for k, v in Counter(str(r) for r in gnss.reason).most_common())
        raise EstimatorError(f"every GNSS fix so far was refused by the condition evaluator ({why}): no start")
    if not len(idx):
        raise EstimatorError(f"never drove straight faster than {c.min_speed_mps} m/s with two usable GNSS fixes: "
                             "the heading cannot be initialised (set sensors.init.heading_deg)")
    i = int(idx[0])
    t_init = float(gnss.t[i])
    sigma_yaw = math.radians(c.sigma_yaw_deg)
    if c.heading_deg is not None:
        yaw, how = np.radians(c.heading_deg), "configured heading"
        speed, course = 0.0, yaw
        if np.isfinite(gnss.course_rad[i]) and np.isfinite(gnss.speed_mps[i]):
            speed, course = float(gnss.speed_mps[i]), float(gnss.course_rad[i])
    elif i in chord_fix:
        yaw = course = chord_fix[i][0]
        speed = chord_fix[i][1]
        turn = chord_fix[i][2]
        how = f"chord course at {speed:.1f} m/s, corrected by the gyro's {np.degrees(turn):+.1f} deg turn"
        sigma_yaw = math.hypot(sigma_yaw, CHORD_TURN_SIGMA_SHARE * turn)
    else:
        yaw = course = float(gnss.course_rad[i])
        speed = float(gnss.speed_mps[i])
        how = f"GNSS course at {speed:.1f} m/s"
    sv = np.full(3, c.sigma_velocity_mps)
    if i in chord_fix:  # the speed at the fix from the forward specific force over the chord: the road's
        # unknown pitch (sigma_tilt_deg) integrates to g sin(tilt) T / 2 on average over the interval T
        sv[:2] = math.hypot(c.sigma_velocity_mps, GRAVITY_MPS2 * math.sin(math.radians(c.sigma_tilt_deg)) * 0.5
                            * float(gnss.t[i] - gnss.t[i - 1]))
    roll, pitch, tilt_how, tilt_sigma = _tilt(imu, gnss, c, i, t_init, yaw, speed, float(sv[0]))
    R = euler_zyx_to_rot(yaw, pitch, roll)
    p = gnss.ned[i].copy()
    if not np.isfinite(p[2]):
        p[2] = 0.0
    p = p - R @ lever
    v = np.array([speed * np.cos(course), speed * np.sin(course), 0.0])
    sp = max(float(gnss.sigma_h[i]), c.sigma_position_m)
    return InitialState(t_init, p, v, R, np.array([sp, sp, max(sp, float(gnss.sigma_v[i]))]), sv,
                        np.array([tilt_sigma[0], tilt_sigma[1], sigma_yaw]),
                        f"{how}; {tilt_how}; start t={t_init:.3f}")


def _tilt(imu, gnss, c, i: int, t_init: float, yaw: float, speed: float = math.nan, speed_sigma: float = math.nan
          ) -> tuple[float, float, str, tuple[float, float]]:
    """Roll and pitch at ``t_init`` from the specific force over the window before it, corrected by the
    kinematic acceleration the GNSS velocity shows over the same window (the vehicle may be accelerating).

    Over ``[t_a, t_init]`` the mean kinematic acceleration is ``(v(t_init) - v(t_a)) / (t_init - t_a)``; the
    specific forces are rotated into the body axes at ``t_init`` with the gyro. Then ``R(yaw, pitch, roll)
    f = a - g`` is solved for pitch and roll by least squares.

    Without two GNSS velocities close enough (sparse fixes) the acceleration is the centripetal one of the
    gyro's yaw rate at ``speed`` (no side-slip: ``w_z s`` along the body's y axis), and the forward one is not
    known: the forward specific force left over bounds the pitch's error, the speed's own uncertainty
    (``speed_sigma``) the roll's. Returns roll, pitch, how, and their 1-sigma [rad] (at least
    ``sigma_tilt_deg``).
    """
    vel = np.column_stack([gnss.speed_mps * np.cos(gnss.course_rad), gnss.speed_mps * np.sin(gnss.course_rad)])
    # a chord velocity (from the previous fix) is the mean over its interval: it belongs to the midpoint
    t_v = gnss.t.copy()
    if gnss.course_is_chord:
        t_v[1:] = 0.5 * (gnss.t[1:] + gnss.t[:-1])
    ok = np.isfinite(vel).all(axis=1)
    prev = np.flatnonzero(ok[:i] & (t_v[:i] <= t_v[i] - 0.5 * c.gravity_window_s) & (t_v[:i] >= t_v[i] - 3.0))
    if len(prev):  # longer intervals do not resolve the acceleration
        j = int(prev[-1])
        t_a, t_b = float(t_v[j]), float(t_v[i])
        a_kin = np.append((vel[i] - vel[j]) / (t_b - t_a), 0.0)
        how = f"tilt from gravity minus the GNSS acceleration over {t_b - t_a:.1f} s"
    else:
        t_a, t_b = max(t_init - c.gravity_window_s, float(imu.stamp_s[0])), t_init
        a_kin = None
        how = f"tilt from gravity over {t_b - t_a:.1f} s"
    k = np.flatnonzero((imu.stamp_s >= t_a) & (imu.stamp_s <= t_b))
    if len(k) < 2:
        k = np.arange(min(len(imu.stamp_s), 10))
    # rotate each specific force into the body axes at the window's end: f_end = R_end^T R_k f_k (the window
    # ends at most half a fix interval before t_init; the attitude change over that gap is neglected)
    R = np.eye(3)
    fs = np.zeros((len(k), 3))
    fs[-1] = imu.accel_mps2[k[-1]]
    for n in range(len(k) - 2, -1, -1):
        a, b = k[n], k[n + 1]
        dt = imu.stamp_s[b] - imu.stamp_s[a]
        R = Rotation.from_rotvec(0.5 * (imu.gyro_radps[a] + imu.gyro_radps[b]) * dt).as_matrix() @ R
        fs[n] = R.T @ imu.accel_mps2[a]
    f = fs.mean(0)
    roll0, pitch0 = tilt_from_accel(f)
    sigma_tilt = math.radians(c.sigma_tilt_deg)
    sig = (sigma_tilt, sigma_tilt)
    if a_kin is None:
        a_kin = np.zeros(3)
        if math.isfinite(speed) and speed > 0 and len(k) >= 2:
            # the centripetal acceleration w_z s along each sample's body y, rotated into the window's last axes
            # like the specific forces; into NED with the yaw (the tilt's part of the rotation is second order)
            R = np.eye(3)
            acc = np.zeros((len(k), 3))
            acc[-1] = [0.0, imu.gyro_radps[k[-1], 2] * speed, 0.0]
            for n in range(len(k) - 2, -1, -1):
                a, b = k[n], k[n + 1]
                dt = imu.stamp_s[b] - imu.stamp_s[a]
                R = Rotation.from_rotvec(0.5 * (imu.gyro_radps[a] + imu.gyro_radps[b]) * dt).as_matrix() @ R
                acc[n] = R.T @ np.array([0.0, imu.gyro_radps[a, 2] * speed, 0.0])
            a_body = acc.mean(0)
            cy, sy = math.cos(yaw), math.sin(yaw)
            a_kin = np.array([cy * a_body[0] - sy * a_body[1], sy * a_body[0] + cy * a_body[1], 0.0])
            if abs(a_body[1]) > 0.05:
                how += f" minus the gyro's centripetal {a_body[1]:+.2f} m/s^2 at {speed:.1f} m/s"
            w_z = float(np.mean(imu.gyro_radps[k, 2]))
            s_sigma = speed_sigma if math.isfinite(speed_sigma) else c.sigma_velocity_mps
            sig = (math.hypot(sigma_tilt, abs(w_z) * s_sigma / GRAVITY_MPS2),
                   math.hypot(sigma_tilt, math.atan2(abs(float(f[0])), GRAVITY_MPS2)))
        else:
            sig = (math.hypot(sigma_tilt, math.atan2(abs(float(f[1])), GRAVITY_MPS2)),
                   math.hypot(sigma_tilt, math.atan2(abs(float(f[0])), GRAVITY_MPS2)))
    target = a_kin - np.array([0.0, 0.0, GRAVITY_MPS2])

    def resid(x):
        return euler_zyx_to_rot(yaw, x[0], x[1]) @ f - target

    sol = least_squares(resid, [pitch0, roll0])
    return float(sol.x[1]), float(sol.x[0]), how, sig
