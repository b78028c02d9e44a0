"""The wire form of the typed records (no IO): decode and check one record, and quantise it to exactly what
the session's dataset folder will hold, so the live session and ``fusion run`` of its log see the same
numbers (``docs/service.md``, "Records").

A record on the wire is a mapping with ``type`` and the fields of its :mod:`fusion.core.measurements`
dataclass, e.g. ``{"type": "imu", "stamp_s": 12.3, "accel_mps2": [0, 0, -9.81], "gyro_radps": [0, 0, 0]}``.
"""

from __future__ import annotations

import math

import numpy as np

from fusion.config import ValidationConfig
from fusion.core.measurements import (BodyVelocity, FixQuality, GnssFix, ImuSample, OrientationSample, VoMeasurement,
                                      VoPosition, VoStart, VoStatus, WheelSpeed, vo_covariance)
from fusion.service.log import pack_record

TYPES = {"imu": ImuSample, "gnss": GnssFix, "wheel": WheelSpeed, "vo_position": VoPosition, "vo": VoMeasurement,
         "vo_start": VoStart, "orientation": OrientationSample, "body_velocity": BodyVelocity}
NAME_OF = {cls: name for name, cls in TYPES.items()}
KIND_OF = {"imu": "imu", "gnss": "gnss", "wheel": "wheel_speed", "vo_position": "vo_position", "vo": "camera",
           "vo_start": "camera", "orientation": "orientation", "body_velocity": "body_velocity"}
_NAN = float("nan")
_STATUSES = frozenset(str(s) for s in VoStatus)


class RecordError(ValueError):
    """A record that cannot be used: the field and why."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"field '{field}': {message}")
        self.field, self.message = field, message


def _q(v: float, fmt: str) -> float:
    """``v`` as the dataset's CSV writes and reads it back (NaN stays NaN: an empty cell)."""
    return float(format(v, fmt)) if math.isfinite(v) else _NAN


def _num(rec: dict, name: str, *, required: bool = False, lo: float = -math.inf, hi: float = math.inf,
         default: float = _NAN) -> float:
    v = rec.get(name)
    if v is None:
        if required:
            raise RecordError(name, "missing")
        return default
    return _check(v, name, required, lo, hi)


def _check(v, name: str, required: bool, lo: float, hi: float) -> float:
    if v.__class__ is float and lo <= v <= hi and v - v == 0.0:  # the common case first (not NaN, not inf)
        return v
    if v is None:
        if required:
            raise RecordError(name, "missing")
        return _NAN
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RecordError(name, f"expected a number, got {type(v).__name__}")
    v = float(v)
    if math.isnan(v) and not required:
        return _NAN
    if not math.isfinite(v):
        raise RecordError(name, "not finite")
    if not lo <= v <= hi:
        raise RecordError(name, f"impossible value {v:g} (allowed {lo:g} .. {hi:g})")
    return v


def _vec(rec: dict, name: str, n: int, *, required: bool = False, lo: float = -math.inf,
         hi: float = math.inf) -> tuple[float, ...]:
    v = rec.get(name)
    if v is None:
        if required:
            raise RecordError(name, "missing")
        return (_NAN,) * n
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise RecordError(name, f"expected {n} numbers")
    return tuple(_check(x, name, required, lo, hi) for x in v)


def _stamp(rec: dict) -> float:
    t = _num(rec, "stamp_s", required=True, lo=-1e12, hi=1e12)
    return float(format(t, ".9f"))


def _sensor(rec: dict, allowed: dict[str, str | None], kind: str) -> str:
    want = allowed.get(kind)
    key = "camera_id" if kind == "camera" else "sensor_id"
    sid = rec.get(key, want)
    if want is None:
        raise RecordError("type", f"this session has no {kind} sensor (declare it when creating the session)")
    if sid != want:
        raise RecordError(key, f"'{sid}' is not this session's {kind} sensor '{want}'")
    return want


