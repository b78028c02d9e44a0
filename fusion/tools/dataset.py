"""The dataset folder format: reader, writer and validation. Specification: ``docs/dataset-format.md``.

A dataset is a folder with ``dataset.yaml`` (metadata) and one CSV file per sensor stream, plus optional
ground truth (``ground_truth.csv`` and the same poses as ``ground_truth.tum``). Files hold times on each
sensor's own clock; the reader applies ``clock_offset_s`` so that every stream it returns is on the master
clock (``t_master = t_sensor + clock_offset_s``).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path, PurePosixPath
from typing import Annotated

import numpy as np
import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from fusion.config import ValidationConfig
from fusion.core.measurements import (
    BodyVelocityStream,
    CameraStream,
    GnssStream,
    GroundTruth,
    ImuStream,
    OrientationStream,
    Recording,
    Stream,
    VoPositionStream,
    WheelSpeedStream,
)
from fusion.errors import DataError, Issue
from fusion.fileio.atomic import atomic_directory, write_text_atomic
from fusion.fileio.yamlfile import safe_load, yaml_error_line
from fusion.tools.table import Column, format_table, read_table, text_line_of
from fusion.tools.tum import format_tum
from fusion.units import AccelUnit, GyroUnit  # noqa: F401  (re-exported: dataset.AccelUnit)

FORMAT_ID = "fusion-dataset/1"
META_FILE = "dataset.yaml"


# ------------------------------------------------------------------------------------------ metadata model
class _Meta(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Transform(_Meta):
    """``body_T_sensor``: the sensor frame's pose in the body frame (FRD)."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _unit(self):
        n = float(np.linalg.norm(self.quat_wxyz))
        if abs(n - 1.0) > 1e-6:
            raise ValueError(f"quat_wxyz must have norm 1, has {n:.9f}")
        return self


class SensorKind(StrEnum):
    IMU = "imu"
    GNSS = "gnss"
    CAMERA = "camera"
    WHEEL_SPEED = "wheel_speed"
    VO_POSITION = "vo_position"
    ORIENTATION = "orientation"
    BODY_VELOCITY = "body_velocity"


class HeadingReference(StrEnum):
    """What an orientation sensor's yaw is measured from: true north, or magnetic north (then
    ``declination_deg`` turns it into true: ``yaw_true = yaw_magnetic + declination``)."""

    TRUE = "true"
    MAGNETIC = "magnetic"


class ImuNoise(_Meta):
    """Kalibr ``imu.yaml`` names and units (continuous-time densities)."""

    accelerometer_noise_density: float = Field(gt=0, description="[m/s^2/sqrt(Hz)]")
    accelerometer_random_walk: float = Field(gt=0, description="[m/s^3/sqrt(Hz)]")
    gyroscope_noise_density: float = Field(gt=0, description="[rad/s/sqrt(Hz)]")
    gyroscope_random_walk: float = Field(gt=0, description="[rad/s^2/sqrt(Hz)]")


def _inside_dataset(rel: str | None) -> str | None:
    """A path relative to the dataset folder that stays inside it (no absolute path, no ``..`` out of it)."""
    if rel is None:
        return rel
    p = PurePosixPath(rel.replace("\\", "/"))
    if p.is_absolute() or rel.startswith("~") or (len(rel) > 1 and rel[1] == ":"):
        raise ValueError(f"'{rel}' must be a path relative to the dataset folder")
    depth = 0
    for part in p.parts:
        depth += -1 if part == ".." else (0 if part == "." else 1)
        if depth < 0:
            raise ValueError(f"'{rel}' points outside the dataset folder (a dataset is one self-contained folder)")
    return rel


_InsidePath = Annotated[str, AfterValidator(_inside_dataset)]


class Sensor(_Meta):
    id: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    kind: SensorKind
    file: _InsidePath
    clock_offset_s: float = 0.0
    body_T_sensor: Transform = Transform()
    description: str = ""
    # imu
    accel_unit: AccelUnit = AccelUnit.MPS2
    gyro_unit: GyroUnit = GyroUnit.RADPS
    noise: ImuNoise | None = None
    # gnss: antenna phase centre in the body frame [m]
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # orientation: the yaw's reference, and the magnetic declination (east positive) [deg]
    heading_reference: HeadingReference = HeadingReference.TRUE
    declination_deg: float = 0.0
    # camera
    calibration: _InsidePath | None = None
    image_dir: _InsidePath | None = None

    @model_validator(mode="after")
    def _kind_fields(self):
        if self.kind == SensorKind.CAMERA and not self.calibration:
            raise ValueError("a camera needs 'calibration' (an OpenCV FileStorage YAML, see docs)")
        return self


