"""EuRoC MAV (ASL folder): ``mav0/imu0``, ``mav0/cam0`` and a ground-truth file.

- Clock: EuRoC nanosecond stamps, converted to seconds; the IMU and camera share it (no GNSS: the master
  is the IMU clock).
- Body frame: EuRoC's body frame is the IMU (ADIS16448) frame, whose T_BS is identity. It is a drone, so
  the body is not a car's FRD frame; it is kept as given.
- World: the Vicon/Leica frame (z up) is turned into a z-down frame by a rotation of 180 deg about x
  (``ned_R_world = diag(1, -1, -1)``); it is "NED-like" (level, z down) with arbitrary heading.
- Ground truth: ``V1_01_easy.csv``-style state file (time [ns], p, q wxyz, v, biases) or a TUM file.
- Camera: intrinsics and radial-tangential distortion from ``sensor.yaml`` are written as an OpenCV
  FileStorage file; ``T_BS`` becomes ``body_T_sensor``. Images are copied into the dataset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from calibration.camera_model import CameraModel, format_camera_yaml
from fusion.core.frames import quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.core.measurements import CameraStream, GroundTruth, ImuStream, Recording
from fusion.errors import DataError
from fusion.fileio.yamlfile import safe_load
from fusion.tools.dataset import Dataset, DatasetMeta, GroundTruthMeta, ImuNoise, Sensor, Transform
from fusion.tools.readers.common import read_numeric_rows
from fusion.tools.tum import read_tum

NED_R_WORLD = np.diag([1.0, -1.0, -1.0])


def _sensor_yaml(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        return safe_load(text)
    except yaml.YAMLError as exc:
        raise DataError.at(path, None, None, f"not valid YAML: {exc}") from None


def _transform(path: Path, node: dict) -> Transform:
    try:
        T = np.asarray(node["T_BS"]["data"], float).reshape(4, 4)
    except (KeyError, ValueError, TypeError):
        raise DataError.at(path, None, "T_BS", "missing or not a 4x4 matrix") from None
    q = rot_to_quat_wxyz(T[:3, :3])
    return Transform(translation_m=tuple(T[:3, 3]), quat_wxyz=tuple(q / np.linalg.norm(q)))


def find_ground_truth(root: Path) -> Path | None:
    """The ASL state file if present, else a single ``*.csv`` (state) or ``*.txt`` (TUM) beside ``mav0``."""
    asl = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    if asl.is_file():
        return asl
    for pattern in ("*.csv", "*.txt"):
        found = sorted(root.glob(pattern))
        if len(found) == 1:
            return found[0]
    return None


def convert(src: str | Path, ground_truth: str | Path | None = None) -> Dataset:
    root = Path(src)
    mav = root / "mav0" if (root / "mav0").is_dir() else root
    imu_dir, cam_dir = mav / "imu0", mav / "cam0"
    a = read_numeric_rows(imu_dir / "data.csv", ("timestamp", "wx", "wy", "wz", "ax", "ay", "az"),
                          sep=",", header=False, strictly_increasing=0)
    imu = ImuStream(a[:, 0] * 1e-9, a[:, 4:7], a[:, 1:4], sensor_id="imu0")
    imu_yaml = _sensor_yaml(imu_dir / "sensor.yaml")
    noise = None
    if all(k in imu_yaml for k in ("gyroscope_noise_density", "accelerometer_noise_density")):
        noise = ImuNoise(**{k: float(imu_yaml[k]) for k in (
            "gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
            "accelerometer_random_walk")})

    cam_yaml = _sensor_yaml(cam_dir / "sensor.yaml")
    try:
        fu, fv, cu, cv = (float(x) for x in cam_yaml["intrinsics"])
        dist = np.asarray(cam_yaml.get("distortion_coefficients", [0, 0, 0, 0]), float)
        w, h = (int(x) for x in cam_yaml["resolution"])
    except (KeyError, ValueError, TypeError):
        raise DataError.at(cam_dir / "sensor.yaml", None, "intrinsics", "missing intrinsics/resolution") from None
    cam_model = CameraModel(np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]]), dist, w, h)

    rows = (cam_dir / "data.csv").read_text(encoding="utf-8").splitlines()
    stamps, images, files = [], [], {}
    for i, line in enumerate(rows, start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2:
            raise DataError.at(cam_dir / "data.csv", i, None, f"expected 'timestamp,filename', found {len(parts)} fields")
        try:
            stamp = int(parts[0]) * 1e-9
        except ValueError:
            raise DataError.at(cam_dir / "data.csv", i, "timestamp", f"not an integer: {parts[0]!r}") from None
        src_img = cam_dir / "data" / parts[1]
        if not src_img.is_file():
            raise DataError.at(cam_dir / "data.csv", i, "filename", f"image not found: {src_img}")
        if stamps and stamp <= stamps[-1]:
            raise DataError.at(cam_dir / "data.csv", i, "timestamp", "duplicate or non-monotonic timestamp")
        rel = f"cam0/{parts[1]}"
        stamps.append(stamp)
        images.append(rel)
        files[rel] = src_img
    cam = CameraStream(np.array(stamps), np.array(images, dtype=object), camera_id="cam0")

    gt_path = Path(ground_truth) if ground_truth else find_ground_truth(root)
    gt = _ground_truth(gt_path) if gt_path else None
    sensors = [
        Sensor(id="imu0", kind="imu", file="imu.csv", noise=noise, description=str(imu_yaml.get("comment", ""))),
        Sensor(id="cam0", kind="camera", file="cam0.csv", calibration="cam0_calibration.yaml", image_dir="cam0",
               body_T_sensor=_transform(cam_dir / "sensor.yaml", cam_yaml), description=str(cam_yaml.get("comment", ""))),
    ]
    meta = DatasetMeta(
        name=f"euroc-{root.name}", description="EuRoC MAV: IMU 200 Hz + left camera 20 Hz", source=str(root),
        licence="EuRoC terms (see LICENSE.md of the source)", master_clock="imu", sensors=sensors,
        ground_truth=GroundTruthMeta(description="EuRoC ground truth, world rotated to z-down") if gt else None,
        notes={"body_frame": "EuRoC IMU frame (not FRD: this is a drone)",
               "world_frame": "Vicon frame rotated 180 deg about x (z down), arbitrary heading"})
    return Dataset(meta, Recording({"imu0": imu, "cam0": cam}, gt), files=files,
                   texts={"cam0_calibration.yaml": format_camera_yaml(cam_model)})


def _ground_truth(path: Path) -> GroundTruth:
    if path.suffix == ".csv":
        names = ("t", "px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz",
                 "bwx", "bwy", "bwz", "bax", "bay", "baz")
        a = read_numeric_rows(path, names, sep=",", header=False, strictly_increasing=0)
        t, p, q, v = a[:, 0] * 1e-9, a[:, 1:4], a[:, 4:8], a[:, 8:11]
    else:
        t, p, q = read_tum(path)
        v = None
    R = np.einsum("ij,njk->nik", NED_R_WORLD, quat_wxyz_to_rot(q))
    return GroundTruth(t, p @ NED_R_WORLD.T, rot_to_quat_wxyz(R), None if v is None else v @ NED_R_WORLD.T)
