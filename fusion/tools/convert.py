"""Dispatch ``fusion convert FORMAT`` to the reader of that format."""

from __future__ import annotations

from pathlib import Path

from fusion.errors import DataError
from fusion.tools.dataset import Dataset


def convert(fmt: str, src: str | Path, *, ground_truth: str | Path | None = None,
            gnss_file: str = "gnss_planetary.mat", strict: bool = False, rate_hz: float = 100.0,
            gyro_unit: str = "deg/s", accel_unit: str = "g") -> tuple[Dataset, list[str]]:
    """Return the dataset and notes worth showing the user (skipped lines, estimated offsets, ...)."""
    if fmt != "kitti-gtsam" or str(src) != "default":
        if not Path(src).exists():
            raise DataError.at(src, None, None, "source not found")
    if fmt == "kitti-gtsam":
        from fusion.tools.readers import kitti_gtsam

        ds = kitti_gtsam.convert(src, ground_truth)
        notes = [f"{k}: {v}" for k, v in ds.meta.notes.items() if k.startswith("ground_truth_")]
        return ds, notes
    if fmt == "comma2k19":
        from fusion.tools.readers import comma2k19

        return comma2k19.convert(src), []
    if fmt == "euroc":
        from fusion.tools.readers import euroc

        return euroc.convert(src, ground_truth), []
    if fmt == "kitti-odometry":
        from fusion.tools.readers import kitti_odometry

        return kitti_odometry.convert(src), []
    if fmt == "planetary-rover":
        from fusion.tools.readers import planetary_rover

        return planetary_rover.convert(src, gnss_file=gnss_file), []
    if fmt == "imu-rda":
        from fusion.tools.readers import imu_rda

        return imu_rda.convert(src, rate_hz=rate_hz, gyro_unit=gyro_unit, accel_unit=accel_unit), []
    if fmt == "nmea":
        from fusion.tools.readers import nmea

        ds, report = nmea.convert(src, strict=strict, ground_truth=ground_truth)
        notes = [f"ground truth: {ds.meta.notes['ground_truth_source']}"] if ds.recording.ground_truth is not None else []
        notes += [f"skipped line {line}: {reason}" for line, reason in report.skipped[:10]]
        if len(report.skipped) > 10:
            notes.append(f"... and {len(report.skipped) - 10} more malformed lines")
        return ds, notes
    raise ValueError(f"unknown format {fmt}")


def convert_rosbag(src: str | Path, topics: list[str], *, stamp: str = "header", imu_extrinsic: str | None = None,
                   gnss_lever_arm: str | None = None, heading: str = "true",
                   declination_deg: float = 0.0) -> tuple[Dataset, list[str]]:
    """``fusion convert rosbag``: ``topics`` as ``KIND=NAME`` strings (see :mod:`fusion.tools.readers.rosbag`)."""
    from fusion.tools.dataset import HeadingReference
    from fusion.tools.readers import rosbag

    chosen: dict[str, str] = {}
    for item in topics:
        kind, sep, name = item.partition("=")
        if not sep or kind not in rosbag.KINDS or not name:
            raise DataError.at("--topic", None, None, f"expected KIND=NAME with KIND one of "
                               f"{', '.join(rosbag.KINDS)}, got {item!r}")
        chosen[kind] = name
    if heading not in ("true", "magnetic"):
        raise DataError.at("--heading", None, None, f"expected true or magnetic, got {heading!r}")
    opts = rosbag.RosbagOptions(chosen, stamp, imu_extrinsic, gnss_lever_arm,
                                heading_reference=HeadingReference(heading), declination_deg=declination_deg)
    return rosbag.convert(src, opts)
