"""``fusion vo``: run the monocular VO over a dataset's camera stream; read and write its outputs.

Outputs (in ``--out``):

- ``vo_trajectory.tum``: camera poses at the keyframes, world = the first camera frame, arbitrary scale;
- ``vo_body.tum``: the body poses through the camera extrinsic, in the first body frame, VO scale (what
  ``fusion evaluate --align sim3 --free-frame`` compares with a dataset's ``ground_truth.tum``);
- ``vo_trajectory.csv``: the document's absolute form ``[P_CAM,E, P_CAM,N, psi_CAM, theta_CAM, phi_CAM]`` of the
  body (through the camera-to-body extrinsic), in the first body frame taken as level NED, VO scale;
- ``vo_measurements.csv``: relative motions between keyframes (what the estimators consume);
- ``vo_quality.csv``: one row per frame (status, tracks, inliers, parallax, scale ratio, timings).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from calibration.camera_model import read_camera_yaml
from fusion.core.frames import FRD_R_CAMOPT, quat_wxyz_to_rot, rot_to_euler_zyx, rot_to_quat_wxyz
from fusion.core.measurements import CameraStream, VoMeasurement, vo_covariance
from fusion.errors import DataError
from fusion.fileio.atomic import write_text_atomic
from fusion.tools.dataset import Dataset, SensorKind
from fusion.tools.table import Column, format_table, read_table
from fusion.tools.tum import format_tum
from vo.config import VoConfig
from vo.odometry import STATUSES, MonoVO, VoResult

log = logging.getLogger("fusion.vo")


def camera_of(ds: Dataset, camera_id: str | None = None):
    cams = [s for s in ds.meta.sensors if s.kind == SensorKind.CAMERA and (camera_id is None or s.id == camera_id)]
    if not cams:
        raise DataError.at(ds.root or Path("."), None, "sensors", "the dataset has no camera stream"
                           + (f" {camera_id}" if camera_id else ""))
    return cams[0]


def body_R_cam(sensor) -> np.ndarray:
    q = sensor.body_T_sensor.quat_wxyz
    return quat_wxyz_to_rot(np.asarray(q, float)) if q != (1.0, 0.0, 0.0, 0.0) else FRD_R_CAMOPT


def run_vo(ds: Dataset, cfg: VoConfig, camera_id: str | None = None,
           progress: Callable[[float], None] | None = None, on_frame=None) -> tuple[VoResult, object]:
    """Run the VO over every frame of the camera stream; ``on_frame(i, image, quality, vo)`` for viewers."""
    sensor = camera_of(ds, camera_id)
    cam = read_camera_yaml(ds.root / sensor.calibration)
    stream: CameraStream = ds.recording.streams[sensor.id]
    vo = MonoVO(cam, cfg, sensor.id)
    n = len(stream)
    for i in range(n):
        img = cv2.imread(str(ds.root / stream.image_path[i]), cv2.IMREAD_GRAYSCALE)
        q = vo.process(float(stream.stamp_s[i]), img)
        if on_frame is not None:
            on_frame(i, img, q, vo)
        if progress is not None and (i % 10 == 0 or i == n - 1):
            progress((i + 1) / n)
    for note in skipped_frame_notes(vo.out.quality, stream.image_path):
        log.warning(note)
    return vo.out, sensor


SKIPPED = ("unreadable", "wrong_size", "blank", "repeated_frame")
"""Frame statuses the VO skips (the image is not used): counted in :func:`skipped_frame_notes`."""


def skipped_frame_notes(quality, image_paths) -> list[str]:
    """One line per kind of skipped frame: how many, which files (the first few). ``run_vo`` logs these on the
    ``fusion.vo`` logger (the CLI prints them as notes); reports can list them."""
    notes = []
    for status in SKIPPED:
        idx = [i for i, q in enumerate(quality) if q.status == status]
        if idx:
            names = ", ".join(str(image_paths[i]) for i in idx[:3]) + (", ..." if len(idx) > 3 else "")
            notes.append(f"VO skipped {len(idx)} of {len(quality)} frames as {status} "
                         f"({STATUSES[status].split(': ')[0]}): {names}")
    return notes


# ------------------------------------------------------------------------------------------------- files
MEAS_COLUMNS = ["t0", "t1", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "unit_direction", "sigma_rot_rad",
                "sigma_dir_rad", "tracked", "inlier_ratio", "parallax_px", "status"]


def measurements_table(ms: list[VoMeasurement]) -> str:
    def col(f):
        return np.array([f(m) for m in ms]) if ms else np.zeros(0)

    cov = [np.asarray(m.covariance).reshape(6, 6) if m.covariance else np.full((6, 6), np.nan) for m in ms]
    length = [max(float(np.linalg.norm(m.c0_t_c1)), 1e-12) for m in ms]
    cols = {"t0": col(lambda m: m.stamp_from_s), "t1": col(lambda m: m.stamp_s),
            **{f"q{c}": col(lambda m, k=k: m.c0_q_c1[k]) for k, c in enumerate("wxyz")},
            **{f"t{c}": col(lambda m, k=k: m.c0_t_c1[k]) for k, c in enumerate("xyz")},
            "unit_direction": col(lambda m: int(m.unit_direction)),
            "sigma_rot_rad": np.array([np.sqrt(c[0, 0]) for c in cov]),
            "sigma_dir_rad": np.array([np.sqrt(c[3, 3]) / n for c, n in zip(cov, length)]),
            "tracked": col(lambda m: m.num_tracked), "inlier_ratio": col(lambda m: m.inlier_ratio),
            "parallax_px": col(lambda m: m.parallax_px), "status": np.array([m.status for m in ms], dtype=object)}
    fmt = {"t0": ".9f", "t1": ".9f", **{f"q{c}": ".12f" for c in "wxyz"}, **{f"t{c}": ".9g" for c in "xyz"},
           "unit_direction": ".0f", "tracked": ".0f", "status": "s"}
    return format_table(cols, MEAS_COLUMNS, fmt)


def read_vo_measurements(path: str | Path, camera_id: str = "cam0") -> list[VoMeasurement]:
    path = Path(path)
    if path.is_dir():
        path = path / "vo_measurements.csv"
    cols = [Column("t0"), Column("t1"), *[Column(f"q{c}", lo=-1.000001, hi=1.000001) for c in "wxyz"],
            *[Column(f"t{c}") for c in "xyz"], Column("unit_direction", kind="int", lo=0, hi=1),
            Column("sigma_rot_rad", lo=0, nullable=True), Column("sigma_dir_rad", lo=0, nullable=True),
            Column("tracked", kind="int", lo=0), Column("inlier_ratio", lo=0, hi=1, nullable=True),
            Column("parallax_px", lo=0, nullable=True), Column("status", kind="str")]
    tab = read_table(path, cols, time_column="t1")
    out = []
    for i in range(len(tab)):
        t = np.array([tab["tx"][i], tab["ty"][i], tab["tz"][i]])
        cov = vo_covariance(float(tab["sigma_rot_rad"][i]), float(tab["sigma_dir_rad"][i]), t)
        out.append(VoMeasurement(float(tab["t0"][i]), float(tab["t1"][i]),
                                 tuple(float(tab[f"q{c}"][i]) for c in "wxyz"), tuple(map(float, t)),
                                 bool(tab["unit_direction"][i]), cov,
                                 int(tab["tracked"][i]), float(tab["inlier_ratio"][i]), float(tab["parallax_px"][i]),
                                 str(tab["status"][i]), camera_id))
    return out


def quality_table(res: VoResult) -> str:
    fields = ["t", "status", "keyframe", "tracked", "new_features", "flow_px", "inliers", "inlier_ratio",
              "parallax_px", "scale_ratio", "scale_points", "exposure_change", "ms_track", "ms_geometry", "ms_detect"]
    cols = {f: np.array([getattr(q, f) for q in res.quality], dtype=object if f == "status" else float) for f in fields}
    for f in ("keyframe", "tracked", "new_features", "inliers", "scale_points", "exposure_change"):
        cols[f] = cols[f].astype(int)
    fmt = {"t": ".9f", "status": "s", **{f: ".0f" for f in ("keyframe", "tracked", "new_features", "inliers",
                                                         "scale_points", "exposure_change")},
           **{f: ".3f" for f in ("ms_track", "ms_geometry", "ms_detect")}}
    return format_table(cols, fields, fmt)


def body_trajectory(res: VoResult, b_R_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keyframe times, body positions and ``b0_R_bk`` in the first body frame, through the camera extrinsic
    (the camera centre taken as the body origin), VO scale."""
    if not res.poses_t:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3))
    return np.array(res.poses_t), np.array(res.poses_p) @ b_R_c.T, b_R_c @ np.array(res.poses_R) @ b_R_c.T


