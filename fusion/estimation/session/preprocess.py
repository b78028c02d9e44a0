"""Streaming pre-processing (no IO): raw typed records in, model-ready items out, one record at a time.

The batch path is this path run over a whole dataset (``fusion run`` pushes every record through it);
:func:`fusion.estimation.inputs.prepare_inputs` is the vectorised version the reports use, and a test keeps
the two equal.

- IMU: the seed's ``a_preproc = LPF[a_IMU] - beta_0 - lambda dt - L(T)`` (and the same for the gyro), the
  first-order IIR run causally, sample by sample (``y_{-1} = x_0`` as in :func:`fusion.core.preprocess.iir_lowpass`).
- GNSS: to NED about the datum (the setup's, else the first fix of ``preprocess.gnss.min_fix_quality``), the
  model sigma and the condition evaluator's verdict (shared sensor models), the course from the previous fix
  when the receiver gives neither course nor speed (a receiver with Doppler speed but no course is standing
  still: its course stays unknown).
- VO positions: NED fixes (``sensors.vo_position.mode: absolute``) or the displacement chain (``relative``).
- Camera VO: to body axes through the extrinsic, with the VO quality verdict.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from fusion.config import Config
from fusion.core.geodesy import Datum, geodetic_point_to_ned
from fusion.core.frames import quat_wxyz_to_rot, rot_to_euler_zyx, rot_z, wrap_angle
from fusion.core.measurements import (BodyVelocity, CameraFrame, FixQuality, GnssFix, ImuSample, OrientationSample,
                                      VoMeasurement, VoPosition, VoStart, WheelSpeed)
from fusion.estimation.inputs import BodyVo, VoDisplacement, vo_to_body
from fusion.estimation.models import SPEED_FOR_SIGMA_SAMPLES, SensorModels
from fusion.estimation.session.imus import ImuSet, ImuUnitSpec, sample_floats
from fusion.estimation.session.setup import SensorSetup

COURSE_MAX_INTERVAL_S = 15.0  # a course from two fixes further apart than this is not a course


@dataclass(slots=True)  # (not frozen: one is made per IMU sample, and a frozen __init__ costs 3x; never changed)
class ImuReady:
    t: float
    accel: np.ndarray  # specific force, body frame (FRD) [m/s^2]
    gyro: np.ndarray  # body rate [rad/s]
    synthetic: bool = False  # synthesised by the wheel-speed fallback (no IMU left)


@dataclass(frozen=True, slots=True)
class GnssReady:
    t: float
    ned: np.ndarray  # antenna position [m]; down NaN when the fix has no altitude
    sigma_h: float  # per horizontal axis [m]
    sigma_v: float  # [m]
    reason: str  # "" = usable, else why the condition evaluator refused it
    speed_mps: float
    course_rad: float
    course_is_chord: bool  # the course is the chord from the previous fix (no receiver course)


@dataclass(frozen=True, slots=True)
class WheelReady:
    t: float
    speed_mps: float  # after sensors.wheel.scale


@dataclass(frozen=True, slots=True)
class OrientationReady:
    """An absolute attitude, heading true (a magnetic one has the declination applied)."""

    t: float
    R: np.ndarray  # ned_R_body
    euler: np.ndarray  # yaw, pitch, roll [rad]
    sigma_rpy: np.ndarray  # roll, pitch, yaw 1-sigma [rad] (shared sensor models)


@dataclass(frozen=True, slots=True)
class BodyVelReady:
    t: float
    v: np.ndarray  # body (FRD) velocity [m/s]
    sigma: np.ndarray  # (3,) [m/s] (shared sensor models)
    odom_p: np.ndarray | None = None  # the odometry's pose in its odom frame [m], None when absent or unused
    odom_q: np.ndarray | None = None  # its odom_R_body (w, x, y, z)


@dataclass(frozen=True, slots=True)
class VoFixReady:
    """A VO position used as an absolute fix (``sensors.vo_position.mode: absolute``)."""

    t: float
    ned: np.ndarray
    sigma: np.ndarray  # (3,) [m]


@dataclass(frozen=True, slots=True)
class ChainStart:
    """The start of a VO chain (a camera VO's first frame, or a VO-position chain's first sample): the
    estimators need their state at this time for the measurement that will end there."""

    t: float
    source: str  # "vo" | "vo_position"


Ready = (ImuReady | GnssReady | WheelReady | VoFixReady | VoDisplacement | BodyVo | ChainStart | OrientationReady
         | BodyVelReady)


def ready_time(item: Ready) -> float:
    return item.t1 if isinstance(item, (VoDisplacement, BodyVo)) else item.t


class Preprocessor:
    """Turns raw records into model-ready items; stateful (the LPF, the datum, the previous fix, the chain)."""

    def __init__(self, cfg: Config, setup: SensorSetup, models: SensorModels, datum: Datum | None = None) -> None:
        from calibration.imu_model import load_imu_calibration

        self.cfg, self.setup, self.models = cfg, setup, models
        self._odom_speeds: deque[float] = deque(maxlen=SPEED_FOR_SIGMA_SAMPLES)  # the odometry's last |v_x|
        lp = cfg.preprocess.imu.lowpass
        self._alpha = lp.alpha if lp.enabled and lp.alpha > 0 else 0.0
        self._zero_start = lp.enabled and not lp.init_with_first_sample
        self._y: list[float] | None = None  # LPF state: accel x, y, z, gyro x, y, z
        calib = cfg.preprocess.imu.calibration_file
        self._calib = load_imu_calibration(calib) if calib else None
        self.datum = datum or setup.datum
        g = cfg.preprocess.gnss
        if self.datum is None and g.datum_lat_deg is not None and g.datum_lon_deg is not None \
                and g.datum_alt_m is not None:
            self.datum = Datum(g.datum_lat_deg, g.datum_lon_deg, g.datum_alt_m)
        self._prev_fix: tuple[float, np.ndarray] | None = None
        self._anchor: tuple[float, np.ndarray, np.ndarray] | None = None  # VO-position chain
        self._vp_last_t = -math.inf
        self.ignored: dict[str, int] = {}  # records of sensors the session does not use, by id
        self.imus = ImuSet(_imu_units(cfg, setup, models), cfg.preprocess.imu.redundancy,
                           cfg.preprocess.imu.screen)
        self._temp_c = math.nan

    # ------------------------------------------------------------------------------------------ dispatch
    def push(self, record) -> list[Ready]:
        """The model-ready items of one raw record (none, one, or a displacement plus a chain start); the
        virtual IMU's samples come first (the IMU set's fallback runs on every record's time)."""
        if isinstance(record, ImuSample):
            if record.sensor_id not in self.imus.by_id:
                return self._ignore(record.sensor_id)
            if record.sensor_id == self.setup.imu_id:
                self._temp_c = record.temperature_c
            return [self.imu(*x) for x in self.imus.push(record.sensor_id, float(record.stamp_s), record.accel_mps2,
                                                         record.gyro_radps)]
        if isinstance(record, WheelSpeed) and record.sensor_id == self.setup.wheel_id:
            imu = self.imus.wheel_speed(float(record.stamp_s), float(record.speed_mps) * self.cfg.sensors.wheel.scale,
                                        record.wheels_mps)
        elif isinstance(record, BodyVelocity) and record.sensor_id == self.setup.body_velocity_id \
                and self.setup.wheel_id is None:
            imu = self.imus.wheel_speed(float(record.stamp_s), float(record.body_v_mps[0]))
        else:
            stamp = getattr(record, "stamp_s", None)
            imu = self.imus.tick(float(stamp)) if stamp is not None else []
        items = self._push(record)
        return [self.imu(*x) for x in imu] + items if imu else items

    def _push(self, record) -> list[Ready]:
        if isinstance(record, GnssFix):
            if record.sensor_id != self.setup.gnss_id:
                return self._ignore(record.sensor_id)
            return self.gnss(record)
        if isinstance(record, WheelSpeed):
            if record.sensor_id != self.setup.wheel_id or not self.cfg.sensors.wheel.enabled:
                return self._ignore(record.sensor_id)
            if self.setup.body_velocity_id is not None and self.cfg.sensors.body_velocity.enabled:
                return self._ignore(record.sensor_id)  # the odometry's body velocity is used instead
            return [WheelReady(float(record.stamp_s), float(record.speed_mps) * self.cfg.sensors.wheel.scale)]
        if isinstance(record, VoPosition):
            if record.sensor_id != self.setup.vo_position_id or not self.cfg.sensors.vo_position.enabled:
                return self._ignore(record.sensor_id)
            return self.vo_position(record)
        if isinstance(record, VoMeasurement):
            if not self.cfg.sensors.vo.enabled or self.setup.camera_id is None:
                return self._ignore(record.camera_id)
            return [vo_to_body(record, self.setup.body_R_cam, self.models.vo_condition(record))]
        if isinstance(record, VoStart):
            if not self.cfg.sensors.vo.enabled or self.setup.camera_id is None:
                return self._ignore(record.camera_id)
            return [ChainStart(float(record.stamp_s), "vo")]
        if isinstance(record, OrientationSample):
            if record.sensor_id != self.setup.orientation_id or not self.cfg.sensors.orientation.enabled:
                return self._ignore(record.sensor_id)
            return [self.orientation(record)]
        if isinstance(record, BodyVelocity):
            if record.sensor_id != self.setup.body_velocity_id or not self.cfg.sensors.body_velocity.enabled:
                return self._ignore(record.sensor_id)
            v = np.asarray(record.body_v_mps, float)
            self._odom_speeds.append(abs(float(v[0])))
            sig = self.models.body_velocity_sigmas(v, record.sigma_mps, sum(self._odom_speeds) / len(self._odom_speeds))
            op, oq = np.asarray(record.odom_p_m, float), np.asarray(record.odom_q_wxyz, float)
            if self.cfg.sensors.body_velocity.use_pose and np.all(np.isfinite(op)) and np.all(np.isfinite(oq)):
                return [BodyVelReady(float(record.stamp_s), v, sig, op, oq)]
            return [BodyVelReady(float(record.stamp_s), v, sig)]
        if isinstance(record, CameraFrame):  # the images feed the VO upstream, not the estimators
            return [] if self.setup.camera_id is not None else self._ignore(f"{record.camera_id} (images)")
        raise TypeError(f"not a measurement record: {type(record).__name__}")

    def _ignore(self, sensor_id: str) -> list[Ready]:
        self.ignored[sensor_id] = self.ignored.get(sensor_id, 0) + 1
        return []

    # ----------------------------------------------------------------------------------------------- IMU
    def imu(self, t: float, accel, gyro, synthetic: bool = False) -> ImuReady:
        """One sample of the virtual IMU (the primary's axes and position) through the LPF and the calibration."""
        a = self._alpha
        if a > 0.0:
            x = sample_floats(accel, gyro)
            if self._y is None:
                self._y = [0.0] * 6 if self._zero_start else list(x)
            y = self._y
            b = 1.0 - a
            for i in range(6):  # y_k = a y_{k-1} + (1 - a) x_k (seed eq. LPF)
                y[i] = a * y[i] + b * x[i]
            acc, gyr = np.array(y[:3]), np.array(y[3:])
        elif type(accel) is np.ndarray and type(gyro) is np.ndarray and accel.dtype == np.float64 \
                and gyro.dtype == np.float64:
            acc, gyr = accel, gyro  # the IMU set's own arrays (nothing downstream writes into a sample)
        else:
            acc, gyr = np.array(accel, float), np.array(gyro, float)
        if self._calib is not None:
            c = self._calib
            tt = np.array([t])
            temp = np.array([self._temp_c])
            acc = acc - c.accelerometer.bias(tt, c.calibration_time_s, temp)[0]
            gyr = gyr - c.gyroscope.bias(tt, c.calibration_time_s, temp)[0]
        return ImuReady(float(t), acc, gyr, synthetic)

    def orientation(self, r: OrientationSample) -> OrientationReady:
        R = quat_wxyz_to_rot(np.asarray(r.ned_q_body, float))
        if self.setup.orientation_magnetic and self.setup.declination_rad:
            R = rot_z(self.setup.declination_rad) @ R  # yaw_true = yaw_magnetic + declination
        e = rot_to_euler_zyx(R)
        e[0] = wrap_angle(e[0])
        return OrientationReady(float(r.stamp_s), R, e,
                                self.models.orientation_sigmas(r.sigma_rpy_rad, self.setup.orientation_magnetic))

    # ---------------------------------------------------------------------------------------------- GNSS
    def gnss(self, f: GnssFix) -> list[Ready]:
        m, gcfg = self.models, self.cfg.preprocess.gnss
        q = int(f.fix_quality)
        if self.datum is None:
            if q < max(gcfg.min_fix_quality, 1):
                return []  # nothing to place it against yet (and it would be refused anyway)
            self.datum = Datum(float(f.lat_deg), float(f.lon_deg), float(f.alt_m))
        ned = geodetic_point_to_ned(f.lat_deg, f.lon_deg, f.alt_m, self.datum)
        sig = np.asarray(f.sigma_ned_m, float)
        sigma_h = float(m.gnss_sigma_h(sig[None, :2], np.array([q]))[0])
        sigma_v = float(m.gnss_sigma_v(sig[None, 2], np.array([sigma_h]))[0])
        reason = str(m.gnss_condition(np.array([q]), np.array([f.hdop]), np.array([f.num_sats]),
                                      np.array([sigma_h]))[0])
        speed, course, chord = float(f.speed_mps), float(f.course_rad), False
        if not math.isfinite(course) and not math.isfinite(speed):  # no Doppler: the chord from the last fix
            chord = True
            speed = course = math.nan
            prev = self._prev_fix
            if prev is not None and 0.0 < f.stamp_s - prev[0] <= COURSE_MAX_INTERVAL_S:
                dt = f.stamp_s - prev[0]
                dn, de = ned[0] - prev[1][0], ned[1] - prev[1][1]
                moved = math.hypot(dn, de)
                if moved > 3.0 * math.sqrt(2.0) * sigma_h:  # a shorter chord is the noise of two fixes
                    speed, course = moved / dt, math.atan2(de, dn)
        self._prev_fix = (float(f.stamp_s), ned)
        return [GnssReady(float(f.stamp_s), ned, sigma_h, sigma_v, reason, speed, course, chord)]

    # ---------------------------------------------------------------------------------------- VO position
    def vo_position(self, r: VoPosition) -> list[Ready]:
        if self.datum is None:
            return []
        c = self.cfg.sensors.vo_position
        ned = geodetic_point_to_ned(r.lat_deg, r.lon_deg, r.alt_m, self.datum)
        sig = self.models.vo_position_sigma(np.asarray(r.sigma_ned_m, float))
        t = float(r.stamp_s)
        if c.mode != "relative":
            return [VoFixReady(t, ned, sig)]
        out: list[Ready] = []
        if self._anchor is None or t - self._vp_last_t > c.max_interval_s:  # a gap breaks the chain
            self._anchor = (t, ned, sig)
            out.append(ChainStart(t, "vo_position"))
        elif t - self._anchor[0] >= c.interval_s - 1e-9:
            t0, ned0, sig0 = self._anchor
            out.append(VoDisplacement(t0, t, ned[:2] - ned0[:2], np.hypot(sig0[:2], sig[:2])))
            self._anchor = (t, ned, sig)
        self._vp_last_t = t
        return out


