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
from fusion.core.measurements import FixQuality, GnssFix, ImuSample, VoPosition, WheelSpeed

TYPES = {"imu": ImuSample, "gnss": GnssFix, "wheel": WheelSpeed, "vo_position": VoPosition}
KIND_OF = {"imu": "imu", "gnss": "gnss", "wheel": "wheel_speed", "vo_position": "vo_position"}
_NAN = float("nan")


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
    return tuple(_num({name: x}, name, required=required, lo=lo, hi=hi) for x in v)


def _stamp(rec: dict) -> float:
    t = _num(rec, "stamp_s", required=True, lo=-1e12, hi=1e12)
    return float(format(t, ".9f"))


def _sensor(rec: dict, allowed: dict[str, str | None], kind: str) -> str:
    want = allowed.get(kind)
    sid = rec.get("sensor_id", want)
    if want is None:
        raise RecordError("type", f"this session has no {kind} sensor (declare it when creating the session)")
    if sid != want:
        raise RecordError("sensor_id", f"'{sid}' is not this session's {kind} sensor '{want}'")
    return want


def decode(rec, limits: ValidationConfig, sensors: dict[str, str | None]):
    """One wire record as its typed record, checked against ``limits`` and quantised to the dataset's
    precision; ``sensors``: the session's sensor id per kind. Raises :class:`RecordError`."""
    if not isinstance(rec, dict):
        raise RecordError("type", f"expected a mapping, got {type(rec).__name__}")
    typ = rec.get("type")
    if typ not in TYPES:
        raise RecordError("type", f"unknown record type {typ!r} (expected one of {', '.join(TYPES)})")
    sid = _sensor(rec, sensors, KIND_OF[typ])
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


def encode(record) -> dict:
    """A typed record in its wire form (what the client sends)."""
    name = {ImuSample: "imu", GnssFix: "gnss", WheelSpeed: "wheel", VoPosition: "vo_position"}.get(type(record))
    if name is None:
        raise TypeError(f"the service does not take {type(record).__name__} records")
    out = {"type": name}
    for f in record.__slots__:
        v = getattr(record, f)
        if isinstance(v, tuple):
            v = [float(x) for x in v]
        elif isinstance(v, FixQuality):
            v = int(v)
        elif isinstance(v, float) and math.isnan(v):
            continue  # absent
        out[f] = v
    return out