def document_form(res: VoResult, b_R_c: np.ndarray) -> str:
    """``[P_E, P_N, psi, theta, phi]`` of the body in the first body frame (taken as level NED), VO scale."""
    t, p_body, R_body = body_trajectory(res, b_R_c)
    e = np.degrees(rot_to_euler_zyx(R_body)) if len(t) else np.zeros((0, 3))
    cols = {"t": t, "p_e": p_body[:, 1], "p_n": p_body[:, 0], "psi_deg": e[:, 0], "theta_deg": e[:, 1],
            "phi_deg": e[:, 2]}
    return format_table(cols, list(cols), {"t": ".9f"})


def write_vo_outputs(out: Path, res: VoResult, b_R_c: np.ndarray, source: dict | None = None) -> list[Path]:
    """The files of ``fusion vo``; ``source`` (:func:`vo_fingerprint`) is written as ``vo_source.json``, so
    that ``fusion run`` can reuse the output."""
    out.mkdir(parents=True, exist_ok=True)
    (out / VO_SOURCE).unlink(missing_ok=True)  # (our own marker: the folder is not reusable while rewritten)
    q = rot_to_quat_wxyz(np.array(res.poses_R)) if res.poses_R else np.zeros((0, 4))
    p = np.array(res.poses_p) if res.poses_p else np.zeros((0, 3))
    tb, pb, Rb = body_trajectory(res, b_R_c)
    qb = rot_to_quat_wxyz(Rb) if len(tb) else np.zeros((0, 4))
    files = [write_text_atomic(out / "vo_trajectory.tum", format_tum(np.array(res.poses_t), p, q)),
             write_text_atomic(out / "vo_body.tum", format_tum(tb, pb, qb)),
             write_text_atomic(out / "vo_trajectory.csv", document_form(res, b_R_c)),
             write_text_atomic(out / "vo_measurements.csv", measurements_table(res.measurements)),
             write_text_atomic(out / "vo_quality.csv", quality_table(res))]
    if source is not None:  # last: the folder is complete
        import json

        files.append(write_text_atomic(out / VO_SOURCE, json.dumps(source, indent=2) + "\n"))
    return files


