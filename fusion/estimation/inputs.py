"""Pre-processed inputs as whole arrays (no file IO except the IMU calibration file named in the config).

The estimators consume records one at a time through a session (:mod:`fusion.estimation.session`), whose
streaming pre-processor does what ``prepare_inputs`` does here in one vectorised pass (IMU calibration and
LPF, GNSS to NED, the shared sensor models' sigmas and condition evaluator, the ablations). The reports and
plots use these arrays; a test keeps the two paths equal.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from fusion.config import Config
from fusion.core.frames import FRD_R_CAMOPT, quat_wxyz_to_rot
from fusion.core.geodesy import Datum, geodetic_to_ned
from fusion.core.measurements import GnssStream, ImuStream, VoMeasurement, VoPositionStream, VoStatus, WheelSpeedStream
from fusion.core.preprocess import choose_datum, preprocess_imu
from fusion.errors import DataError
from fusion.estimation.models import SensorModels


@dataclass(frozen=True)
class Ablation:
    """What a run leaves out, at the source (a session never sees the dropped records)."""

    gnss_decimate: int = 1  # keep 1 fix in N
    gnss_outages: tuple[tuple[float, float], ...] = ()  # [s from the start of the data]
    no_vo: bool = False
    no_wheel: bool = False
    no_gnss: bool = False


@dataclass(frozen=True)
class GnssObs:
    """GNSS fixes in NED with their model sigma and the condition evaluator's verdict."""

    t: np.ndarray
    ned: np.ndarray  # (N, 3) antenna position [m]
    sigma_h: np.ndarray  # (N,) per horizontal axis [m]
    sigma_v: np.ndarray  # (N,) [m]
    reason: np.ndarray  # (N,) "" = usable, else why the condition evaluator refused it
    speed_mps: np.ndarray
    course_rad: np.ndarray
    course_is_chord: bool = False  # course from the previous fix (mean over the interval), not Doppler

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class VoPositionObs:
    t: np.ndarray
    ned: np.ndarray
    sigma: np.ndarray  # (N, 3)


@dataclass(frozen=True)
class VoDisplacement:
    """North/east displacement of the body between ``t0`` and ``t1`` from metric VO positions [m], with its
    1-sigma per axis (the two samples' sigmas combined, as for the difference of two independent fixes)."""

    t0: float
    t1: float
    d_ne: np.ndarray
    sigma_ne: np.ndarray


def vo_displacements(obs: VoPositionObs, interval_s: float, max_interval_s: float = np.inf) -> tuple[VoDisplacement, ...]:
    """Consecutive displacements between samples at least ``interval_s`` apart (each sample used once as an
    end and once as a start, so the chain covers the track without overlap). A gap between two samples
    longer than ``max_interval_s`` breaks the chain: the next displacement starts after it."""
    out, i = [], 0
    for j in range(1, len(obs.t)):
        if obs.t[j] - obs.t[j - 1] > max_interval_s:
            i = j
            continue
        if obs.t[j] - obs.t[i] >= interval_s - 1e-9:
            out.append(VoDisplacement(float(obs.t[i]), float(obs.t[j]), obs.ned[j, :2] - obs.ned[i, :2],
                                      np.hypot(obs.sigma[i, :2], obs.sigma[j, :2])))
            i = j
    return tuple(out)


@dataclass(frozen=True)
class BodyVo:
    """A VO measurement in body axes: ``dR`` = body(t0)_R_body(t1), ``direction`` the unit translation in
    body(t0) axes (``None`` when the VO flagged it degenerate), ``reason`` why it is refused (``""`` = usable)."""

    t0: float
    t1: float
    dR: np.ndarray
    direction: np.ndarray | None
    reason: str


def vo_to_body(m: VoMeasurement, body_R_cam: np.ndarray, reason: str) -> BodyVo:
    cR = quat_wxyz_to_rot(np.asarray(m.c0_q_c1, float))
    dR = body_R_cam @ cR @ body_R_cam.T
    t = body_R_cam @ np.asarray(m.c0_t_c1, float)
    n = float(np.linalg.norm(t))
    direction = t / n if n > 1e-9 and m.status == VoStatus.OK else None
    return BodyVo(float(m.stamp_from_s), float(m.stamp_s), dR, direction, reason)


@dataclass(frozen=True)
class Inputs:
    imu: ImuStream  # pre-processed, body frame (FRD)
    datum: Datum
    models: SensorModels
    gnss: GnssObs | None
    wheel: WheelSpeedStream | None
    vo: tuple[BodyVo, ...] = ()
    vo_position: VoPositionObs | None = None  # used as fixes (sensors.vo_position.mode absolute)
    vo_displacement: tuple[VoDisplacement, ...] = ()  # mode relative (the default)
    t_start: float = 0.0
    notes: list[str] = field(default_factory=list)


