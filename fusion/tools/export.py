"""``fusion export RUN_DIR``: a run's trajectories in another frame and format, for ROS and evo users.

- ``--frame enu``: REP-103, world ENU (x east, y north, z up) and body FLU (``base_link``):
  ``p_enu = ENU_R_NED p_ned``, ``enu_R_flu = ENU_R_NED ned_R_frd FRD_R_FLU``. ``--frame ned`` keeps NED/FRD.
- ``tum``: ``t x y z qx qy qz qw`` (evo); ``kitti``: the 3x4 pose matrix per row plus a ``*.times.txt``;
  ``mcap``: a ROS 2 bag folder (MCAP storage) with ``nav_msgs/Odometry`` on ``/fusion/trajectory`` (smoothed, or the EKF's) and
  ``/fusion/filtered`` (frame ``map``, child ``base_link``, twist in the child frame) and, with
  ``--dataset``, the input GNSS fixes as ``sensor_msgs/NavSatFix`` on ``/fusion/gnss``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.core.frames import FRD_R_FLU, NED_R_ENU, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.errors import DataError
from fusion.fileio.atomic import atomic_directory, write_text_atomic

_NEED = ("t", "north_m", "east_m", "down_m", "qw", "qx", "qy", "qz")
STEMS = {"trajectory": "trajectory", "filtered": "filtered"}  # trajectory: smoothed (graph) or the EKF


def read_run_trajectory(path: Path) -> dict[str, np.ndarray]:
    """``trajectory.csv``/``filtered.csv`` of a run folder: t, p (N, 3) NED, R (N, 3, 3) ned_R_body, v NED."""
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    missing = [c for c in _NEED if c not in header]
    if missing:
        raise DataError.at(path, 1, missing[0], "column missing (not a `fusion run` trajectory file)")
    a = np.genfromtxt(path, delimiter=",", skip_header=1, dtype=float, ndmin=2, filling_values=np.nan)
    tab = {c: a[:, header.index(c)] if c in header else np.full(len(a), np.nan)
           for c in (*_NEED, "vn_mps", "ve_mps", "vd_mps")}
    q = np.column_stack([tab[f"q{c}"] for c in "wxyz"])
    q /= np.linalg.norm(q, axis=1)[:, None]
    return {"t": tab["t"], "p": np.column_stack([tab[f"{a}_m"] for a in ("north", "east", "down")]),
            "R": np.stack([quat_wxyz_to_rot(x) for x in q]), "v": np.column_stack([tab[f"v{a}_mps"] for a in "ned"])}


def to_frame(tr: dict[str, np.ndarray], frame: str) -> dict[str, np.ndarray]:
    if frame == "ned":
        return tr
    E = NED_R_ENU.T  # ENU_R_NED (a permutation with a sign: its own inverse)
    return {"t": tr["t"], "p": tr["p"] @ E.T, "R": E @ tr["R"] @ FRD_R_FLU, "v": tr["v"] @ E.T}


def _tum(tr) -> str:
    q = np.stack([rot_to_quat_wxyz(R) for R in tr["R"]])
    return "".join(f"{t:.9f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {x[1]:.9f} {x[2]:.9f} {x[3]:.9f} {x[0]:.9f}\n"
                   for t, p, x in zip(tr["t"], tr["p"], q))


def _kitti(tr) -> str:
    rows = []
    for p, R in zip(tr["p"], tr["R"]):
        T = np.column_stack([R, p])
        rows.append(" ".join(f"{v:.9e}" for v in T.ravel()) + "\n")
    return "".join(rows)


def export_run(run_dir: str | Path, out: str | Path, fmt: str, frame: str = "enu", dataset: str | Path | None = None,
               *, force: bool = False) -> list[Path]:
    run_dir, out = Path(run_dir), Path(out)
    if fmt not in ("tum", "kitti", "mcap"):
        raise DataError.at("--format", None, None, f"expected tum, kitti or mcap, got {fmt!r}")
    if frame not in ("enu", "ned"):
        raise DataError.at("--frame", None, None, f"expected enu or ned, got {frame!r}")
    found = {STEMS[s]: to_frame(read_run_trajectory(run_dir / f"{s}.csv"), frame)
             for s in STEMS if (run_dir / f"{s}.csv").is_file()}
    if not found:
        raise DataError.at(run_dir, None, None, "no trajectory.csv in the run folder (is this a `fusion run` output?)")
    written: list[Path] = []
    if fmt in ("tum", "kitti"):
        out.mkdir(parents=True, exist_ok=True)
        for name, tr in found.items():
            stem = out / f"{name}_{frame}"
            if fmt == "tum":
                written.append(write_text_atomic(stem.with_suffix(".tum"), _tum(tr)))
            else:
                written.append(write_text_atomic(stem.with_suffix(".kitti.txt"), _kitti(tr)))
                written.append(write_text_atomic(Path(f"{stem}.times.txt"), "".join(f"{t:.9f}\n" for t in tr["t"])))
        return written
    if frame != "enu":
        raise DataError.at("--frame", None, None, "the MCAP export is in ROS conventions: use --frame enu")
    from fusion.tools.ros_write import Msgs, typestore, write_bag

    m = Msgs(typestore(False))
    msgs = []
    for name, tr in found.items():
        for t, p, R, v in zip(tr["t"], tr["p"], tr["R"], tr["v"]):
            vb = R.T @ np.where(np.isfinite(v), v, 0.0)
            msgs.append((f"/fusion/{name}", "nav_msgs/msg/Odometry", float(t),
                         m.odometry(float(t), "map", "base_link", p, rot_to_quat_wxyz(R), vb)))
    if dataset is not None:
        from fusion.tools.dataset import read_dataset

        ds = read_dataset(dataset)
        g = ds.recording.first("gnss")
        if g is not None:
            for i in range(len(g)):
                s = g.sigma_ned_m[i]
                var = (s[1] ** 2, s[0] ** 2, s[2] ** 2) if np.isfinite(s).all() else None
                status = {0: -1, 2: 1, 4: 2}.get(int(g.fix_quality[i]), 0)
                msgs.append(("/fusion/gnss", "sensor_msgs/msg/NavSatFix", float(g.stamp_s[i]),
                             m.navsatfix(float(g.stamp_s[i]), "gnss", g.lat_deg[i], g.lon_deg[i], g.alt_m[i], status, var)))
    msgs.sort(key=lambda r: r[2])
    with atomic_directory(out, overwrite=force) as tmp:
        tmp.rmdir()  # rosbags' writer creates the folder itself
        write_bag(tmp, False, msgs)
    return [out]
