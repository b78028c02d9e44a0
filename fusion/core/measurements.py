"""Typed measurements: immutable records, and a columnar stream per sensor for speed.

Units are SI, times are float seconds on the master clock (after :mod:`fusion.core.sync` applied the
clock offsets), vectors are in the sensor's own frame unless the name says otherwise (``body_``, ``ned_``).
"Not available" is NaN in float fields (an empty cell in the files).

Each stream is a frozen dataclass of read-only numpy arrays with ``stamp_s`` as its first field; iterating
a stream yields its records. Streams are what the readers return and what the estimators consume; records
are for code that handles one measurement at a time (the live/online path, the time-sync merger).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum, StrEnum
from typing import Any, ClassVar, Self

import numpy as np


class FixQuality(IntEnum):
    """GNSS fix quality, numbered as NMEA GGA field 6 so that NMEA logs map one to one."""

    INVALID = 0
    GPS = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    DEAD_RECKONING = 6
    MANUAL = 7
    SIMULATION = 8


# ----------------------------------------------------------------------------------------------- records
@dataclass(frozen=True, slots=True)
class ImuSample:
    stamp_s: float
    accel_mps2: tuple[float, float, float]  # specific force in the IMU frame [m/s^2]
    gyro_radps: tuple[float, float, float]  # angular rate in the IMU frame [rad/s]
    temperature_c: float = float("nan")  # [deg C]
    sensor_id: str = "imu0"


@dataclass(frozen=True, slots=True)
class GnssFix:
    stamp_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # WGS-84 ellipsoidal height [m]
    fix_quality: FixQuality = FixQuality.GPS
    num_sats: float = float("nan")
    hdop: float = float("nan")
    sigma_ned_m: tuple[float, float, float] = (float("nan"),) * 3  # 1-sigma north/east/down [m]
    speed_mps: float = float("nan")  # ground speed [m/s]
    course_rad: float = float("nan")  # course over ground, from north towards east [rad]
    sensor_id: str = "gnss0"


@dataclass(frozen=True, slots=True)
class CameraFrame:
    stamp_s: float
    image_path: str  # relative to the dataset folder
    camera_id: str = "cam0"


@dataclass(frozen=True, slots=True)
class WheelSpeed:
    stamp_s: float
    speed_mps: float  # vehicle longitudinal speed [m/s], negative when reversing
    wheels_mps: tuple[float, float, float, float] = (float("nan"),) * 4  # FL, FR, RL, RR [m/s]
    sensor_id: str = "wheel0"


class VoStatus(StrEnum):
    """What the VO made of a frame (``vo_quality.csv``; a measurement's ``status``)."""

    OK = "ok"
    TRACKING = "tracking"
    FIRST = "first"
    STANDSTILL = "standstill"
    PURE_ROTATION = "pure_rotation"
    TOO_FEW_TRACKS = "too_few_tracks"
    TOO_FEW_INLIERS = "too_few_inliers"
    IMPLAUSIBLE_MOTION = "implausible_motion"
    SCALE_CARRIED = "scale_carried"
    BLANK = "blank"
    REPEATED_FRAME = "repeated_frame"
    WRONG_SIZE = "wrong_size"
    UNREADABLE = "unreadable"


@dataclass(frozen=True, slots=True)
class VoMeasurement:
    """Relative camera motion between two frames, from monocular VO.

    ``c0_q_c1`` rotates camera-1 coordinates into camera-0 coordinates; ``c0_t_c1`` is the camera-1 origin in
    camera 0, at the VO's arbitrary scale (``unit_direction`` True when it is only a direction).
    ``covariance`` is 6x6, rotation [rad] first then translation, in camera-0 axes.
    """

    stamp_from_s: float
    stamp_s: float
    c0_q_c1: tuple[float, float, float, float]
    c0_t_c1: tuple[float, float, float]
    unit_direction: bool = True
    covariance: tuple[float, ...] = ()
    num_tracked: int = 0
    inlier_ratio: float = float("nan")
    parallax_px: float = float("nan")
    status: str = VoStatus.OK  # a VoStatus value (a plain string when read back from a file)
    camera_id: str = "cam0"


def vo_covariance(sigma_rot_rad: float, sigma_dir_rad: float, c0_t_c1) -> tuple[float, ...]:
    """The 6x6 covariance (row-major) that ``vo_measurements.csv`` holds: isotropic rotation ``sigma_rot_rad``
    and a translation ``sigma_dir_rad`` per unit of ``|c0_t_c1|``; ``()`` (none) when ``sigma_rot_rad`` is NaN."""
    if not np.isfinite(sigma_rot_rad):
        return ()
    n = np.linalg.norm(np.asarray(c0_t_c1, dtype=float))
    return tuple(map(float, np.diag([sigma_rot_rad**2] * 3 + [(sigma_dir_rad * n) ** 2] * 3).ravel()))


@dataclass(frozen=True, slots=True)
class VoPosition:
    """An absolute position produced by an external visual odometry (as in the planetary-rover data)."""

    stamp_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    sigma_ned_m: tuple[float, float, float] = (float("nan"),) * 3
    ned_velocity_mps: tuple[float, float, float] = (float("nan"),) * 3
    sensor_id: str = "vo0"


@dataclass(frozen=True, slots=True)
class VoStart:
    """The frame a VO's next relative measurement starts from, when it does not start where the previous
    one ended (the VO's first frame, or its first after a reset). An estimator that needs its state at that
    time (the EKF's clone, the graph's keyframe) takes it here, before the measurement arrives."""

    stamp_s: float
    camera_id: str = "cam0"


@dataclass(frozen=True, slots=True)
class OrientationSample:
    """An absolute attitude from an IMU/AHRS (``sensor_msgs/Imu.orientation``), already in the body frame:
    ``ned_q_body`` (w, x, y, z) rotates body (FRD) coordinates into the local level frame (north, east, down
    with the heading reference the sensor declares: true, or magnetic before the declination is applied).
    ``sigma_rpy_rad``: 1-sigma roll, pitch, yaw [rad], NaN when the source gives none."""

    stamp_s: float
    ned_q_body: tuple[float, float, float, float]
    sigma_rpy_rad: tuple[float, float, float] = (float("nan"),) * 3
    sensor_id: str = "ahrs0"


@dataclass(frozen=True, slots=True)
class BodyVelocity:
    """Velocity of the body origin in body axes (FRD) from wheel odometry (``nav_msgs/Odometry.twist``)
    [m/s]; ``sigma_mps`` its 1-sigma per axis, NaN when the source gives none."""

    stamp_s: float
    body_v_mps: tuple[float, float, float]
    sigma_mps: tuple[float, float, float] = (float("nan"),) * 3
    sensor_id: str = "odom0"
    # the odometry's pose (``nav_msgs/Odometry.pose``) in its own ``odom`` frame, NED-ified (origin and yaw
    # arbitrary): position [m] and ``odom_R_body`` (w, x, y, z); NaN when the source gives none
    odom_p_m: tuple[float, float, float] = (float("nan"),) * 3
    odom_q_wxyz: tuple[float, float, float, float] = (float("nan"),) * 4


# The one ordering rule for records with equal timestamps (docs/architecture.md): measurements first, GNSS
# before wheel speed before VO positions before VO (an update before a new chain's start), the IMU sample last,
# so every measurement stamped t is applied at t before the IMU sample stamped t starts the next interval.
RECORD_RANK: dict[type, int] = {GnssFix: 0, WheelSpeed: 1, VoPosition: 2, VoMeasurement: 3, VoStart: 4,
                                CameraFrame: 5, OrientationSample: 6, BodyVelocity: 7, ImuSample: 9}


def record_rank(record: Any) -> int:
    """The tie rank of a record at equal timestamps (:data:`RECORD_RANK`)."""
    return RECORD_RANK.get(type(record), 8)


# ----------------------------------------------------------------------------------------------- streams
def _freeze(a: Any) -> Any:
    if isinstance(a, np.ndarray):
        a = np.ascontiguousarray(a)
        a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Stream:
    """Base of the columnar streams: equal-length arrays, ``stamp_s`` strictly increasing."""

    stamp_s: np.ndarray
    record: ClassVar[type]
    kind: ClassVar[str]

    def __post_init__(self) -> None:
        n = len(self.stamp_s)
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                if len(v) != n:
                    raise ValueError(f"{type(self).__name__}.{f.name} has {len(v)} rows, stamp_s has {n}")
                object.__setattr__(self, f.name, _freeze(v))

    def __len__(self) -> int:
        return len(self.stamp_s)

    def _row(self, i: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                x = v[i]
                out[f.name] = tuple(float(e) for e in x) if np.ndim(x) else (x.item() if hasattr(x, "item") else x)
            else:
                out[f.name] = v
        return out

    def __iter__(self) -> Iterator[Any]:
        for i in range(len(self)):
            yield self.at(i)

    def at(self, i: int) -> Any:
        return self.record(**self._row(i))

    def records(self) -> Iterator[Any]:
        """Every row as its record, in order; the same records as ``iter(stream)``, built column-wise
        (about 1 us a record instead of ~10)."""
        cols, names = [], []
        for f in fields(self):
            if f.name in ("record", "kind"):
                continue
            v = getattr(self, f.name)
            names.append(f.name)
            if isinstance(v, np.ndarray):
                cols.append([tuple(r) for r in v.tolist()] if v.ndim == 2 else v.tolist())
            else:
                cols.append([v] * len(self))
        if type(self)._make_record is Stream._make_record \
                and names == [f.name for f in fields(self.record)][:len(names)]:
            make_row = self.record  # the columns in the record's own field order: built by position
            for row in zip(*cols):
                yield make_row(*row)
            return
        make = self._make_record
        for row in zip(*cols):
            yield make(dict(zip(names, row)))

    def _make_record(self, row: dict[str, Any]) -> Any:
        return self.record(**row)

    def select(self, mask_or_index: np.ndarray) -> Self:
        """A new stream with the selected rows (boolean mask or integer index)."""
        kw = {f.name: (getattr(self, f.name)[mask_or_index] if isinstance(getattr(self, f.name), np.ndarray)
                       else getattr(self, f.name)) for f in fields(self)}
        return type(self)(**kw)

    def between(self, t0: float, t1: float) -> Self:
        return self.select((self.stamp_s >= t0) & (self.stamp_s <= t1))

    def shifted(self, offset_s: float) -> Self:
        """Times moved by ``offset_s`` (``t_master = t_sensor + offset``)."""
        return replace(self, stamp_s=self.stamp_s + offset_s)

    @property
    def duration_s(self) -> float:
        return float(self.stamp_s[-1] - self.stamp_s[0]) if len(self) > 1 else 0.0

    @property
    def rate_hz(self) -> float:
        """Median sample rate [Hz] (robust to gaps)."""
        if len(self) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.stamp_s)))