class DatumMeta(_Meta):
    lat_deg: float = Field(ge=-90, le=90)
    lon_deg: float = Field(ge=-180, le=360)
    alt_m: float = 0.0


class GroundTruthMeta(_Meta):
    file: _InsidePath = "ground_truth.csv"
    tum: _InsidePath = "ground_truth.tum"
    description: str = ""


class Label(_Meta):
    """A labelled time interval (GNSS outage, fault, ...) on the master clock."""

    kind: str
    t0_s: float
    t1_s: float
    note: str = ""

    @model_validator(mode="after")
    def _order(self):
        if not self.t1_s >= self.t0_s:
            raise ValueError(f"t1_s ({self.t1_s:g}) is before t0_s ({self.t0_s:g})")
        return self


class DatasetMeta(_Meta):
    format: str = FORMAT_ID
    name: str
    description: str = ""
    source: str = ""
    licence: str = ""
    master_clock: str = "gnss"
    datum: DatumMeta | None = None
    sensors: list[Sensor]
    ground_truth: GroundTruthMeta | None = None
    labels: list[Label] = []
    notes: dict[str, str] = {}

    @model_validator(mode="after")
    def _check(self):
        if self.format != FORMAT_ID:
            raise ValueError(f"format must be '{FORMAT_ID}', found '{self.format}'")
        if not self.sensors:
            raise ValueError("sensors is empty: a dataset needs at least one sensor stream")
        ids = [s.id for s in self.sensors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"sensor ids must be unique: {ids}")
        files = [s.file for s in self.sensors]
        if len(set(files)) != len(files):
            raise ValueError(f"sensor files must be distinct: {files}")
        if not any(self.master_clock in (s.id, s.kind.value) for s in self.sensors):
            raise ValueError(f"master_clock '{self.master_clock}' names no sensor (give a sensor id: "
                             f"{', '.join(ids)}, or a kind: {', '.join(sorted({s.kind.value for s in self.sensors}))})")
        return self

    def master_sensor(self) -> Sensor:
        """The sensor whose clock is the master: the one with that id, else the first of that kind."""
        return next((s for s in self.sensors if s.id == self.master_clock), None) or next(
            s for s in self.sensors if s.kind.value == self.master_clock)