# ------------------------------------------------------------------------------------- reusing an output
VO_SOURCE = "vo_source.json"  # what a `fusion vo` output was computed from (dataset, camera, frames, vo config)


def vo_fingerprint(ds: Dataset, cfg: VoConfig, camera_id: str | None = None) -> dict:
    """What a VO output depends on: the camera's frames (times and image files: names, sizes, mtimes), its
    calibration file and the ``vo`` config. Two equal fingerprints give the same measurements."""
    import hashlib
    import json

    sensor = camera_of(ds, camera_id)
    stream: CameraStream = ds.recording.streams[sensor.id]
    h = hashlib.sha256(np.ascontiguousarray(stream.stamp_s, dtype=float).tobytes())
    for p in [*map(str, stream.image_path), str(sensor.calibration)]:
        f = ds.root / p
        st = f.stat() if f.exists() else None
        h.update(f"{p}:{st.st_size if st else -1}:{st.st_mtime_ns if st else -1};".encode())
    cfg_hash = hashlib.sha256(json.dumps(cfg.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()
    return {"dataset": str(Path(ds.root).resolve()), "camera": sensor.id, "frames": len(stream),
            "frames_sha256": h.hexdigest(), "vo_config_sha256": cfg_hash}


def default_vo_dir(root: str | Path) -> Path:
    """Where ``fusion run`` and ``fusion compare`` look for a ``fusion vo`` output of a dataset: the sibling
    folder ``<dataset>-vo`` (``fusion vo out/simcam --out out/simcam-vo``)."""
    root = Path(root)
    return root.parent / f"{root.name}-vo"


def find_vo_output(ds: Dataset, cfg: VoConfig) -> tuple[Path | None, str]:
    """A reusable ``fusion vo`` output of this dataset in :func:`default_vo_dir`: ``(folder, "")`` when its
    fingerprint matches, else ``(None, why not)``."""
    import json

    d = default_vo_dir(ds.root)
    src = d / VO_SOURCE
    if not (d / "vo_measurements.csv").is_file():
        return None, f"no fusion vo output in {d}"
    if not src.is_file():
        return None, f"{d} has no {VO_SOURCE} (written by fusion vo since this version)"
    try:
        old = json.loads(src.read_text())
    except (OSError, ValueError):
        return None, f"{src} unreadable"
    new = vo_fingerprint(ds, cfg)
    diff = [k for k in ("camera", "frames", "frames_sha256", "vo_config_sha256") if old.get(k) != new.get(k)]
    if diff:
        what = {"camera": "another camera", "frames": "other frames", "frames_sha256": "other images",
                "vo_config_sha256": "another vo config"}
        return None, f"{d} was computed from {', '.join(dict.fromkeys(what[k] for k in diff))}"
    return d, ""


def read_vo_quality(path: str | Path) -> list | None:
    """``vo_quality.csv`` of a ``fusion vo`` folder (or next to a ``vo_measurements.csv``), None when absent."""
    from vo.odometry import FrameQuality

    path = Path(path)
    f = (path if path.is_dir() else path.parent) / "vo_quality.csv"
    if not f.is_file():
        return None
    ints = ("keyframe", "tracked", "new_features", "inliers", "scale_points", "exposure_change")
    cols = [Column("t"), Column("status", kind="str"),
            *[Column(n, kind="int", lo=0) for n in ints],
            *[Column(n, nullable=True) for n in ("flow_px", "inlier_ratio", "parallax_px", "scale_ratio", "ms_track",
                                                 "ms_geometry", "ms_detect")]]
    tab = read_table(f, cols, time_column="t")
    out = []
    for i in range(len(tab)):
        kw = {n: int(tab[n][i]) for n in ints}
        kw["keyframe"], kw["exposure_change"] = bool(kw["keyframe"]), bool(kw["exposure_change"])
        out.append(FrameQuality(float(tab["t"][i]), str(tab["status"][i]),
                                **kw, **{n: float(tab[n][i]) for n in ("flow_px", "inlier_ratio", "parallax_px",
                                                                       "scale_ratio", "ms_track", "ms_geometry",
                                                                       "ms_detect")}))
    return out
