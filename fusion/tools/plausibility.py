"""Unit and plausibility checks of a dataset at load (``fusion validate`` and ``fusion run``).

Each check compares what a stream says with what physics or another stream says, and names the file and the
likely mistake:

- **accelerometer unit**: the specific force's median magnitude at standstill (else over the whole log) is
  gravity. About ``g * 9.81`` with ``accel_unit: g`` means the file is in m/s^2; about ``1`` with
  ``accel_unit: m/s^2`` means it is in g (an error). Far from both: a warning (gravity removed? another unit?).
- **gyro unit**: the yaw rate about gravity against the GNSS course rate while driving (least squares
  scale over fix intervals with turning). A scale near 57.3 or 1/57.3 is a deg/s - rad/s mix-up (an error);
  without enough turning or GNSS, rates above 10 rad/s (573 deg/s) in a file declared rad/s are an error.
- **wheel speed scale**: the median wheel/GNSS speed ratio while moving. Near 3.6 (km/h), 2.24 (mph) or
  their inverses: an error naming the unit; off by more than 20 %: a warning (tyre size, sensors.wheel.scale).

:func:`check_plausibility` returns the errors (as :class:`~fusion.errors.Issue`) and the warnings (text).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fusion.core.measurements import GnssStream, ImuStream, WheelSpeedStream
from fusion.errors import Issue
from fusion.units import STANDARD_GRAVITY_MPS2 as G

_DEG = 180.0 / math.pi
_EARTH_R = 6378137.0


def _near(x: float, target: float, tol: float = 0.25) -> bool:
    return x > 0 and abs(math.log(x / target)) < math.log1p(tol)


def _standstill(imu: ImuStream) -> np.ndarray:
    """Samples in 1 s windows where the gyro is quiet (< 0.02 rad/s) and the specific force steady (std < 0.1
    of its magnitude): a mask."""
    n = len(imu.stamp_s)
    if n < 20:
        return np.zeros(n, bool)
    dt = float(np.median(np.diff(imu.stamp_s)))
    w = max(int(round(1.0 / dt)) if dt > 0 else 10, 5)
    gyro = np.linalg.norm(imu.gyro_radps, axis=1)
    acc = np.linalg.norm(imu.accel_mps2, axis=1)
    quiet = np.zeros(n, bool)
    for s in range(0, n - w + 1, w):
        a = acc[s:s + w]
        if np.all(gyro[s:s + w] < 0.02) and np.std(a) < 0.1 * max(float(np.mean(a)), 1e-9):
            quiet[s:s + w] = True
    return quiet


def _accel_unit(path: str, sensor, imu: ImuStream) -> tuple[list[Issue], list[str]]:
    acc = np.linalg.norm(imu.accel_mps2, axis=1)
    acc = acc[np.isfinite(acc)]
    if len(acc) < 10:
        return [], []
    still = _standstill(imu)
    where = "at standstill" if still.sum() >= 10 else "over the whole log"
    med = float(np.median(np.linalg.norm(imu.accel_mps2[still], axis=1) if still.sum() >= 10 else acc))
    declared = str(sensor.accel_unit)
    raw = med / sensor.accel_unit.si  # the median magnitude in the file's own numbers
    if _near(med, G, 0.3):
        return [], []
    if declared == "g" and _near(raw, G, 0.3):
        return [Issue(path, None, "ax", f"accelerometer declared in g (accel_unit: g) but the specific force's "
                                        f"median magnitude {where} is {raw:.3g} g = {med:.4g} m/s^2, not 1 g: the "
                                        "file is in m/s^2; set accel_unit: m/s^2 in dataset.yaml")], []
    if declared != "g" and _near(raw, 1.0, 0.3):
        return [Issue(path, None, "ax", f"accelerometer declared in m/s^2 but the specific force's median "
                                        f"magnitude {where} is {raw:.3g} m/s^2, not 9.81: the file is in g; set "
                                        "accel_unit: g in dataset.yaml")], []
    return [], [f"{path}: the specific force's median magnitude {where} is {med:.3g} m/s^2, not gravity "
                f"({G:.4g}): is gravity removed (linear acceleration), or the unit ({declared}) wrong?"]


def _local_en(g: GnssStream) -> np.ndarray:
    lat0 = math.radians(float(g.lat_deg[0]))
    return np.column_stack([np.radians(g.lon_deg - g.lon_deg[0]) * _EARTH_R * math.cos(lat0),
                            np.radians(g.lat_deg - g.lat_deg[0]) * _EARTH_R])


def _gnss_speed_course(g: GnssStream, step_s: float = 1.0, chord_s: float = 3.0):
    """(t, speed, course) about every ``step_s``: the receiver's speed and course when it reports them, else
    from ``chord_s`` chords of the track (non-overlapping)."""
    t = g.stamp_s
    if len(t) < 3:
        return None
    dt = float(np.median(np.diff(t)))
    if g.course_rad is not None and g.speed_mps is not None and np.isfinite(g.course_rad).mean() > 0.5:
        k = max(int(round(step_s / dt)) if dt > 0 else 1, 1)
        ok = np.isfinite(g.course_rad) & np.isfinite(g.speed_mps)
        idx = np.flatnonzero(ok)[::k]
        return (t[idx], g.speed_mps[idx], g.course_rad[idx]) if len(idx) > 3 else None
    ok = np.isfinite(g.lat_deg) & np.isfinite(g.lon_deg)
    if ok.sum() < 3:
        return None
    t, en = t[ok], _local_en(g)[ok]
    k = max(int(round(chord_s / dt)) if dt > 0 else 1, 1)
    if len(t) <= 2 * k:
        return None
    t, en = t[::k], en[::k]  # consecutive, non-overlapping chords
    d = en[1:] - en[:-1]
    tt = 0.5 * (t[1:] + t[:-1])
    span = t[1:] - t[:-1]
    good = span > 0
    return tt[good], (np.hypot(d[:, 0], d[:, 1])[good] / span[good]), np.arctan2(d[:, 0], d[:, 1])[good]


def _gyro_unit(path: str, sensor, imu: ImuStream, gnss: GnssStream | None) -> tuple[list[Issue], list[str]]:
    gyr = imu.gyro_radps
    declared = str(sensor.gyro_unit)
    fin = np.all(np.isfinite(gyr), axis=1)
    if fin.sum() < 10:
        return [], []
    # the yaw rate: about the gravity direction in the body (the median specific force)
    a = np.median(imu.accel_mps2[fin], axis=0)
    up = a / max(float(np.linalg.norm(a)), 1e-9)
    yaw = gyr[fin] @ up
    ts = imu.stamp_s[fin]
    sc = _gnss_speed_course(gnss) if gnss is not None and len(gnss) > 3 else None
    if sc is not None:
        tc, speed, course = sc
        moving = speed > 3.0
        if moving.sum() >= 5:
            dc = np.diff(np.unwrap(course))
            ok = moving[1:] & moving[:-1]
            # the yaw change over each interval from the gyro
            cum = np.concatenate([[0.0], np.cumsum(0.5 * (yaw[1:] + yaw[:-1]) * np.diff(ts))])
            gi = np.interp(tc, ts, cum)
            dg = np.diff(gi)
            ok &= (tc[1:] >= ts[0]) & (tc[:-1] <= ts[-1])
            corr = (abs(float(np.corrcoef(dc[ok], dg[ok])[0, 1])) if ok.sum() >= 5 and np.std(dc[ok]) > 0
                    and np.std(dg[ok]) > 0 else 0.0)
            # enough turning, and the two rates correlated (a scale is only meaningful then)
            if ok.sum() >= 5 and float(np.sum(np.abs(dc[ok]))) > math.radians(90) and corr > 0.7:
                k = abs(float(np.sum(dc[ok] * dg[ok]) / max(float(np.sum(dg[ok] ** 2)), 1e-300)))
                if _near(k, _DEG, 0.3):
                    return [Issue(path, None, "gx", f"gyro declared in {declared} but the GNSS course turns "
                                                    f"{k:.3g} times faster than the gyro says: the file is in rad/s; "
                                                    "set gyro_unit: rad/s in dataset.yaml")], []
                if _near(k, 1.0 / _DEG, 0.3):
                    return [Issue(path, None, "gx", f"gyro declared in {declared} but the GNSS course turns "
                                                    f"{1 / k:.3g} times slower than the gyro says: the file is in "
                                                    "deg/s; set gyro_unit: deg/s in dataset.yaml")], []
                if not _near(k, 1.0, 0.5):
                    return [], [f"{path}: the GNSS course turns {k:.3g} times as fast as the gyro's yaw rate "
                                f"(declared {declared}): a unit, scale or axis problem?"]
                return [], []
    p99 = float(np.percentile(np.abs(gyr[fin]), 99))
    if declared == "rad/s" and p99 > 10.0:
        return [Issue(path, None, "gx", f"gyro declared in rad/s but 1 % of its rates exceed {p99:.3g} rad/s "
                                        f"({p99 * _DEG:.3g} deg/s), implausible for a vehicle: the file is in "
                                        "deg/s; set gyro_unit: deg/s in dataset.yaml")], []
    return [], []


_SPEED_UNITS = {"km/h": 3.6, "mph": 1.0 / 0.44704}


def _wheel_scale(path: str, wheel: WheelSpeedStream, gnss: GnssStream | None) -> tuple[list[Issue], list[str]]:
    if gnss is None or len(gnss) < 5 or len(wheel) < 5:
        return [], []
    if gnss.speed_mps is not None and np.isfinite(gnss.speed_mps).sum() >= 5:
        ok = np.isfinite(gnss.speed_mps)
        tg, vg = gnss.stamp_s[ok], gnss.speed_mps[ok]
    else:
        sc = _gnss_speed_course(gnss)
        if sc is None:
            return [], []
        tg, vg = sc[0], sc[1]
    inside = (tg >= wheel.stamp_s[0]) & (tg <= wheel.stamp_s[-1])
    fw = np.isfinite(wheel.speed_mps)
    if fw.sum() < 5:
        return [], []
    vw = np.interp(tg[inside], wheel.stamp_s[fw], np.abs(wheel.speed_mps[fw]))
    vg = vg[inside]
    moving = (vg > 3.0) & (vw > 0.5)
    if moving.sum() < 10:
        return [], []
    r = float(np.median(vw[moving] / vg[moving]))
    for unit, f in _SPEED_UNITS.items():
        if _near(r, f, 0.1):
            return [Issue(path, None, "speed_mps", f"wheel speed is {r:.3g} times the GNSS speed while driving: "
                                                   f"the file is in {unit}, not m/s (divide by {f:.4g})")], []
        if _near(r, 1.0 / f, 0.1):
            return [Issue(path, None, "speed_mps", f"wheel speed is {r:.3g} times the GNSS speed while driving: "
                                                   f"is the GNSS speed in {unit}?")], []
    if not _near(r, 1.0, 0.2):
        return [], [f"{path}: wheel speed is {r:.3g} times the GNSS speed while driving (more than 20 % off): "
                    "check the unit, the tyre size or sensors.wheel.scale"]
    return [], []


def check_plausibility(root: Path | None, meta, streams: dict) -> tuple[list[Issue], list[str]]:
    """Every check above over the dataset's streams (SI units, after reading)."""
    errors: list[Issue] = []
    warnings: list[str] = []
    gnss = next((streams[s.id] for s in meta.sensors if str(s.kind) == "gnss" and s.id in streams), None)

    def name(s) -> str:
        return str(Path(root) / s.file) if root is not None else s.file

    for s in meta.sensors:
        st = streams.get(s.id)
        if st is None or len(st) < 10:
            continue
        if str(s.kind) == "imu":
            for e, w in (_accel_unit(name(s), s, st), _gyro_unit(name(s), s, st, gnss)):
                errors += e
                warnings += w
        elif str(s.kind) == "wheel_speed":
            e, w = _wheel_scale(name(s), st, gnss)
            errors += e
            warnings += w
    return errors, warnings