# --------------------------------------------------------------------------------------------- schemas
def schema(kind: SensorKind | str, limits: ValidationConfig, sensor: Sensor | None = None) -> list[Column]:
    """Column declarations of a stream file; bounds come from ``limits`` (in the file's units)."""
    kind = SensorKind(kind) if kind != "ground_truth" else kind
    t = Column("t", unit="s", doc="time on the sensor's clock")
    if kind == SensorKind.IMU:
        a_scale = sensor.accel_unit.si if sensor else 1.0
        g_scale = sensor.gyro_unit.si if sensor else 1.0
        amax, gmax = limits.max_abs_accel_mps2 / a_scale, limits.max_abs_gyro_radps / g_scale
        return [t, *[Column(f"a{ax}", lo=-amax, hi=amax, unit=sensor.accel_unit if sensor else "m/s^2",
                            doc=f"specific force along IMU {ax}") for ax in "xyz"],
                *[Column(f"g{ax}", lo=-gmax, hi=gmax, unit=sensor.gyro_unit if sensor else "rad/s",
                         doc=f"angular rate about IMU {ax}") for ax in "xyz"],
                Column("temp_c", present=False, nullable=True, lo=-80, hi=150, unit="deg C", doc="IMU temperature")]
    if kind in (SensorKind.GNSS, SensorKind.VO_POSITION):
        cols = [t, Column("lat_deg", lo=-90, hi=90, unit="deg"), Column("lon_deg", lo=-180, hi=360, unit="deg"),
                Column("alt_m", lo=limits.min_alt_m, hi=limits.max_alt_m, unit="m", doc="ellipsoidal height"),
                *[Column(f"sigma_{ax}_m", present=False, nullable=True, lo=0, unit="m", doc=f"1-sigma {ax} error")
                  for ax in "ned"]]
        if kind == SensorKind.GNSS:
            cols += [Column("fix_quality", kind="int", present=False, lo=0, hi=8, doc="NMEA GGA quality (1 if absent)"),
                     Column("num_sats", kind="int", present=False, nullable=True, lo=0, hi=255),
                     Column("hdop", present=False, nullable=True, lo=0, hi=99.99),
                     Column("speed_mps", present=False, nullable=True, lo=0, hi=limits.max_abs_speed_mps, unit="m/s"),
                     Column("course_deg", present=False, nullable=True, lo=0, hi=360, unit="deg")]
        else:
            vmax = limits.max_abs_speed_mps
            cols += [Column(f"v{ax}_mps", present=False, nullable=True, lo=-vmax, hi=vmax, unit="m/s") for ax in "ned"]
        return cols
    if kind == SensorKind.CAMERA:
        return [t, Column("image", kind="str", doc="image path relative to the dataset folder")]
    if kind == SensorKind.WHEEL_SPEED:
        vmax = limits.max_abs_speed_mps
        return [t, Column("speed_mps", lo=-vmax, hi=vmax, unit="m/s"),
                *[Column(f"{w}_mps", present=False, nullable=True, lo=-vmax, hi=vmax, unit="m/s")
                  for w in ("fl", "fr", "rl", "rr")]]
    if kind == SensorKind.ORIENTATION:
        return [t, *[Column(f"q{c}", lo=-1.000001, hi=1.000001, doc="ned_q_body (body FRD to local level NED)")
                     for c in "wxyz"],
                *[Column(f"sigma_{a}_rad", present=False, nullable=True, lo=0, hi=7, unit="rad", doc=f"1-sigma {a}")
                  for a in ("roll", "pitch", "yaw")]]
    if kind == SensorKind.BODY_VELOCITY:
        vmax = limits.max_abs_speed_mps
        return [t, *[Column(f"v{ax}_mps", lo=-vmax, hi=vmax, unit="m/s", doc=f"body velocity along {ax} (FRD)")
                     for ax in "xyz"],
                *[Column(f"sigma_v{ax}_mps", present=False, nullable=True, lo=0, hi=vmax, unit="m/s")
                  for ax in "xyz"],
                *[Column(f"odom_p{ax}_m", present=False, nullable=True, lo=-1e7, hi=1e7, unit="m",
                         doc=f"odometry pose {ax} in its odom frame (NED-ified)") for ax in "ned"],
                *[Column(f"odom_q{c}", present=False, nullable=True, lo=-1.0001, hi=1.0001,
                         doc="odometry pose odom_R_body (FRD), quaternion") for c in "wxyz"]]
    if kind == "ground_truth":
        vmax = limits.max_abs_speed_mps
        return [t, *[Column(f"{ax}_m", unit="m") for ax in ("north", "east", "down")],
                *[Column(f"q{c}", lo=-1.000001, hi=1.000001) for c in "wxyz"],
                *[Column(f"v{ax}_mps", present=False, nullable=True, lo=-vmax, hi=vmax, unit="m/s") for ax in "ned"]]
    raise ValueError(kind)


# ---------------------------------------------------------------------------------------------- dataset
@dataclass
class Dataset:
    """A dataset in memory: metadata, streams on the master clock, optional ground truth."""

    meta: DatasetMeta
    recording: Recording
    root: Path | None = None
    files: dict[str, Path] = field(default_factory=dict)  # extra files to copy on write (dest rel -> src)
    texts: dict[str, str] = field(default_factory=dict)  # extra text files to write (dest rel -> content)
    # files produced while writing (rendered images): each is called with the folder being written
    producers: list[Callable[[Path], None]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # the plausibility checks' warnings at load

    def records(self, vo=(), ablation=None):
        """Every record (:mod:`fusion.core.measurements`) in arrival order, on the master clock; ``vo``: camera
        VO measurements to interleave (with their chain starts), ``ablation``: what to leave out."""
        from fusion.estimation.inputs import Ablation
        from fusion.tools.pipeline import dataset_records

        return dataset_records(self, vo, ablation or Ablation())

    def sensor(self, sensor_id: str) -> Sensor:
        return next(s for s in self.meta.sensors if s.id == sensor_id)


def _load_meta(root: Path) -> DatasetMeta:
    path = root / META_FILE
    if not root.is_dir():
        raise DataError.at(root, None, None, "dataset folder not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError.at(path, None, None, "metadata file not found (is this a dataset folder?)") from None
    except IsADirectoryError:
        raise DataError.at(path, None, None, "is a folder, expected the YAML metadata file") from None
    except UnicodeDecodeError as exc:
        raise DataError.at(path, text_line_of(path, exc.start), None,
                           f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x}); binary file or another encoding "
                           "(save it as UTF-8)") from None
    try:
        raw = safe_load(text)
    except yaml.YAMLError as exc:
        what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise DataError.at(path, yaml_error_line(exc), None, f"not valid YAML: {what}") from None
    if not isinstance(raw, dict):
        raise DataError.at(path, None, None, "expected a mapping at the top level")
    try:
        return DatasetMeta.model_validate(raw)
    except ValidationError as exc:
        issues = []
        for e in exc.errors():
            loc = e["loc"] or _field_named_in(e["msg"])
            issues.append(Issue(str(path), _yaml_line(text, loc), ".".join(map(str, loc)) or None,
                                "unknown key" if e["type"] == "extra_forbidden" else e["msg"].removeprefix("Value error, ")))
        raise DataError(issues) from None


