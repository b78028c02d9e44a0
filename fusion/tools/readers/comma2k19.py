"""comma2k19 segment: ``processed_log`` (IMU, u-blox GNSS, CAN) and ``global_pose`` (ground truth).

Each signal is a folder with ``t`` and ``value`` NumPy arrays (no extension). All ``t`` share the device's
boot clock (seconds); the dataset keeps that clock as the master, with zero offsets, and the GNSS fixes'
UTC is not used for timing (see docs/dataset-format.md).

- IMU (``IMU/accelerometer``, ``IMU/gyro``): device frame, x forward, y right, z down (FRD).
- GNSS (``GNSS/live_gnss_ublox``): columns latitude [deg], longitude [deg], speed [m/s], UTC [ms],
  altitude [m], bearing [deg]. No fix quality, satellite count or DOP: quality is recorded as GPS (1).
- CAN: ``speed`` [m/s] and ``wheel_speed`` (4 wheels, FL FR RL RR) [m/s].
- Ground truth (``global_pose``): ECEF positions and velocities of the device/camera frame, and its
  orientation as a quaternion ``(w, x, y, z)`` rotating device axes into ECEF, at 20 Hz, from comma's
  offline optimiser. The IMU sits in the same device as the camera; the lever arm between them is taken as
  zero.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.core.frames import quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.core.geodesy import Datum, ecef_to_ned, ecef_to_ned_rotation
from fusion.core.measurements import FixQuality, GnssStream, GroundTruth, ImuStream, Recording, WheelSpeedStream
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, DatumMeta, GroundTruthMeta, Sensor
from fusion.tools.readers.common import check_times, load_npy


def _signal(root: Path, rel: str, cols: int | None) -> tuple[np.ndarray, np.ndarray]:
    folder = root / rel
    t = load_npy(folder / "t", ndim=1)
    v = load_npy(folder / "value")
    if v.ndim == 1 and cols == 1:
        v = v[:, None]
    if cols is not None and (v.ndim != 2 or v.shape[1] != cols):
        raise DataError.at(folder / "value", None, None, f"expected {cols} columns, found shape {v.shape}")
    if len(v) != len(t):
        raise DataError.at(folder / "value", None, None, f"{len(v)} rows but {len(t)} times in {folder / 't'}")
    check_times(folder / "t", t)
    bad = np.flatnonzero(~np.all(np.isfinite(v.reshape(len(v), -1)), axis=1))
    if len(bad):
        raise DataError.at(folder / "value", int(bad[0]) + 1, None, f"non-finite value in row {bad[0] + 1}")
    return t, v


def convert(src: str | Path) -> Dataset:
    root = Path(src)
    log = root / "processed_log"
    if not log.is_dir():
        raise DataError.at(root, None, None, "not a comma2k19 segment (no processed_log folder)")
    ta, acc = _signal(log, "IMU/accelerometer", 3)
    tg, gyr = _signal(log, "IMU/gyro", 3)
    if len(ta) != len(tg) or np.max(np.abs(ta - tg)) > 1e-6:
        # the two sensors are sampled together in this log; if not, resample the gyro onto the accel times
        gyr = np.column_stack([np.interp(ta, tg, gyr[:, k]) for k in range(3)])
    imu = ImuStream(ta, acc, gyr, sensor_id="imu0")

    t_fix, fix = _signal(log, "GNSS/live_gnss_ublox", 6)
    lat, lon, speed, _utc_ms, alt, bearing = fix.T
    gnss = GnssStream(t_fix, lat, lon, alt, np.full(len(t_fix), int(FixQuality.GPS)), speed_mps=speed,
                      course_rad=np.radians(bearing), sensor_id="gnss0")

    ts, spd = _signal(log, "CAN/speed", 1)
    tw, wheels = _signal(log, "CAN/wheel_speed", 4)
    wheels_on_speed = np.column_stack([np.interp(ts, tw, wheels[:, k]) for k in range(4)])
    wheel = WheelSpeedStream(ts, spd[:, 0], wheels_on_speed, sensor_id="wheel0")

    datum = Datum(float(lat[0]), float(lon[0]), float(alt[0]))
    gt = _ground_truth(root / "global_pose", datum)
    sensors = [
        Sensor(id="imu0", kind="imu", file="imu.csv", description="comma EON IMU, device frame (FRD)"),
        Sensor(id="gnss0", kind="gnss", file="gnss.csv", description="u-blox live fixes, ~10 Hz"),
        Sensor(id="wheel0", kind="wheel_speed", file="wheel_speed.csv", description="CAN vehicle and wheel speeds"),
    ]
    meta = DatasetMeta(
        name=f"comma2k19-{root.name}", description="comma2k19 highway segment: IMU, u-blox GNSS, CAN speeds",
        source="commaai/comma2k19 Example_1", licence="MIT", master_clock="gnss",
        datum=DatumMeta(lat_deg=datum.lat_deg, lon_deg=datum.lon_deg, alt_m=datum.alt_m), sensors=sensors,
        ground_truth=GroundTruthMeta(description="comma global_pose (offline INS/GNSS/vision), device frame") if gt else None,
        notes={"clock": "all streams on the device boot clock; GNSS UTC not used for timing",
               "gnss_quality": "live_gnss_ublox has no quality/satellites/DOP: fix_quality=1 for every fix"})
    return Dataset(meta, Recording({"imu0": imu, "gnss0": gnss, "wheel0": wheel}, gt))


def _ground_truth(folder: Path, datum: Datum) -> GroundTruth | None:
    if not folder.is_dir():
        return None
    t = load_npy(folder / "frame_times", ndim=1)
    check_times(folder / "frame_times", t)
    pos = load_npy(folder / "frame_positions", cols=3)
    quat = load_npy(folder / "frame_orientations", cols=4)
    vel = load_npy(folder / "frame_velocities", cols=3)
    for name, arr in (("frame_positions", pos), ("frame_orientations", quat), ("frame_velocities", vel)):
        if len(arr) != len(t):
            raise DataError.at(folder / name, None, None, f"{len(arr)} rows but {len(t)} frame_times")
    ned_R_ecef = ecef_to_ned_rotation(datum)
    ned_p = ecef_to_ned(pos, datum)
    ned_R_body = np.einsum("ij,njk->nik", ned_R_ecef, quat_wxyz_to_rot(quat))
    return GroundTruth(t, ned_p, rot_to_quat_wxyz(ned_R_body), vel @ ned_R_ecef.T)
