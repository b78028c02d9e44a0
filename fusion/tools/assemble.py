"""``fusion assemble``: one dataset folder from separate sensor files, without writing ``dataset.yaml``.

Each source is parsed by the reader that already exists for it: numeric text through
:func:`fusion.tools.readers.common.read_numeric_rows` (file, line and column in every error), NMEA through
:mod:`fusion.tools.readers.nmea`, the camera calibration through :func:`calibration.camera_model.read_camera_yaml`,
a TUM ground truth through :func:`fusion.tools.tum.read_tum` and a 4Seasons ``GNSSPoses.txt`` through
:mod:`fusion.tools.readers.four_seasons`. The result is written by :func:`fusion.tools.dataset.write_dataset`
(atomically) and validated by :func:`fusion.tools.dataset.read_dataset` (what ``fusion validate`` runs)
before it is moved into place: an invalid assembly leaves nothing behind.

Frames: the body is the IMU's frame turned to FRD by ``imu_extrinsic`` (``body_T_imu``; the samples are
rotated into body axes, as ``fusion convert rosbag`` does); the GNSS lever arm and the camera's
``body_T_cam`` are in that body frame. Times: every file's times are converted to seconds (``*_time_unit``)
and shifted by its clock offset (``t_master = t_file + offset``); the master clock is the GNSS when there
is one, else the IMU.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fusion.core.frames import FRD_R_CAMOPT, FRD_R_FLU, NED_R_ENU, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.core.measurements import CameraStream, GroundTruth, ImuStream, Recording, WheelSpeedStream
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, GroundTruthMeta, Sensor, Transform
from fusion.tools.readers.common import check_times, read_numeric_rows
from fusion.units import AccelUnit, GyroUnit

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
SPEED_UNITS = {"m/s": 1.0, "km/h": 1.0 / 3.6, "mph": 0.44704}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")
IMU_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
WHEEL_COLUMNS = ("t", "speed")
SKIP = ("-", "_")  # a column name that skips the column


@dataclass
class AssembleOptions:
    """What ``fusion assemble`` was given (paths, column maps, units, clocks, extrinsics)."""

    imu: Path | None = None
    imu_columns: str | None = None  # "t,ax,ay,az,gx,gy,gz" by position; "-" skips a column; default: the header
    imu_units: str = "m/s^2,rad/s"  # accel,gyro
    imu_time_unit: str = "s"
    imu_extrinsic: str | None = None  # body_T_imu: "x y z yaw pitch roll" [m, rad] or "x y z qx qy qz qw"
    gnss: Path | None = None  # NMEA 0183 log
    gnss_lever_arm: str | None = None  # "x y z" in the body frame (FRD) [m]
    camera: Path | None = None  # folder of images (sorted by name)
    camera_calib: Path | None = None  # OpenCV FileStorage YAML
    camera_times: Path | None = None  # one line per image (the first column); default: the file names
    camera_time_unit: str = "s"
    camera_extrinsic: str | None = None  # body_T_cam (optical axes); default: looking forward along body x
    wheel: Path | None = None
    wheel_columns: str | None = None  # "t,speed"
    wheel_time_unit: str = "s"
    wheel_speed_unit: str = "m/s"
    ground_truth: Path | None = None  # TUM file (in ground_truth_frame) or a 4Seasons GNSSPoses.txt
    ground_truth_frame: str = "ned"  # ned (body FRD) or enu (body FLU), about the dataset's datum
    ground_truth_time_unit: str = "s"
    datum: str | None = None  # "lat lon alt" [deg, deg, m]; default: the first GNSS fix of non-zero quality
    clock_offsets: dict[str, float] = field(default_factory=dict)  # imu, gnss, camera, wheel, ground_truth [s]
    name: str | None = None

    def inputs(self) -> list[Path]:
        return [p for p in (self.imu, self.gnss, self.camera, self.camera_calib, self.camera_times, self.wheel,
                            self.ground_truth) if p is not None]


def _choice(value: str, choices: dict, option: str):
    if value not in choices:
        raise DataError.at(option, None, None, f"expected one of {', '.join(choices)}, got {value!r}")
    return choices[value]


def parse_clock_offsets(items: list[str]) -> dict[str, float]:
    """``--clock-offset SOURCE=S`` options (SOURCE: imu, gnss, camera, wheel, ground_truth)."""
    out = {}
    for item in items:
        name, sep, val = item.partition("=")
        try:
            v = float(val)
        except ValueError:
            v = float("nan")
        if not sep or name not in ("imu", "gnss", "camera", "wheel", "ground_truth") or not np.isfinite(v):
            raise DataError.at("--clock-offset", None, None, f"expected SOURCE=SECONDS with SOURCE one of imu, gnss, "
                               f"camera, wheel, ground_truth, got {item!r}")
        out[name] = v
    return out


def _first_data_line(path: Path) -> tuple[str, int]:
    try:
        with open(path, encoding="utf-8-sig") as f:
            for i, line in enumerate(f, start=1):
                s = line.strip()
                if s and not s.startswith("#"):
                    return s, i
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    except IsADirectoryError:
        raise DataError.at(path, None, None, "is a folder, expected a text file") from None
    except UnicodeDecodeError:
        raise DataError.at(path, None, None, "not UTF-8 text: binary file or another encoding?") from None
    raise DataError.at(path, None, None, "no data rows")


def read_columns(path: Path, spec: str | None, required: tuple[str, ...], option: str) -> dict[str, np.ndarray]:
    """A numeric text file (comma- or whitespace-separated, with or without a header line) as named columns.

    ``spec``: the name of each column by position (``-`` skips one); without it, a header naming the
    ``required`` columns, else ``required`` in that order. Times must be strictly increasing."""
    path = Path(path)
    first, line = _first_data_line(path)
    sep = "," if "," in first else None
    fields = [x.strip() for x in (first.split(sep) if sep else first.split())]

    def number(x: str) -> bool:
        try:
            float(x)
            return True
        except ValueError:
            return False

    header = not all(number(x) for x in fields)
    if header and line != 1:
        raise DataError.at(path, line, None, "a header line must be the first line")
    if spec is not None:
        names = [x.strip() for x in spec.split(",")]
        where = f"{option}-columns"
    elif header and set(required) <= set(fields):
        names, where = [x if x in required else "-" for x in fields], "the header"
    else:
        names, where = list(required), f"the default {option}-columns {','.join(required)}"
    missing = [c for c in required if c not in names]
    if missing:
        raise DataError.at(path, None, None, f"{where} names no {', '.join(missing)} column (give {option}-columns, "
                           f"e.g. {','.join(required)}; '-' skips a column)")
    dup = sorted({n for n in names if n not in SKIP and names.count(n) > 1})
    if dup:
        raise DataError.at(option + "-columns", None, None, f"column {dup[0]} named twice")
    unknown = [n for n in names if n not in SKIP and n not in required]
    if unknown:
        raise DataError.at(option + "-columns", None, None, f"unknown column {unknown[0]!r} (known: "
                           f"{', '.join(required)}; '-' skips a column)")
    if len(names) != len(fields):
        raise DataError.at(path, line + (1 if header else 0), None,
                           f"{len(fields)} fields a line, {where} names {len(names)} ({','.join(names)})")
    label = tuple(n if n not in SKIP else f"column {k + 1}" for k, n in enumerate(names))
    a = read_numeric_rows(path, label, sep=sep, header=header, strictly_increasing=names.index("t"))
    return {n: a[:, k] for k, n in enumerate(names) if n not in SKIP}


def _extrinsic(text: str | None, option: str) -> tuple[np.ndarray, np.ndarray]:
    from fusion.tools.readers.rosbag import parse_transform

    return (np.zeros(3), np.eye(3)) if not text else parse_transform(text, option)


def _vector(text: str | None, option: str) -> np.ndarray:
    if not text:
        return np.zeros(3)
    try:
        v = np.array([float(x) for x in text.replace(",", " ").split()])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise DataError.at(option, None, None, f"expected 'x y z' [m], got {text!r}")
    return v


def _transform(t: np.ndarray, R: np.ndarray) -> Transform:
    q = rot_to_quat_wxyz(R)
    return Transform(translation_m=tuple(map(float, t)), quat_wxyz=tuple(map(float, q / np.linalg.norm(q))))


def _imu(o: AssembleOptions, notes: list[str]) -> tuple[Sensor, ImuStream]:
    units = [u.strip() for u in o.imu_units.split(",")]
    if len(units) != 2:
        raise DataError.at("--imu-units", None, None, f"expected ACCEL,GYRO (e.g. g,deg/s), got {o.imu_units!r}")
    try:
        au, gu = AccelUnit(units[0]), GyroUnit(units[1])
    except ValueError:
        raise DataError.at("--imu-units", None, None, f"expected accel m/s^2 or g, gyro rad/s or deg/s, got "
                           f"{o.imu_units!r}") from None
    scale = _choice(o.imu_time_unit, TIME_UNITS, "--imu-time-unit")
    c = read_columns(o.imu, o.imu_columns, IMU_COLUMNS, "--imu")
    t = c["t"] * scale + o.clock_offsets.get("imu", 0.0)
    lever, body_R_imu = _extrinsic(o.imu_extrinsic, "--imu-extrinsic")
    a = np.column_stack([c[k] for k in ("ax", "ay", "az")]) * au.si @ body_R_imu.T
    g = np.column_stack([c[k] for k in ("gx", "gy", "gz")]) * gu.si @ body_R_imu.T
    if np.any(lever != 0):
        notes.append(f"imu: translation {lever.tolist()} m of --imu-extrinsic kept as the body origin's offset only "
                     "(the samples are rotated, the lever-arm terms are not corrected)")
    sensor = Sensor(id="imu0", kind="imu", file="imu.csv", accel_unit=au, gyro_unit=gu,
                    clock_offset_s=o.clock_offsets.get("imu", 0.0),
                    description=f"{o.imu.name}; rotated into the FRD body axes by --imu-extrinsic"
                    if o.imu_extrinsic else o.imu.name)
    return sensor, ImuStream(t, a, g, sensor_id="imu0")


def _gnss(o: AssembleOptions):
    from fusion.tools.readers import nmea

    ds, report = nmea.convert(o.gnss, find_ground_truth=False)
    g = ds.recording.streams["gnss0"]
    off = o.clock_offsets.get("gnss", 0.0)
    if off:
        g = replace(g, stamp_s=g.stamp_s + off)
    sensor = Sensor(id="gnss0", kind="gnss", file="gnss.csv", clock_offset_s=off,
                    lever_arm_m=tuple(_vector(o.gnss_lever_arm, "--gnss-lever-arm").tolist()),
                    description=f"{o.gnss.name} (NMEA)")
    skipped = [f"gnss: skipped line {ln} of {o.gnss.name}: {why}" for ln, why in report.skipped[:5]]
    return sensor, g, ds.meta.datum, skipped


def _camera(o: AssembleOptions, notes: list[str]):
    import cv2

    from calibration.camera_model import read_camera_yaml

    folder = Path(o.camera)
    if not folder.is_dir():
        raise DataError.at(folder, None, None, "--camera: expected a folder of images")
    if o.camera_calib is None:
        raise DataError.at("--camera-calib", None, None, "a camera needs its calibration (an OpenCV FileStorage "
                           "YAML: fusion calibrate camera writes one)")
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not images:
        raise DataError.at(folder, None, None, f"no images ({', '.join(IMAGE_SUFFIXES)})")
    model = read_camera_yaml(o.camera_calib)
    first = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise DataError.at(images[0], None, None, "cannot decode the image")
    if (first.shape[1], first.shape[0]) != (model.width, model.height):
        raise DataError.at(o.camera_calib, None, "image_width", f"the calibration is for {model.width}x{model.height}"
                           f", the images are {first.shape[1]}x{first.shape[0]} ({images[0].name})")
    scale = _choice(o.camera_time_unit, TIME_UNITS, "--camera-time-unit")
    if o.camera_times is not None:
        first_line, _ = _first_data_line(o.camera_times)
        n_fields = len(first_line.replace(",", " ").split())
        names = ["t", *["-"] * (n_fields - 1)]
        t = read_columns(o.camera_times, ",".join(names), ("t",), "--camera-times")["t"]
        if len(t) < len(images):
            raise DataError.at(o.camera_times, None, "t", f"{len(t)} times for {len(images)} images in {folder}")
        if len(t) > len(images):
            notes.append(f"camera: the first {len(images)} of the {len(t)} times of {o.camera_times.name} used")
        t = t[: len(images)]
    else:
        try:
            t = np.array([float(p.stem) for p in images])
        except ValueError:
            bad = next(p for p in images if not _is_number(p.stem))
            raise DataError.at(bad, None, None, "the image name is not a time: give --camera-times (one time a "
                               "line, in the images' name order)") from None
        check_times(folder, t)
    t = t * scale + o.clock_offsets.get("camera", 0.0)
    if o.camera_extrinsic:
        lever, body_R_cam = _extrinsic(o.camera_extrinsic, "--camera-extrinsic")
    else:
        lever, body_R_cam = np.zeros(3), FRD_R_CAMOPT
    rels = [f"cam0/{p.name}" for p in images]
    sensor = Sensor(id="cam0", kind="camera", file="cam0.csv", calibration="cam0_calibration.yaml",
                    image_dir="cam0", body_T_sensor=_transform(lever, body_R_cam),
                    clock_offset_s=o.clock_offsets.get("camera", 0.0), description=str(folder.name))
    files = {r: p for r, p in zip(rels, images)} | {"cam0_calibration.yaml": Path(o.camera_calib)}
    return sensor, CameraStream(t, np.array(rels, dtype=object), camera_id="cam0"), files


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _datum(text: str):
    from fusion.tools.dataset import DatumMeta

    try:
        v = [float(x) for x in text.replace(",", " ").split()]
        if len(v) != 3:
            raise ValueError
        return DatumMeta(lat_deg=v[0], lon_deg=v[1], alt_m=v[2])
    except ValueError:
        raise DataError.at("--datum", None, None, f"expected 'lat lon alt' [deg, deg, m] with lat in [-90, 90], "
                           f"got {text!r}") from None


def _wheel(o: AssembleOptions) -> tuple[Sensor, WheelSpeedStream]:
    scale = _choice(o.wheel_time_unit, TIME_UNITS, "--wheel-time-unit")
    v_scale = _choice(o.wheel_speed_unit, SPEED_UNITS, "--wheel-speed-unit")
    c = read_columns(o.wheel, o.wheel_columns, WHEEL_COLUMNS, "--wheel")
    t = c["t"] * scale + o.clock_offsets.get("wheel", 0.0)
    sensor = Sensor(id="wheel0", kind="wheel_speed", file="wheel_speed.csv",
                    clock_offset_s=o.clock_offsets.get("wheel", 0.0), description=o.wheel.name)
    return sensor, WheelSpeedStream(t, c["speed"] * v_scale, np.full((len(t), 4), np.nan), sensor_id="wheel0")


def _ground_truth(o: AssembleOptions, datum) -> tuple[GroundTruth, str]:
    from fusion.core.geodesy import Datum
    from fusion.tools.readers import four_seasons
    from fusion.tools.tum import read_tum

    path = Path(o.ground_truth)
    off = o.clock_offsets.get("ground_truth", 0.0)
    fs = four_seasons.find(path) if path.name == four_seasons.POSES or path.is_dir() else None
    if fs is not None:
        if datum is None:
            raise DataError.at(path, None, None, "a 4Seasons ground truth needs the datum of a --gnss log")
        gt = four_seasons.read_ground_truth(fs, Datum(datum.lat_deg, datum.lon_deg, datum.alt_m))
        return GroundTruth(gt.stamp_s + off, gt.ned_p_body, gt.ned_q_body, gt.ned_v_body), \
            f"4Seasons {fs.name} (cam0 reference poses, body axes FRD)"
    frame = o.ground_truth_frame
    if frame not in ("ned", "enu"):
        raise DataError.at("--ground-truth-frame", None, None, f"expected ned or enu, got {frame!r}")
    t, p, q = read_tum(path)
    t = t * _choice(o.ground_truth_time_unit, TIME_UNITS, "--ground-truth-time-unit") + off
    if frame == "enu":  # world ENU, body FLU -> NED, FRD
        R = NED_R_ENU @ quat_wxyz_to_rot(q) @ FRD_R_FLU
        p, q = p @ NED_R_ENU.T, rot_to_quat_wxyz(R)
    v = np.gradient(p, t, axis=0) if len(t) > 1 else np.full((len(t), 3), np.nan)
    return GroundTruth(t, p, q, v), f"{path.name} (TUM, {frame.upper()} about the datum)"


def assemble(o: AssembleOptions) -> tuple[Dataset, list[str]]:
    """The dataset of the given files and notes for the user. Nothing is written here."""
    if o.imu is None and o.gnss is None:
        raise DataError.at("fusion assemble", None, None, "give at least --imu FILE or --gnss FILE.nmea")
    notes: list[str] = []
    sensors, streams, files, datum = [], {}, {}, None
    if o.imu is not None:
        s, st = _imu(o, notes)
        sensors.append(s)
        streams[s.id] = st
    if o.gnss is not None:
        s, st, datum, skipped = _gnss(o)
        sensors.append(s)
        streams[s.id] = st
        notes += skipped
    if o.camera is not None:
        s, st, f = _camera(o, notes)
        sensors.append(s)
        streams[s.id] = st
        files.update(f)
    elif o.camera_calib is not None or o.camera_times is not None:
        raise DataError.at("--camera", None, None, "--camera-calib/--camera-times without --camera DIR")
    if o.wheel is not None:
        s, st = _wheel(o)
        sensors.append(s)
        streams[s.id] = st
    if o.datum is not None:
        datum = _datum(o.datum)
    gt, gt_how = (None, "")
    if o.ground_truth is not None:
        gt, gt_how = _ground_truth(o, datum)
        notes.append(f"ground truth: {gt_how}")
    name = o.name or (o.gnss or o.imu).stem
    meta = DatasetMeta(
        name=name, description="assembled by fusion assemble from separate sensor files",
        source="; ".join(f"{k}: {v}" for k, v in (("imu", o.imu), ("gnss", o.gnss), ("camera", o.camera),
                                                  ("wheel", o.wheel), ("ground_truth", o.ground_truth)) if v),
        master_clock="gnss" if o.gnss is not None else "imu", datum=datum, sensors=sensors,
        ground_truth=GroundTruthMeta(description=gt_how) if gt is not None else None,
        notes={"assembled": "body = the IMU frame turned to FRD by --imu-extrinsic; t_master = t_file + "
                            "clock_offset_s"})
    return Dataset(meta, Recording(streams, gt), files=files), notes


def write_assembled(dataset: Dataset, out_dir: str | Path, limits=None, *, overwrite: bool = False,
                    protect=()) -> Dataset:
    """Write the dataset atomically, validated as ``fusion validate`` would before it is moved into place;
    returns it as read back. A problem names the file as it would be in ``out_dir``."""
    from fusion.errors import Issue
    from fusion.tools.dataset import read_dataset, write_dataset

    out_dir = Path(out_dir)
    back: list[Dataset] = []

    option = {"imu": "--imu", "gnss": "--gnss", "camera": "--camera", "wheel_speed": "--wheel"}
    source = {s.file: (s.description.split(";")[0], option.get(s.kind.value, "")) for s in dataset.meta.sensors}

    def where(issue: Issue, tmp: Path) -> Issue:
        rel = Path(issue.path).name if Path(issue.path).parent == tmp else None
        msg = issue.message
        if rel in source:
            name, opt = source[rel]
            msg += f" (written from {opt} {name}" + (f"; see {opt}-time-unit)" if "t must be in seconds" in msg
                                                     else ")")
        return Issue(issue.path.replace(str(tmp), str(out_dir)), issue.line, issue.field, msg)

    def check(tmp: Path) -> None:
        try:
            back.append(read_dataset(tmp, limits))
        except DataError as exc:
            raise DataError([where(i, tmp) for i in exc.issues]) from None

    write_dataset(dataset, out_dir, overwrite=overwrite, protect=protect, check=check)
    ds = back[0]
    ds.root = out_dir
    return ds