def _field_named_in(msg: str) -> tuple:
    """A model-level check names its top-level key first ("Value error, master_clock 'x' ..."): that key."""
    word = msg.removeprefix("Value error, ").split(" ", 1)[0]
    return (word,) if word in DatasetMeta.model_fields else ()


def _yaml_line(text: str, loc: tuple) -> int | None:
    """Best-effort line of a key path in the YAML text (first line naming the last string key)."""
    keys = [k for k in loc if isinstance(k, str)]
    if not keys:
        return None
    for i, line in enumerate(text.splitlines(), start=1):
        if line.strip().lstrip("- ").startswith(f"{keys[-1]}:"):
            return i
    return None


def read_dataset(root: str | Path, limits: ValidationConfig | None = None) -> Dataset:
    """Read and validate a dataset folder; raises :class:`DataError` with every problem found."""
    root = Path(root)
    limits = limits or ValidationConfig()
    meta = _load_meta(root)
    issues: list[Issue] = []
    streams: dict[str, Stream] = {}
    for sensor in meta.sensors:
        try:
            streams[sensor.id] = _read_stream(root, sensor, limits)
        except DataError as exc:
            issues.extend(exc.issues)
    gt = None
    if meta.ground_truth is not None:
        try:
            gt = _read_ground_truth(root / meta.ground_truth.file, limits)
        except DataError as exc:
            issues.extend(exc.issues)
    if not issues:
        issues = _check_clocks(root, meta, streams, gt)
    warnings: list[str] = []
    if not issues and limits.plausibility:
        from fusion.tools.plausibility import check_plausibility

        issues, warnings = check_plausibility(root, meta, streams)
    if issues:
        raise DataError(issues)
    return Dataset(meta, Recording(streams, gt), root, warnings=warnings)


# Longest plausible median sample interval per kind [s]: beyond it the times are not seconds.
_MAX_INTERVAL_S = {SensorKind.IMU: 0.5, SensorKind.GNSS: 120.0, SensorKind.CAMERA: 30.0,
                   SensorKind.WHEEL_SPEED: 2.0, SensorKind.VO_POSITION: 120.0, "ground_truth": 120.0,
                   SensorKind.ORIENTATION: 2.0, SensorKind.BODY_VELOCITY: 2.0}
_MAX_STAMP_S = 1e11  # seconds since 1970 reach 1e11 in the year 5138: larger times are ms or ns


def _time_unit_issue(path: Path, t_file: np.ndarray, kind) -> Issue | None:
    """Times that look like milliseconds or nanoseconds instead of seconds, named so."""
    if not len(t_file):
        return None
    big = float(np.max(np.abs(t_file)))
    if big > _MAX_STAMP_S:
        unit = "nanoseconds" if big > 1e16 else "microseconds" if big > 1e14 else "milliseconds"
        return Issue(str(path), 2, "t", f"time {big:.6g} is not seconds (it would be after the year 5000): it looks "
                                        f"like {unit}; t must be in seconds")
    if len(t_file) > 2:
        dt = float(np.median(np.diff(t_file)))
        if dt > _MAX_INTERVAL_S[kind]:
            name = kind.value if isinstance(kind, SensorKind) else kind
            return Issue(str(path), 3, "t", f"median sample interval {dt:.6g} s ({1 / dt:.3g} Hz) is implausible for "
                                            f"{name}: are the times in milliseconds or nanoseconds? t must be in seconds")
    return None