def course_from_positions(t: np.ndarray, ned: np.ndarray, max_interval_s: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """Speed and course over ground at each fix from the previous fix (backward difference, so causal):
    the mean velocity over the interval, NaN when the interval exceeds ``max_interval_s``."""
    n = len(t)
    speed, course = np.full(n, np.nan), np.full(n, np.nan)
    if n < 2:
        return speed, course
    dt = np.diff(t)
    d = np.diff(ned[:, :2], axis=0)
    ok = (dt > 0) & (dt <= max_interval_s)
    speed[1:] = np.where(ok, np.hypot(d[:, 0], d[:, 1]) / np.where(dt > 0, dt, 1.0), np.nan)
    course[1:] = np.where(ok, np.arctan2(d[:, 1], d[:, 0]), np.nan)
    return speed, course


def prepare_inputs(dataset, cfg: Config, ablation: Ablation = Ablation(),
                   vo: tuple[VoMeasurement, ...] = (), body_R_cam: np.ndarray | None = None) -> Inputs:
    """Pre-processed inputs of a :class:`fusion.tools.dataset.Dataset`; ``vo`` are relative camera motions
    (from ``fusion vo``), ``body_R_cam`` the camera extrinsic (default: the dataset's first camera, else a
    forward-looking optical camera)."""
    from calibration.imu_model import load_imu_calibration

    rec = dataset.recording
    imu_raw = rec.first("imu")
    if imu_raw is None or len(imu_raw) < 10:
        raise DataError.at(dataset.root or dataset.meta.name, None, "sensors", "an IMU stream is required")
    imu_sensor = dataset.sensor(imu_raw.sensor_id)
    calib = cfg.preprocess.imu.calibration_file
    imu, _ = preprocess_imu(imu_raw, cfg.preprocess.imu.lowpass, load_imu_calibration(calib) if calib else None)
    t_start = float(imu.stamp_s[0])
    notes: list[str] = []

    gnss_stream: GnssStream | None = None if ablation.no_gnss else rec.first("gnss")
    lever = None
    if gnss_stream is not None:
        lever = dataset.sensor(gnss_stream.sensor_id).lever_arm_m
    models = SensorModels.resolve(cfg.sensors, imu_sensor.noise, lever)

    if dataset.meta.datum is not None and cfg.preprocess.gnss.datum_lat_deg is None:
        d = dataset.meta.datum
        datum = Datum(d.lat_deg, d.lon_deg, d.alt_m)
    elif gnss_stream is not None and len(gnss_stream):
        datum = choose_datum(gnss_stream, cfg.preprocess.gnss)
    elif cfg.preprocess.gnss.datum_lat_deg is not None:
        g = cfg.preprocess.gnss
        datum = Datum(g.datum_lat_deg, g.datum_lon_deg, g.datum_alt_m or 0.0)
    else:
        raise DataError.at(dataset.root or dataset.meta.name, None, "datum", "no GNSS and no datum: cannot place NED")

    gnss = None
    if gnss_stream is not None and len(gnss_stream):
        keep = np.arange(len(gnss_stream))
        if ablation.gnss_decimate > 1:
            keep = keep[:: ablation.gnss_decimate]
        for a, b in ablation.gnss_outages:
            tt = gnss_stream.stamp_s[keep] - t_start
            keep = keep[(tt < a) | (tt >= b)]
        g = gnss_stream.select(keep)
        ned = geodetic_to_ned(g.lat_deg, g.lon_deg, g.alt_m, datum)
        sig_h = models.gnss_sigma_h(g.sigma_ned_m[:, :2], g.fix_quality)
        sig_v = models.gnss_sigma_v(g.sigma_ned_m[:, 2], sig_h)
        reason = models.gnss_condition(g.fix_quality, g.hdop, g.num_sats, sig_h)
        speed, course = g.speed_mps, g.course_rad
        chord = not np.isfinite(course).any()
        if chord:
            speed, course = course_from_positions(g.stamp_s, ned)
            # a chord shorter than 3 sigma of the difference of two fixes is noise, not motion
            moved = speed * np.concatenate([[np.nan], np.diff(g.stamp_s)])
            with np.errstate(invalid="ignore"):
                noise = ~(moved > 3.0 * np.sqrt(2.0) * sig_h)
            speed, course = np.where(noise, np.nan, speed), np.where(noise, np.nan, course)
            notes.append("GNSS has no course: speed and course taken from position differences")
        gnss = GnssObs(g.stamp_s, ned, sig_h, sig_v, reason,
                       speed, course, chord)
        if ablation.gnss_decimate > 1 or ablation.gnss_outages:
            notes.append(f"GNSS ablation: kept {len(g)} of {len(gnss_stream)} fixes")

    wheel = rec.first("wheel_speed") if (cfg.sensors.wheel.enabled and not ablation.no_wheel) else None
    if wheel is not None and cfg.sensors.wheel.scale != 1.0:
        wheel = replace(wheel, speed_mps=wheel.speed_mps * cfg.sensors.wheel.scale)
    vop, vod = None, ()
    vps: VoPositionStream | None = rec.first("vo_position")
    if vps is not None and cfg.sensors.vo_position.enabled and not ablation.no_vo:
        c = cfg.sensors.vo_position
        ned = geodetic_to_ned(vps.lat_deg, vps.lon_deg, vps.alt_m, datum)
        vop = VoPositionObs(vps.stamp_s, ned, models.vo_position_sigma(vps.sigma_ned_m))
        if c.mode == "relative":
            vod = vo_displacements(vop, c.interval_s, c.max_interval_s)
            vop = None
            notes.append(f"VO positions used as {len(vod)} displacements {c.interval_s:g} s or more apart")
    body_vo: tuple[BodyVo, ...] = ()
    if vo and not ablation.no_vo and cfg.sensors.vo.enabled:
        if body_R_cam is None:
            cam = next((s for s in dataset.meta.sensors if s.kind == "camera"), None)
            body_R_cam = quat_wxyz_to_rot(np.asarray(cam.body_T_sensor.quat_wxyz)) if cam else FRD_R_CAMOPT
        body_vo = tuple(vo_to_body(m, body_R_cam, models.vo_condition(m)) for m in vo)
    return Inputs(imu, datum, models, gnss, wheel, body_vo, vop, vod, t_start, notes)