@dataclass(frozen=True)
class ImuStream(Stream):
    accel_mps2: np.ndarray  # (N, 3)
    gyro_radps: np.ndarray  # (N, 3)
    temperature_c: np.ndarray = None  # (N,) NaN when absent
    sensor_id: str = "imu0"
    record: ClassVar[type] = ImuSample
    kind: ClassVar[str] = "imu"

    def __post_init__(self) -> None:
        if self.temperature_c is None:
            object.__setattr__(self, "temperature_c", np.full(len(self.stamp_s), np.nan))
        super().__post_init__()


@dataclass(frozen=True)
class GnssStream(Stream):
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    fix_quality: np.ndarray = None  # (N,) int, FixQuality values
    num_sats: np.ndarray = None
    hdop: np.ndarray = None
    sigma_ned_m: np.ndarray = None  # (N, 3)
    speed_mps: np.ndarray = None
    course_rad: np.ndarray = None
    sensor_id: str = "gnss0"
    record: ClassVar[type] = GnssFix
    kind: ClassVar[str] = "gnss"

    def __post_init__(self) -> None:
        n = len(self.stamp_s)
        defaults = {"fix_quality": np.full(n, int(FixQuality.GPS), dtype=np.int64), "num_sats": np.full(n, np.nan),
                    "hdop": np.full(n, np.nan), "sigma_ned_m": np.full((n, 3), np.nan),
                    "speed_mps": np.full(n, np.nan), "course_rad": np.full(n, np.nan)}
        for name, value in defaults.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        object.__setattr__(self, "fix_quality", np.asarray(self.fix_quality).astype(np.int64))
        super().__post_init__()

    def at(self, i: int) -> GnssFix:
        return self._make_record(self._row(i))

    def _make_record(self, row: dict[str, Any]) -> GnssFix:
        row["fix_quality"] = FixQuality(int(row["fix_quality"]))
        return GnssFix(**row)

    @property
    def valid(self) -> np.ndarray:
        """Rows with a usable fix (quality not INVALID)."""
        return self.fix_quality != FixQuality.INVALID


