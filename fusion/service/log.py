"""A session's durable log: an append-only file of CRC-checked entries, and its dataset folder.

``DATA_DIR/sessions/ID/log.bin`` starts with :data:`MAGIC`; each entry is ``<u32 length><u32 crc32>`` and a
msgpack payload: a frame ``{"k": "f", "seq": N, "r": [[type, ...fields], ...]}``, a ``reset`` or a
``set_pose``. An entry is appended with one ``os.write`` (the bytes are in the kernel when it returns: they
survive kill -9); ``--durability power`` adds ``fdatasync`` before the ack. A batch of frames is one write
(group commit). On recovery a torn or corrupt tail (short entry, CRC mismatch) is cut off.

The same folder is a dataset (``dataset.yaml`` + one CSV per sensor, ``docs/dataset-format.md``) that
``fusion run`` accepts: :func:`materialise` writes it from the log's current segment (since the last reset).
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from fusion.core.measurements import (BodyVelocity, BodyVelocityStream, FixQuality, GnssFix, GnssStream, ImuSample,
                                      ImuStream, OrientationSample, OrientationStream, Recording, VoMeasurement,
                                      VoPosition, VoPositionStream, VoStart, WheelSpeed, WheelSpeedStream)

MAGIC = b"FUSIONLOG1\n"
VO_DIR = "vo"  # the session's relative VO measurements, inside its dataset folder
_HEAD = struct.Struct("<II")
MAX_ENTRY = 64 << 20


def pack_record(r) -> list:
    """A typed record as a compact list (the log's form)."""
    if isinstance(r, ImuSample):
        return ["imu", r.stamp_s, *r.accel_mps2, *r.gyro_radps, r.temperature_c, r.sensor_id]
    if isinstance(r, GnssFix):
        return ["gnss", r.stamp_s, r.lat_deg, r.lon_deg, r.alt_m, int(r.fix_quality), r.num_sats, r.hdop,
                *r.sigma_ned_m, r.speed_mps, r.course_rad, r.sensor_id]
    if isinstance(r, WheelSpeed):
        return ["wheel", r.stamp_s, r.speed_mps, *r.wheels_mps, r.sensor_id]
    if isinstance(r, VoPosition):
        return ["vo_position", r.stamp_s, r.lat_deg, r.lon_deg, r.alt_m, *r.sigma_ned_m, *r.ned_velocity_mps,
                r.sensor_id]
    if isinstance(r, VoMeasurement):  # the covariance is the diagonal one records.decode makes: two numbers
        c = r.covariance
        return ["vo", r.stamp_from_s, r.stamp_s, *r.c0_q_c1, *r.c0_t_c1, r.unit_direction,
                c[0] if c else None, c[21] if c else None, r.num_tracked, r.inlier_ratio, r.parallax_px,
                str(r.status), r.camera_id]
    if isinstance(r, VoStart):
        return ["vo_start", r.stamp_s, r.camera_id]
    if isinstance(r, OrientationSample):
        return ["orientation", r.stamp_s, *r.ned_q_body, *r.sigma_rpy_rad, r.sensor_id]
    if isinstance(r, BodyVelocity):
        return ["body_velocity", r.stamp_s, *r.body_v_mps, *r.sigma_mps, r.sensor_id]
    raise TypeError(type(r).__name__)


def unpack_record(a: list):
    k = a[0]
    if k == "imu":
        return ImuSample(a[1], tuple(a[2:5]), tuple(a[5:8]), a[8], a[9])
    if k == "gnss":
        return GnssFix(a[1], a[2], a[3], a[4], FixQuality(a[5]), a[6], a[7], tuple(a[8:11]), a[11], a[12], a[13])
    if k == "wheel":
        return WheelSpeed(a[1], a[2], tuple(a[3:7]), a[7])
    if k == "vo_position":
        return VoPosition(a[1], a[2], a[3], a[4], tuple(a[5:8]), tuple(a[8:11]), a[11])
    if k == "vo":
        cov = () if a[11] is None else tuple(map(float, np.diag([a[11]] * 3 + [a[12]] * 3).ravel()))
        return VoMeasurement(a[1], a[2], tuple(a[3:7]), tuple(a[7:10]), a[10], cov, a[13], a[14], a[15], a[16], a[17])
    if k == "vo_start":
        return VoStart(a[1], a[2])
    if k == "orientation":
        return OrientationSample(a[1], tuple(a[2:6]), tuple(a[6:9]), a[9])
    if k == "body_velocity":
        return BodyVelocity(a[1], tuple(a[2:5]), tuple(a[5:8]), a[8])
    raise ValueError(f"unknown record kind {k!r} in the log")


def entry(payload: dict) -> bytes:
    return entry_of(msgpack.packb(payload, use_bin_type=True))


def entry_of(body: bytes) -> bytes:
    """The log entry of a msgpack payload already encoded: its length, its CRC-32, the payload."""
    return _HEAD.pack(len(body), zlib.crc32(body)) + body


class Log:
    """The append side: one file descriptor opened ``O_APPEND``."""

    def __init__(self, path: Path, power: bool) -> None:
        self.path, self.power = path, power
        new = not path.exists() or path.stat().st_size == 0
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.writes = self.fsyncs = 0
        if new:
            self.append([MAGIC])

    def append(self, chunks: list[bytes]) -> None:
        """One write (and, ``power``, one fdatasync) for the whole batch; returns when durable."""
        data = b"".join(chunks)
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
        self.writes += 1
        if self.power:
            os.fdatasync(self.fd)
            self.fsyncs += 1

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


@dataclass
class Recovered:
    entries: list[dict] = field(default_factory=list)
    truncated_bytes: int = 0
    reason: str = ""


def read_log(path: Path, *, repair: bool = False) -> Recovered:
    """Every intact entry; with ``repair`` the torn or corrupt tail is cut off the file (and synced)."""
    data = path.read_bytes() if path.exists() else b""
    out = Recovered()
    if not data.startswith(MAGIC):
        if data and not MAGIC.startswith(data):
            raise ValueError(f"{path}: not a fusion session log")
        good = 0
        out.reason = "empty" if not data else "torn header"
    else:
        pos = good = len(MAGIC)
        while pos < len(data):
            if pos + _HEAD.size > len(data):
                out.reason = "torn entry header"
                break
            n, crc = _HEAD.unpack_from(data, pos)
            body = data[pos + _HEAD.size: pos + _HEAD.size + n]
            if n > MAX_ENTRY or len(body) < n:
                out.reason = "torn entry"
                break
            if zlib.crc32(body) != crc:
                out.reason = "CRC mismatch"
                break
            try:
                out.entries.append(msgpack.unpackb(body, raw=False))
            except Exception:  # noqa: BLE001 - a CRC-valid but undecodable entry ends the good part too
                out.reason = "undecodable entry"
                break
            pos += _HEAD.size + n
            good = pos
    out.truncated_bytes = len(data) - good
    if repair and out.truncated_bytes:
        with open(path, "r+b") as f:
            f.truncate(good)
            if good == 0:
                f.write(MAGIC)
            f.flush()
            os.fsync(f.fileno())
    return out


_STARTS_SEGMENT = ("reset", "set_pose")  # the control entries that start a segment


def segment(entries: list[dict], i: int) -> list[dict]:
    """The entries of segment ``i`` (0: from the start; a reset or set_pose starts the next one, as its first)."""
    seg, start = 0, 0
    for j, e in enumerate(entries):
        if e.get("k") in _STARTS_SEGMENT:
            if seg == i:
                return entries[start:j]
            seg, start = seg + 1, j
    return entries[start:] if seg == i else []


def current_segment(entries: list[dict]) -> tuple[int, list[dict]]:
    """The index of the current (last) segment and its entries."""
    n = sum(1 for e in entries if e.get("k") in _STARTS_SEGMENT)
    return n, segment(entries, n)


# --------------------------------------------------------------------------------------------- dataset
def _dedup_sorted(recs: list) -> list:
    recs = sorted(recs, key=lambda r: r.stamp_s)  # stable: of equal stamps the first arrival is kept
    out = []
    for r in recs:
        if out and r.stamp_s <= out[-1].stamp_s:
            continue
        out.append(r)
    return out


def materialise(folder: Path, entries: list[dict], setup: dict, datum: dict | None, config_yaml: str | None,
                name: str) -> Path:
    """Write the dataset of ``entries`` (one segment) into ``folder``: ``dataset.yaml`` and a CSV per sensor
    of the setup (each written atomically); the log and the rest of the folder are left alone."""
    from fusion.fileio.atomic import write_text_atomic
    from fusion.tools.dataset import META_FILE, DatasetMeta, DatumMeta, ImuNoise, Sensor, dump_meta, stream_table

    by: dict[str, list] = {k: [] for k in ("imu", "gnss", "wheel", "vo_position", "vo", "vo_start", "orientation",
                                           "body_velocity")}
    for e in entries:
        if e.get("k") == "f":
            for a in e["r"]:
                by[a[0]].append(unpack_record(a))
    sensors, streams = [], {}
    imu = _dedup_sorted(by["imu"])
    noise = setup.get("imu_noise")
    s = Sensor(id=setup.get("imu_id") or "imu0", kind="imu", file="imu.csv",
               noise=ImuNoise(**noise) if noise else None)
    sensors.append(s)
    streams[s.id] = ImuStream(np.array([r.stamp_s for r in imu]), np.array([r.accel_mps2 for r in imu]).reshape(-1, 3),
                              np.array([r.gyro_radps for r in imu]).reshape(-1, 3),
                              np.array([r.temperature_c for r in imu]), sensor_id=s.id)
    if setup.get("gnss_id"):
        g = _dedup_sorted(by["gnss"])
        s = Sensor(id=setup["gnss_id"], kind="gnss", file="gnss.csv",
                   lever_arm_m=tuple(setup.get("gnss_lever_arm_m") or (0.0, 0.0, 0.0)))
        sensors.append(s)
        col = lambda f: np.array([getattr(r, f) for r in g], dtype=float)  # noqa: E731
        streams[s.id] = GnssStream(col("stamp_s"), col("lat_deg"), col("lon_deg"), col("alt_m"),
                                   np.array([int(r.fix_quality) for r in g], dtype=np.int64), col("num_sats"),
                                   col("hdop"), np.array([r.sigma_ned_m for r in g]).reshape(-1, 3),
                                   col("speed_mps"), col("course_rad"), sensor_id=s.id)
    if setup.get("wheel_id"):
        w = _dedup_sorted(by["wheel"])
        s = Sensor(id=setup["wheel_id"], kind="wheel_speed", file="wheel_speed.csv")
        sensors.append(s)
        streams[s.id] = WheelSpeedStream(np.array([r.stamp_s for r in w]), np.array([r.speed_mps for r in w]),
                                         np.array([r.wheels_mps for r in w]).reshape(-1, 4), sensor_id=s.id)
    if setup.get("vo_position_id"):
        v = _dedup_sorted(by["vo_position"])
        s = Sensor(id=setup["vo_position_id"], kind="vo_position", file="vo_position.csv")
        sensors.append(s)
        streams[s.id] = VoPositionStream(np.array([r.stamp_s for r in v]), np.array([r.lat_deg for r in v]),
                                         np.array([r.lon_deg for r in v]), np.array([r.alt_m for r in v]),
                                         np.array([r.sigma_ned_m for r in v]).reshape(-1, 3),
                                         np.array([r.ned_velocity_mps for r in v]).reshape(-1, 3), sensor_id=s.id)
    if setup.get("orientation_id"):
        o = _dedup_sorted(by["orientation"])
        s = Sensor(id=setup["orientation_id"], kind="orientation", file="orientation.csv",
                   heading_reference=setup.get("orientation_heading_reference") or "true",
                   declination_deg=setup.get("orientation_declination_deg") or 0.0)
        sensors.append(s)
        streams[s.id] = OrientationStream(np.array([r.stamp_s for r in o]), np.array([r.ned_q_body for r in o]).reshape(-1, 4),
                                          np.array([r.sigma_rpy_rad for r in o]).reshape(-1, 3), sensor_id=s.id)
    if setup.get("body_velocity_id"):
        b = _dedup_sorted(by["body_velocity"])
        s = Sensor(id=setup["body_velocity_id"], kind="body_velocity", file="body_velocity.csv")
        sensors.append(s)
        streams[s.id] = BodyVelocityStream(np.array([r.stamp_s for r in b]), np.array([r.body_v_mps for r in b]).reshape(-1, 3),
                                           np.array([r.sigma_mps for r in b]).reshape(-1, 3), sensor_id=s.id)
    if setup.get("camera_id"):  # relative VO: vo/vo_measurements.csv, the file fusion vo writes (fusion run finds it)
        from fusion.tools.vo_run import measurements_table

        (folder / VO_DIR).mkdir(exist_ok=True)
        write_text_atomic(folder / VO_DIR / "vo_measurements.csv", measurements_table(_dedup_sorted(by["vo"])))
    meta = DatasetMeta(name=name, description="a fusion serve session, materialised from its log",
                       source="fusion serve", master_clock="gnss",
                       datum=DatumMeta(**datum) if datum else None, sensors=sensors,
                       notes={"log": "log.bin (the durable record; this folder is rebuilt from it)"})
    rec = Recording(streams)
    for sensor in sensors:
        write_text_atomic(folder / sensor.file, stream_table(rec.streams[sensor.id], sensor))
    if config_yaml is not None:
        write_text_atomic(folder / "config.yaml", config_yaml)
    write_text_atomic(folder / META_FILE, dump_meta(meta))
    return folder