def _check_clocks(root: Path, meta: DatasetMeta, streams: dict[str, Stream], gt: GroundTruth | None) -> list[Issue]:
    """Times in seconds, and every stream overlapping the master clock's span once offsets are applied."""
    issues = []
    for s in meta.sensors:
        st = streams[s.id]
        bad = _time_unit_issue(root / s.file, st.stamp_s - s.clock_offset_s, s.kind)
        if bad is not None:
            issues.append(bad)
    if gt is not None and meta.ground_truth is not None:
        bad = _time_unit_issue(root / meta.ground_truth.file, gt.stamp_s, "ground_truth")
        if bad is not None:
            issues.append(bad)
    if issues:
        return issues
    master = meta.master_sensor()
    tm = streams[master.id].stamp_s
    m0, m1 = float(tm[0]), float(tm[-1])
    slack = max(60.0, 0.5 * (m1 - m0))
    for k, s in enumerate(meta.sensors):
        t = streams[s.id].stamp_s
        if s.id == master.id or (t[-1] >= m0 - slack and t[0] <= m1 + slack):
            continue
        issues.append(Issue(str(root / META_FILE), _sensor_key_line(root, k, "clock_offset_s"),
                            f"sensors.{s.id}.clock_offset_s",
                            f"clock_offset_s {s.clock_offset_s:g} s puts {s.id} at {t[0]:.10g} .. {t[-1]:.10g} s on the "
                            f"master clock, which does not overlap {master.id}'s {m0:.10g} .. {m1:.10g} s "
                            "(t_master = t_file + clock_offset_s)"))
    return issues


def _sensor_key_line(root: Path, index: int, key: str) -> int | None:
    """Line of ``key`` in the ``index``-th sensor entry of dataset.yaml (best effort)."""
    try:
        lines = (root / META_FILE).read_text(encoding="utf-8-sig").splitlines()
    except (OSError, ValueError):
        return None
    k = -1
    for i, line in enumerate(lines, start=1):
        if line.startswith("- id:") or line.startswith("  - id:"):
            k += 1
        if k == index and line.strip().lstrip("- ").startswith(f"{key}:"):
            return i
    return None


def imu_stream(tab, sensor: Sensor, t: np.ndarray) -> ImuStream:
    """The IMU stream of a parsed IMU table (columns of :func:`schema`), converted to SI."""
    a = np.column_stack([tab[f"a{c}"] for c in "xyz"]) * sensor.accel_unit.si
    g = np.column_stack([tab[f"g{c}"] for c in "xyz"]) * sensor.gyro_unit.si
    return ImuStream(t, a, g, tab["temp_c"], sensor_id=sensor.id)


