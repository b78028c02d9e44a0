"""4Seasons reference poses (``GNSSPoses.txt`` + ``Transformations.txt``) as a dataset's ground truth.

``GNSSPoses.txt`` (comma-separated, ``#`` header): ``timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y,
quat_z, quat_w, scale, fusion_quality``
(the header names an eleventh, ``v3``, that the rows do not have): the pose ``w_T_cam`` of the left camera (cam0, optical axes: x
right, y down, z forward) in the recording's visual world frame ``w``, from 4Seasons' fusion of
visual-inertial odometry with RTK GNSS. The time is UTC in nanoseconds since 1970 (the NMEA log's clock:
checked in ``tests/test_readers_real.py``, an 18 s GPS-UTC offset would put the fixes ~100 m off).

``Transformations.txt`` holds named transforms, each a ``# name: ...`` line followed by ``x,y,z,qx,qy,qz,qw``
(and ``GNSS scale`` followed by one number). As in the dataset's own documentation, a point ``p`` of ``w``
reaches ECEF as

    p_ecef = e_T_gpsw @ inv(w_T_gpsw) @ S_T_AS @ diag(scale, scale, scale, 1) @ p

(``transform_e_gpsw``: the local GNSS world, ENU, to ECEF; ``transform_w_gpsw``: that frame to ``w``;
``transform_S_AS``: the SLAM scale to metric; ``scale``: the pose's own column). Rotations follow the same
chain without the scale. The ground truth is the camera position with the body axes FRD (x forward = the
optical z), in the dataset's NED frame about its datum.

The 4Seasons files give no lever arm from cam0 to the GNSS antenna (``transform_gps_imu`` is the identity):
on the sample recording the RTK-fixed NMEA fixes sit 0.18 m to the left of and 0.16 m above this reference,
a constant offset (docs/dataset-format.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.core.frames import FRD_R_CAMOPT, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.core.geodesy import Datum, ecef_to_ned, ecef_to_ned_rotation
from fusion.core.measurements import GroundTruth
from fusion.errors import DataError
from fusion.tools.readers.common import read_numeric_rows

POSES = "GNSSPoses.txt"
TRANSFORMS = "Transformations.txt"
_COLUMNS = ("timestamp_ns", "tran_x", "tran_y", "tran_z", "quat_x", "quat_y", "quat_z", "quat_w", "scale",
            "fusion_quality")  # (the header also names a "v3" that no row has)
_NEEDED = ("transform_S_AS", "transform_w_gpsw", "transform_e_gpsw")


def find(src: str | Path) -> Path | None:
    """``GNSSPoses.txt`` given as the file, its folder, or a file next to it (the NMEA log); None if absent."""
    p = Path(src)
    for cand in (p, p / POSES, p.parent / POSES):
        if cand.name == POSES and cand.is_file() and (cand.parent / TRANSFORMS).is_file():
            return cand
    return None


def read_transforms(path: str | Path) -> dict[str, np.ndarray]:
    """The named transforms as 4x4 matrices (``GNSS scale`` as a 1-element array)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    out: dict[str, np.ndarray] = {}
    name, name_line = None, 0
    for i, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            name, name_line = s[1:].split(":", 1)[0].strip(), i
            continue
        if name is None:
            raise DataError.at(path, i, None, "numbers before any '# name:' line")
        try:
            v = np.array([float(x) for x in s.split(",")])
        except ValueError:
            raise DataError.at(path, i, name, f"not a list of numbers: {s[:60]!r}") from None
        if name == "GNSS scale":
            out[name] = v[:1]
        else:
            if len(v) != 7 or not np.all(np.isfinite(v)):
                raise DataError.at(path, i, name, f"expected 7 numbers x,y,z,qx,qy,qz,qw, found {len(v)}")
            q = v[[6, 3, 4, 5]]
            n = np.linalg.norm(q)
            if abs(n - 1.0) > 1e-3:
                raise DataError.at(path, i, name, f"quaternion norm {n:.6f} is not 1")
            T = np.eye(4)
            T[:3, :3] = quat_wxyz_to_rot(q / n)
            T[:3, 3] = v[:3]
            out[name] = T
        name = None
    missing = [n for n in _NEEDED if n not in out]
    if missing:
        raise DataError.at(path, name_line or None, missing[0], f"transform {', '.join(missing)} not found")
    return out


def read_ground_truth(poses_path: str | Path, datum: Datum) -> GroundTruth:
    """cam0's reference poses (body axes FRD) in NED about ``datum``, times in UTC seconds."""
    poses_path = Path(poses_path)
    T = read_transforms(poses_path.parent / TRANSFORMS)
    a = read_numeric_rows(poses_path, _COLUMNS, sep=",", header=False, strictly_increasing=0)
    t = a[:, 0] * 1e-9
    q_w_cam = a[:, [7, 4, 5, 6]]
    n = np.linalg.norm(q_w_cam, axis=1)
    bad = np.flatnonzero(np.abs(n - 1.0) > 1e-3)
    if len(bad):
        raise DataError.at(poses_path, None, "quat_w", f"row {bad[0] + 1}: quaternion norm {n[bad[0]]:.6f} is not 1")
    scale = a[:, 8]
    if np.any(scale <= 0):
        raise DataError.at(poses_path, None, "scale", f"row {int(np.argmax(scale <= 0)) + 1}: scale must be > 0")
    A = T["transform_e_gpsw"] @ np.linalg.inv(T["transform_w_gpsw"]) @ T["transform_S_AS"]  # w (metric) -> ECEF
    p_ecef = (scale[:, None] * a[:, 1:4]) @ A[:3, :3].T + A[:3, 3]
    ned_R_ecef = ecef_to_ned_rotation(datum)
    w_R_cam = quat_wxyz_to_rot(q_w_cam / n[:, None])
    ned_R_body = np.einsum("ij,njk,lk->nil", ned_R_ecef @ A[:3, :3], w_R_cam, FRD_R_CAMOPT)
    ned_R_body = _orthonormal(ned_R_body)
    p = ecef_to_ned(p_ecef, datum)
    return GroundTruth(t, p, rot_to_quat_wxyz(ned_R_body), np.gradient(p, t, axis=0))


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The nearest rotations (S_T_AS and w_T_gpsw are rotations; this removes the rounding of 6-digit files)."""
    u, _, vt = np.linalg.svd(R)
    return u @ vt
