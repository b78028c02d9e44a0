"""A static IMU log stored as an R data file (``.rda``/``.rds``, read with pyreadr), such as the
SMAC-Group imudata ADIS16405 set: one data frame with gyro X/Y/Z then accel X/Y/Z columns, no time column.

The file has no timestamps: sample ``i`` is given ``t = i / rate_hz``. Units are declared, not guessed: for
the ADIS16405 set they look like deg/s and g (a static sensor reads |a| ~ 1.0, z ~ -1.016), so those are
the defaults; the dataset keeps them in ``accel_unit``/``gyro_unit`` and the reader converts to SI.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.core.measurements import ImuStream, Recording
from fusion.errors import DataError
from fusion.tools.dataset import AccelUnit, Dataset, DatasetMeta, GyroUnit, Sensor

GYRO_COLS = ("Gyro. X", "Gyro. Y", "Gyro. Z")
ACCEL_COLS = ("Accel. X", "Accel. Y", "Accel. Z")


def convert(src: str | Path, *, rate_hz: float = 100.0, gyro_unit: str = "deg/s", accel_unit: str = "g") -> Dataset:
    import pyreadr

    src = Path(src)
    try:
        frames = pyreadr.read_r(str(src))
    except (pyreadr.custom_errors.PyreadrError, OSError, ValueError) as exc:
        raise DataError.at(src, None, None, f"not a readable R data file ({exc})") from None
    if len(frames) != 1:
        raise DataError.at(src, None, None, f"expected one data frame, found {len(frames)}")
    (name, df), = frames.items()
    missing = [c for c in GYRO_COLS + ACCEL_COLS if c not in df.columns]
    if missing:
        raise DataError.at(src, None, missing[0], f"missing column (found {list(df.columns)})")
    g = df[list(GYRO_COLS)].to_numpy(float)
    a = df[list(ACCEL_COLS)].to_numpy(float)
    bad = np.flatnonzero(~np.all(np.isfinite(np.hstack([g, a])), axis=1))
    if len(bad):
        col = (GYRO_COLS + ACCEL_COLS)[int(np.flatnonzero(~np.isfinite(np.hstack([g, a])[bad[0]]))[0])]
        raise DataError.at(src, int(bad[0]) + 1, col, f"non-finite value in row {bad[0] + 1}")
    gu, au = GyroUnit(gyro_unit), AccelUnit(accel_unit)
    gyro, accel = g * gu.si, a * au.si
    t = np.arange(len(df)) / rate_hz
    imu = ImuStream(t, accel, gyro, sensor_id="imu0")
    meta = DatasetMeta(
        name=f"imu-{src.stem}", description=f"static IMU log ({name}), {len(df)} samples", source=str(src),
        master_clock="imu",
        sensors=[Sensor(id="imu0", kind="imu", file="imu.csv", accel_unit=au, gyro_unit=gu,
                        description="static IMU; times synthesised as i / rate_hz")],
        notes={"time": f"no time column in the source: t = i / {rate_hz:g} Hz",
               "units": f"source units declared as gyro {gu.value}, accel {au.value} (kept in imu.csv)"})
    return Dataset(meta, Recording({"imu0": imu}))