def _read_stream(root: Path, sensor: Sensor, limits: ValidationConfig) -> Stream:
    path = root / sensor.file
    tab = read_table(path, schema(sensor.kind, limits, sensor), max_issues=limits.max_issues)
    if not len(tab):
        raise DataError.at(path, 2, None, f"no samples: the {sensor.kind.value} file has a header and no data rows")
    t = tab["t"] + sensor.clock_offset_s
    if sensor.kind == SensorKind.IMU:
        return imu_stream(tab, sensor, t)
    if sensor.kind == SensorKind.GNSS:
        fq = np.where(np.isfinite(tab["fix_quality"]), tab["fix_quality"], 1).astype(np.int64)
        return GnssStream(t, tab["lat_deg"], tab["lon_deg"], tab["alt_m"], fq, tab["num_sats"], tab["hdop"],
                          np.column_stack([tab[f"sigma_{c}_m"] for c in "ned"]), tab["speed_mps"],
                          np.radians(tab["course_deg"]), sensor_id=sensor.id)
    if sensor.kind == SensorKind.VO_POSITION:
        return VoPositionStream(t, tab["lat_deg"], tab["lon_deg"], tab["alt_m"],
                                np.column_stack([tab[f"sigma_{c}_m"] for c in "ned"]),
                                np.column_stack([tab[f"v{c}_mps"] for c in "ned"]), sensor_id=sensor.id)
    if sensor.kind == SensorKind.WHEEL_SPEED:
        return WheelSpeedStream(t, tab["speed_mps"], np.column_stack([tab[f"{w}_mps"] for w in ("fl", "fr", "rl", "rr")]),
                                sensor_id=sensor.id)
    if sensor.kind == SensorKind.ORIENTATION:
        q = np.column_stack([tab[f"q{c}"] for c in "wxyz"])
        norm = np.linalg.norm(q, axis=1)
        bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
        if len(bad):
            raise DataError([Issue(str(path), i + 2, "qw", f"quaternion norm {norm[i]:.6f} is not 1") for i in bad[:5]])
        return OrientationStream(t, q / norm[:, None],
                                 np.column_stack([tab[f"sigma_{a}_rad"] for a in ("roll", "pitch", "yaw")]),
                                 sensor_id=sensor.id)
    if sensor.kind == SensorKind.BODY_VELOCITY:
        oq = np.column_stack([tab[f"odom_q{c}"] for c in "wxyz"])
        has = np.all(np.isfinite(oq), axis=1)
        norm = np.linalg.norm(oq, axis=1)
        bad = np.flatnonzero(has & (np.abs(norm - 1.0) > 1e-3))
        if len(bad):
            raise DataError([Issue(str(path), i + 2, "odom_qw", f"quaternion norm {norm[i]:.6f} is not 1")
                             for i in bad[:5]])
        return BodyVelocityStream(t, np.column_stack([tab[f"v{c}_mps"] for c in "xyz"]),
                                  np.column_stack([tab[f"sigma_v{c}_mps"] for c in "xyz"]), sensor_id=sensor.id,
                                  odom_p_m=np.column_stack([tab[f"odom_p{c}_m"] for c in "ned"]),
                                  odom_q_wxyz=np.where(has[:, None], oq / np.where(has, norm, 1.0)[:, None], np.nan))
    if sensor.kind == SensorKind.CAMERA:
        issues = []
        calib = root / sensor.calibration
        if not calib.is_file():
            issues.append(Issue(str(root / META_FILE), None, f"sensors.{sensor.id}.calibration",
                                f"calibration file {sensor.calibration} not found"))
        for i, rel in enumerate(tab["image"]):
            try:
                _inside_dataset(rel)
            except ValueError as exc:
                issues.append(Issue(str(path), i + 2, "image", str(exc)))
            else:
                if not (root / rel).is_file():
                    issues.append(Issue(str(path), i + 2, "image", f"image file not found: {rel}"))
            if len(issues) >= limits.max_issues:
                break
        if issues:
            raise DataError(issues)
        return CameraStream(t, np.asarray(tab["image"], dtype=object), camera_id=sensor.id)
    raise AssertionError(sensor.kind)


def _read_ground_truth(path: Path, limits: ValidationConfig) -> GroundTruth:
    tab = read_table(path, schema("ground_truth", limits), max_issues=limits.max_issues)
    if not len(tab):
        raise DataError.at(path, 2, None, "no samples: the ground-truth file has a header and no data rows")
    q = np.column_stack([tab[f"q{c}"] for c in "wxyz"])
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if len(bad):
        raise DataError([Issue(str(path), i + 2, "qw", f"quaternion norm {norm[i]:.6f} is not 1") for i in bad[:5]])
    return GroundTruth(tab["t"], np.column_stack([tab[f"{c}_m"] for c in ("north", "east", "down")]),
                       q / norm[:, None], np.column_stack([tab[f"v{c}_mps"] for c in "ned"]))