def _int(rec: dict, name: str, default: int, lo: int, hi: int) -> int:
    v = rec.get(name, default)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise RecordError(name, f"expected an integer {lo}..{hi}")
    return v


def _unit_quat(rec: dict, name: str, fmt: str = ".12f") -> tuple[float, ...]:
    """A quaternion as the dataset CSV holds it (each component to ``fmt``), checked to be a unit one."""
    q = tuple(_q(x, fmt) for x in _vec(rec, name, 4, required=True, lo=-1.000001, hi=1.000001))
    norm = math.sqrt(sum(x * x for x in q))
    if abs(norm - 1.0) > 1e-3:
        raise RecordError(name, f"quaternion norm {norm:.6f} is not 1")
    return q


def _vo(rec: dict, camera: str, vo_R: np.ndarray | None) -> VoMeasurement:
    """A relative VO measurement as ``vo_measurements.csv`` holds it: the rotation and translation rotated into
    the forward optical camera's axes when the session's camera has another extrinsic (``vo_R``), then
    quantised; of the covariance the isotropic rotation and direction sigmas that file keeps."""
    t0 = float(format(_num(rec, "stamp_from_s", required=True, lo=-1e12, hi=1e12), ".9f"))
    t1 = _stamp(rec)
    if not t0 < t1:
        raise RecordError("stamp_from_s", f"{t0:.9f} is not before stamp_s {t1:.9f}")
    q = _vec(rec, "c0_q_c1", 4, required=True, lo=-1.000001, hi=1.000001)
    tr = _vec(rec, "c0_t_c1", 3, required=True, lo=-1e6, hi=1e6)
    if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-3:
        raise RecordError("c0_q_c1", "not a unit quaternion")
    unit = rec.get("unit_direction", True)
    if not isinstance(unit, bool):
        raise RecordError("unit_direction", "expected true or false")
    cov = rec.get("covariance")
    sr = sd = _NAN
    if cov is not None and not (isinstance(cov, (list, tuple)) and len(cov) == 0):  # [] or absent: none
        c = _vec(rec, "covariance", 36)
        if not (math.isfinite(c[0]) and math.isfinite(c[21]) and c[0] >= 0 and c[21] >= 0):
            raise RecordError("covariance", "expected a 6x6 covariance (36 numbers, row-major, rotation first) "
                                            "with finite non-negative diagonal")
        n = math.sqrt(sum(x * x for x in tr))
        sr, sd = math.sqrt(c[0]), math.sqrt(c[21]) / max(n, 1e-12)
    tracked = _int(rec, "num_tracked", 0, 0, 10**9)
    inl = _num(rec, "inlier_ratio", lo=0, hi=1)
    par = _num(rec, "parallax_px", lo=0, hi=1e6)
    status = rec.get("status", "ok")
    if status not in _STATUSES:
        raise RecordError("status", f"unknown VO status {status!r} (expected one of {', '.join(sorted(_STATUSES))})")
    if vo_R is not None:
        from fusion.core.frames import quat_wxyz_to_rot, rot_to_quat_wxyz

        q = tuple(rot_to_quat_wxyz(vo_R @ quat_wxyz_to_rot(np.asarray(q, float)) @ vo_R.T))
        tr = tuple(vo_R @ np.asarray(tr, float))
    q = tuple(_q(float(x), ".12f") for x in q)
    tr = tuple(_q(float(x), ".9g") for x in tr)
    cov_q = vo_covariance(_q(sr, ".9g"), _q(sd, ".9g"), np.array(tr))
    return VoMeasurement(t0, t1, q, tr, unit, cov_q, tracked, _q(inl, ".9g"), _q(par, ".9g"), status, camera)