@dataclass(frozen=True)
class CameraStream(Stream):
    image_path: np.ndarray  # (N,) str, relative to the dataset folder
    camera_id: str = "cam0"
    record: ClassVar[type] = CameraFrame
    kind: ClassVar[str] = "camera"

    def at(self, i: int) -> CameraFrame:
        return CameraFrame(float(self.stamp_s[i]), str(self.image_path[i]), self.camera_id)

    def _make_record(self, row: dict[str, Any]) -> CameraFrame:
        return CameraFrame(float(row["stamp_s"]), str(row["image_path"]), row["camera_id"])


@dataclass(frozen=True)
class WheelSpeedStream(Stream):
    speed_mps: np.ndarray
    wheels_mps: np.ndarray = None  # (N, 4) FL, FR, RL, RR; NaN when absent
    sensor_id: str = "wheel0"
    record: ClassVar[type] = WheelSpeed
    kind: ClassVar[str] = "wheel_speed"

    def __post_init__(self) -> None:
        if self.wheels_mps is None:
            object.__setattr__(self, "wheels_mps", np.full((len(self.stamp_s), 4), np.nan))
        super().__post_init__()


@dataclass(frozen=True)
class VoPositionStream(Stream):
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    sigma_ned_m: np.ndarray = None
    ned_velocity_mps: np.ndarray = None
    sensor_id: str = "vo0"
    record: ClassVar[type] = VoPosition
    kind: ClassVar[str] = "vo_position"

    def __post_init__(self) -> None:
        n = len(self.stamp_s)
        for name in ("sigma_ned_m", "ned_velocity_mps"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full((n, 3), np.nan))
        super().__post_init__()