# ----------------------------------------------------------------------------------------------- writer
def stream_table(stream: Stream, sensor: Sensor) -> str:
    """CSV text of a stream in the dataset format (times back on the sensor's clock)."""
    t = stream.stamp_s - sensor.clock_offset_s
    if isinstance(stream, ImuStream):
        a = stream.accel_mps2 / sensor.accel_unit.si
        g = stream.gyro_radps / sensor.gyro_unit.si
        cols = {"t": t, "ax": a[:, 0], "ay": a[:, 1], "az": a[:, 2], "gx": g[:, 0], "gy": g[:, 1], "gz": g[:, 2]}
        if np.isfinite(stream.temperature_c).any():
            cols["temp_c"] = stream.temperature_c
        return format_table(cols, list(cols), {"t": ".9f"})
    if isinstance(stream, GnssStream):
        cols = {"t": t, "lat_deg": stream.lat_deg, "lon_deg": stream.lon_deg, "alt_m": stream.alt_m,
                "fix_quality": stream.fix_quality.astype(float), "num_sats": stream.num_sats, "hdop": stream.hdop,
                "sigma_n_m": stream.sigma_ned_m[:, 0], "sigma_e_m": stream.sigma_ned_m[:, 1],
                "sigma_d_m": stream.sigma_ned_m[:, 2], "speed_mps": stream.speed_mps,
                "course_deg": np.degrees(stream.course_rad) % 360.0}
        order = [k for k, v in cols.items() if k in ("t", "lat_deg", "lon_deg", "alt_m", "fix_quality")
                 or np.isfinite(v).any()]
        return format_table(cols, order, {"t": ".9f", "lat_deg": ".10f", "lon_deg": ".10f", "alt_m": ".4f",
                                          "fix_quality": ".0f", "num_sats": ".0f"})
    if isinstance(stream, VoPositionStream):
        cols = {"t": t, "lat_deg": stream.lat_deg, "lon_deg": stream.lon_deg, "alt_m": stream.alt_m,
                **{f"sigma_{c}_m": stream.sigma_ned_m[:, i] for i, c in enumerate("ned")},
                **{f"v{c}_mps": stream.ned_velocity_mps[:, i] for i, c in enumerate("ned")}}
        order = [k for k, v in cols.items() if k in ("t", "lat_deg", "lon_deg", "alt_m") or np.isfinite(v).any()]
        return format_table(cols, order, {"t": ".9f", "lat_deg": ".10f", "lon_deg": ".10f", "alt_m": ".4f"})
    if isinstance(stream, WheelSpeedStream):
        cols = {"t": t, "speed_mps": stream.speed_mps,
                **{f"{w}_mps": stream.wheels_mps[:, i] for i, w in enumerate(("fl", "fr", "rl", "rr"))}}
        order = [k for k, v in cols.items() if k in ("t", "speed_mps") or np.isfinite(v).any()]
        return format_table(cols, order, {"t": ".9f"})
    if isinstance(stream, OrientationStream):
        cols = {"t": t, **{f"q{c}": stream.ned_q_body[:, i] for i, c in enumerate("wxyz")},
                **{f"sigma_{a}_rad": stream.sigma_rpy_rad[:, i] for i, a in enumerate(("roll", "pitch", "yaw"))}}
        order = [k for k, v in cols.items() if not k.startswith("sigma") or np.isfinite(v).any()]
        return format_table(cols, order, {"t": ".9f", **{f"q{c}": ".12f" for c in "wxyz"}})
    if isinstance(stream, BodyVelocityStream):
        cols = {"t": t, **{f"v{c}_mps": stream.body_v_mps[:, i] for i, c in enumerate("xyz")},
                **{f"sigma_v{c}_mps": stream.sigma_mps[:, i] for i, c in enumerate("xyz")},
                **{f"odom_p{c}_m": stream.odom_p_m[:, i] for i, c in enumerate("ned")},
                **{f"odom_q{c}": stream.odom_q_wxyz[:, i] for i, c in enumerate("wxyz")}}
        order = [k for k, v in cols.items() if not k.startswith(("sigma", "odom")) or np.isfinite(v).any()]
        return format_table(cols, order, {"t": ".9f", **{f"odom_q{c}": ".12f" for c in "wxyz"},
                                          **{f"odom_p{c}_m": ".10f" for c in "ned"}})
    if isinstance(stream, CameraStream):
        return format_table({"t": t, "image": stream.image_path}, ["t", "image"], {"t": ".9f", "image": "s"})
    raise TypeError(type(stream))


def ground_truth_table(gt: GroundTruth) -> str:
    cols = {"t": gt.stamp_s, "north_m": gt.ned_p_body[:, 0], "east_m": gt.ned_p_body[:, 1],
            "down_m": gt.ned_p_body[:, 2], **{f"q{c}": gt.ned_q_body[:, i] for i, c in enumerate("wxyz")},
            **{f"v{c}_mps": gt.ned_v_body[:, i] for i, c in enumerate("ned")}}
    order = [k for k, v in cols.items() if not k.startswith("v") or np.isfinite(v).any()]
    return format_table(cols, order, {"t": ".9f", **{f"q{c}": ".9f" for c in "wxyz"}})