def decode(rec, limits: ValidationConfig, sensors: dict[str, str | None], vo_R: np.ndarray | None = None):
    """One wire record as its typed record, checked against ``limits`` and quantised to the dataset's
    precision; ``sensors``: the session's sensor id per kind (``camera`` for ``vo`` and ``vo_start``);
    ``vo_R``: camera axes to forward-optical-camera axes, when the session's camera has another extrinsic.
    Raises :class:`RecordError`."""
    if not isinstance(rec, dict):
        raise RecordError("type", f"expected a mapping, got {type(rec).__name__}")
    typ = rec.get("type")
    if typ not in TYPES:
        raise RecordError("type", f"unknown record type {typ!r} (expected one of {', '.join(TYPES)})")
    sid = _sensor(rec, sensors, KIND_OF[typ])
    if typ == "imu":  # the bulk of the records: plain floats in range take a short path (the same result)
        q = _plain_imu(rec, limits)
        if q is not None:
            return ImuSample(q[0], q[1:4], q[4:7], _NAN, sid)
    t = _stamp(rec)
    if typ == "imu":
        a = _vec(rec, "accel_mps2", 3, required=True, lo=-limits.max_abs_accel_mps2, hi=limits.max_abs_accel_mps2)
        g = _vec(rec, "gyro_radps", 3, required=True, lo=-limits.max_abs_gyro_radps, hi=limits.max_abs_gyro_radps)
        temp = _num(rec, "temperature_c", lo=-80, hi=150)
        return ImuSample(t, tuple(_q(x, ".9g") for x in a), tuple(_q(x, ".9g") for x in g), _q(temp, ".9g"), sid)
    if typ == "gnss":
        lat = _num(rec, "lat_deg", required=True, lo=-90, hi=90)
        lon = _num(rec, "lon_deg", required=True, lo=-180, hi=360)
        alt = _num(rec, "alt_m", required=True, lo=limits.min_alt_m, hi=limits.max_alt_m)
        fq = rec.get("fix_quality", 1)
        if isinstance(fq, bool) or not isinstance(fq, int) or not 0 <= fq <= 8:
            raise RecordError("fix_quality", "expected an integer 0..8 (NMEA GGA quality)")
        sats = _num(rec, "num_sats", lo=0, hi=255)
        hdop = _num(rec, "hdop", lo=0, hi=99.99)
        sig = _vec(rec, "sigma_ned_m", 3, lo=0)
        speed = _num(rec, "speed_mps", lo=0, hi=limits.max_abs_speed_mps)
        course = _num(rec, "course_rad", lo=-4 * math.pi, hi=4 * math.pi)
        if math.isfinite(course):  # written in degrees [0, 360), read back in radians
            course = float(np.radians(_q(float(np.degrees(course) % 360.0), ".9g")))
        return GnssFix(t, _q(lat, ".10f"), _q(lon, ".10f"), _q(alt, ".4f"), FixQuality(fq),
                       _q(sats, ".0f"), _q(hdop, ".9g"), tuple(_q(x, ".9g") for x in sig), _q(speed, ".9g"), course, sid)
    if typ == "vo":
        return _vo(rec, sid, vo_R)
    if typ == "vo_start":
        return VoStart(t, sid)
    if typ == "orientation":
        # the dataset reader normalises what the CSV holds: a quaternion whose CSV form (12 decimals) normalises
        # back to itself, so the live session and fusion run of the session folder see the same numbers
        qq = _unit_quat(rec, "ned_q_body")
        for _ in range(10):
            q = np.array([qq])
            q = q / np.linalg.norm(q, axis=1)[:, None]
            again = tuple(_q(float(x), ".12f") for x in q[0])
            if again == qq:
                break
            qq = again
        else:
            raise RecordError("ned_q_body", "its 12-decimal form does not settle under normalisation")
        sig = _vec(rec, "sigma_rpy_rad", 3, lo=0, hi=7)
        return OrientationSample(t, tuple(map(float, q[0])), tuple(_q(x, ".9g") for x in sig), sid)
    if typ == "body_velocity":
        vmax = limits.max_abs_speed_mps
        v = _vec(rec, "body_v_mps", 3, required=True, lo=-vmax, hi=vmax)
        sig = _vec(rec, "sigma_mps", 3, lo=0, hi=vmax)
        return BodyVelocity(t, tuple(_q(x, ".9g") for x in v), tuple(_q(x, ".9g") for x in sig), sid)
    if typ == "wheel":
        vmax = limits.max_abs_speed_mps
        speed = _num(rec, "speed_mps", required=True, lo=-vmax, hi=vmax)
        wheels = _vec(rec, "wheels_mps", 4, lo=-vmax, hi=vmax)
        return WheelSpeed(t, _q(speed, ".9g"), tuple(_q(x, ".9g") for x in wheels), sid)
    lat = _num(rec, "lat_deg", required=True, lo=-90, hi=90)
    lon = _num(rec, "lon_deg", required=True, lo=-180, hi=360)
    alt = _num(rec, "alt_m", required=True, lo=limits.min_alt_m, hi=limits.max_alt_m)
    sig = _vec(rec, "sigma_ned_m", 3, lo=0)
    vel = _vec(rec, "ned_velocity_mps", 3, lo=-limits.max_abs_speed_mps, hi=limits.max_abs_speed_mps)
    return VoPosition(t, _q(lat, ".10f"), _q(lon, ".10f"), _q(alt, ".4f"), tuple(_q(x, ".9g") for x in sig),
                      tuple(_q(x, ".9g") for x in vel), sid)