def _imu_units(cfg: Config, setup: SensorSetup, models: SensorModels) -> list[ImuUnitSpec]:
    """The primary (the estimators' body origin and axes) and, with ``use_all_imus``, every other IMU of the
    setup relative to it; a unit without declared noise has the primary's."""
    nd_a, nd_g = models.imu.accel_noise_density, models.imu.gyro_noise_density
    units = [ImuUnitSpec(setup.imu_id, accel_nd=nd_a, gyro_nd=nd_g)]
    metas = {m.sensor_id: m for m in setup.imus}
    prim = metas.get(setup.imu_id)
    if prim is None or not cfg.preprocess.imu.redundancy.use_all_imus:
        return units
    b_R_p = quat_wxyz_to_rot(np.asarray(prim.quat_wxyz, float))
    for m in setup.imus:
        if m.sensor_id == setup.imu_id:
            continue
        b_R_u = quat_wxyz_to_rot(np.asarray(m.quat_wxyz, float))
        r = b_R_p.T @ (np.asarray(m.position_m, float) - np.asarray(prim.position_m, float))
        n = m.noise
        scale = cfg.sensors.imu.noise_scale
        units.append(ImuUnitSpec(m.sensor_id, b_R_p.T @ b_R_u, r,
                                 n.accelerometer_noise_density * scale if n else nd_a,
                                 n.gyroscope_noise_density * scale if n else nd_g))
    return units


def is_usable_fix(quality: int, cfg: Config) -> bool:
    return quality >= max(cfg.preprocess.gnss.min_fix_quality, int(FixQuality.GPS))