@dataclass(frozen=True)
class OrientationStream(Stream):
    ned_q_body: np.ndarray  # (N, 4) wxyz
    sigma_rpy_rad: np.ndarray = None  # (N, 3) NaN when absent
    sensor_id: str = "ahrs0"
    record: ClassVar[type] = OrientationSample
    kind: ClassVar[str] = "orientation"

    def __post_init__(self) -> None:
        if self.sigma_rpy_rad is None:
            object.__setattr__(self, "sigma_rpy_rad", np.full((len(self.stamp_s), 3), np.nan))
        super().__post_init__()


@dataclass(frozen=True)
class BodyVelocityStream(Stream):
    body_v_mps: np.ndarray  # (N, 3) FRD
    sigma_mps: np.ndarray = None  # (N, 3) NaN when absent
    sensor_id: str = "odom0"
    odom_p_m: np.ndarray = None  # (N, 3) the odometry's pose in its odom frame (NED-ified), NaN when absent
    odom_q_wxyz: np.ndarray = None  # (N, 4) odom_R_body (FRD), NaN when absent
    record: ClassVar[type] = BodyVelocity
    kind: ClassVar[str] = "body_velocity"

    def __post_init__(self) -> None:
        for name, w in (("sigma_mps", 3), ("odom_p_m", 3), ("odom_q_wxyz", 4)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full((len(self.stamp_s), w), np.nan))
        super().__post_init__()


@dataclass(frozen=True)
class GroundTruth(Stream):
    """Reference trajectory of the body origin in NED: ``ned_p_body`` [m], ``ned_q_body`` (w, x, y, z)."""

    ned_p_body: np.ndarray  # (N, 3)
    ned_q_body: np.ndarray  # (N, 4) wxyz, rotates body to NED
    ned_v_body: np.ndarray = None  # (N, 3) [m/s], NaN when absent
    record: ClassVar[type] = dict
    kind: ClassVar[str] = "ground_truth"

    def __post_init__(self) -> None:
        if self.ned_v_body is None:
            object.__setattr__(self, "ned_v_body", np.full((len(self.stamp_s), 3), np.nan))
        super().__post_init__()

    def at(self, i: int) -> dict[str, Any]:
        return self._row(i)


STREAM_TYPES: dict[str, type[Stream]] = {
    cls.kind: cls for cls in (ImuStream, GnssStream, CameraStream, WheelSpeedStream, VoPositionStream,
                              OrientationStream, BodyVelocityStream)
}


@dataclass(frozen=True)
class Recording:
    """All streams of one dataset on the master clock, keyed by sensor id, plus optional ground truth."""

    streams: dict[str, Stream] = field(default_factory=dict)
    ground_truth: GroundTruth | None = None

    def of_kind(self, kind: str) -> list[Stream]:
        return [s for s in self.streams.values() if s.kind == kind]

    def first(self, kind: str) -> Stream | None:
        found = self.of_kind(kind)
        return found[0] if found else None

    @property
    def time_span_s(self) -> tuple[float, float]:
        starts = [float(s.stamp_s[0]) for s in self.streams.values() if len(s)]
        ends = [float(s.stamp_s[-1]) for s in self.streams.values() if len(s)]
        return (min(starts), max(ends)) if starts else (float("nan"), float("nan"))