def decode_packed(rec, limits: ValidationConfig, sensors: dict[str, str | None], vo_R: np.ndarray | None = None) -> list:
    """:func:`decode` and the log's list form (:func:`fusion.service.log.pack_record`) in one: what the server
    keeps of a record. A plain IMU record (floats in range, the session's IMU, no temperature) is built as
    its list directly (no record object); anything else goes through :func:`decode`, which names the error."""
    if rec.__class__ is dict and rec.get("type") == "imu":
        want = sensors.get("imu")
        if want is not None and rec.get("sensor_id", want) == want:
            q = _plain_imu(rec, limits)
            if q is not None:
                return ["imu", *q, _NAN, want]
    return pack_record(decode(rec, limits, sensors, vo_R))


def _plain_imu(rec: dict, limits: ValidationConfig) -> tuple | None:
    """A plain IMU record (float stamp and six float components in range, no temperature) as its quantised
    numbers ``(t, ax, ay, az, gx, gy, gz)``; None for anything else (the full checks then name the error)."""
    t, a, g = rec.get("stamp_s"), rec.get("accel_mps2"), rec.get("gyro_radps")
    if not (t.__class__ is float and -1e12 <= t <= 1e12 and a.__class__ is list and g.__class__ is list
            and len(a) == 3 and len(g) == 3 and rec.get("temperature_c") is None):
        return None
    am, gm = limits.max_abs_accel_mps2, limits.max_abs_gyro_radps
    a0, a1, a2 = a
    g0, g1, g2 = g
    if not (a0.__class__ is a1.__class__ is a2.__class__ is g0.__class__ is g1.__class__ is g2.__class__ is float
            and -am <= a0 <= am and -am <= a1 <= am and -am <= a2 <= am
            and -gm <= g0 <= gm and -gm <= g1 <= gm and -gm <= g2 <= gm):
        return None
    return (float(format(t, ".9f")), float(format(a0, ".9g")), float(format(a1, ".9g")), float(format(a2, ".9g")),
            float(format(g0, ".9g")), float(format(g1, ".9g")), float(format(g2, ".9g")))


def encode(record) -> dict:
    """A typed record in its wire form (what the client sends)."""
    name = NAME_OF.get(type(record))
    if name is None:
        raise TypeError(f"the service does not take {type(record).__name__} records")
    out = {"type": name}
    for f in record.__slots__:
        v = getattr(record, f)
        if f == "covariance" and not v:
            continue  # none
        if isinstance(v, bool):
            pass
        elif isinstance(v, str):
            v = str(v)  # (a VoStatus is a str)
        elif isinstance(v, tuple):
            v = [float(x) for x in v]
        elif isinstance(v, FixQuality):
            v = int(v)
        elif isinstance(v, float) and math.isnan(v):
            continue  # absent
        out[f] = v
    return out