def is_legacy_dataset(path: Path) -> bool:
    """A dataset folder written before output markers existed (:data:`fusion.fileio.atomic.MARKER`), which
    ``--force`` may therefore replace: ``dataset.yaml`` declares this format and every entry is what the
    writer makes (``.csv``/``.tum``/``.yaml`` files, a camera's image folder). Anything else (a README, a
    source log) keeps the folder from being replaced."""
    try:
        raw = safe_load((path / META_FILE).read_text(encoding="utf-8-sig"))
    except (OSError, ValueError, yaml.YAMLError):
        return False
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_ID:
        return False
    sensors = [s for s in raw.get("sensors") or [] if isinstance(s, dict)]
    dirs = {str(s.get(k)).split("/")[0] for s in sensors if s.get("kind") == "camera" for k in ("id", "image_dir")}
    for entry in path.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            if entry.name not in dirs:
                return False
        elif not entry.is_file() or entry.suffix not in (".csv", ".tum", ".yaml"):
            return False
    return True


def check_dataset_target(out_dir: str | Path, *, overwrite: bool = False, protect=()) -> None:
    """Raise :class:`FileExistsError` now (before a long conversion) if :func:`write_dataset` would refuse."""
    from fusion.fileio.atomic import check_replaceable

    check_replaceable(out_dir, overwrite, kind="dataset", protect=protect, legacy=is_legacy_dataset)


def write_dataset(dataset: Dataset, out_dir: str | Path, *, overwrite: bool = False, protect=(),
                  check: Callable[[Path], None] | None = None) -> Path:
    """Write atomically: the folder appears complete or not at all.

    ``check`` is called with the complete folder before it is moved into place (``fusion assemble`` reads
    it back with :func:`read_dataset` there): when it raises, nothing is left behind.

    ``overwrite`` replaces an existing folder only when this tool wrote it and it holds none of the inputs
    (``protect``, plus the dataset's own source folder and copied files): see
    :func:`fusion.fileio.atomic.check_replaceable`."""
    out_dir = Path(out_dir)
    meta = dataset.meta
    rec = dataset.recording
    protect = [*protect, *dataset.files.values(), *([dataset.root] if dataset.root is not None else [])]
    with atomic_directory(out_dir, overwrite=overwrite, kind="dataset", protect=protect,
                          legacy=is_legacy_dataset) as tmp:
        for sensor in meta.sensors:
            write_text_atomic(tmp / sensor.file, stream_table(rec.streams[sensor.id], sensor))
        if rec.ground_truth is not None:
            if meta.ground_truth is None:
                meta = meta.model_copy(update={"ground_truth": GroundTruthMeta()})
            gt = rec.ground_truth
            write_text_atomic(tmp / meta.ground_truth.file, ground_truth_table(gt))
            write_text_atomic(tmp / meta.ground_truth.tum, format_tum(gt.stamp_s, gt.ned_p_body, gt.ned_q_body))
        for rel, text in dataset.texts.items():
            write_text_atomic(tmp / rel, text)
        for rel, src in dataset.files.items():
            dest = tmp / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dest)
        for produce in dataset.producers:
            produce(tmp)
        write_text_atomic(tmp / META_FILE, dump_meta(meta))
        if check is not None:
            check(tmp)
    return out_dir


def dump_meta(meta: DatasetMeta) -> str:
    data = meta.model_dump(mode="json", exclude_defaults=False)
    for s in data["sensors"]:  # keep each sensor entry short: drop fields that do not apply to its kind
        kind = s["kind"]
        if kind != "imu":
            for k in ("accel_unit", "gyro_unit", "noise"):
                s.pop(k, None)
        elif s.get("noise") is None:
            s.pop("noise", None)
        if kind != "gnss":
            s.pop("lever_arm_m", None)
        if kind != "orientation":
            s.pop("heading_reference", None)
            s.pop("declination_deg", None)
        if kind != "camera":
            s.pop("calibration", None)
            s.pop("image_dir", None)
    return yaml.dump(data, Dumper=_FlowListDumper, sort_keys=False, width=110)


class _FlowListDumper(yaml.SafeDumper):
    """Short lists of numbers on one line (``[0.0, 0.0, 1.0]``), everything else in block style."""


def _represent_list(dumper: yaml.SafeDumper, data: list):
    flow = all(isinstance(v, (int, float)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_FlowListDumper.add_representer(list, _represent_list)
