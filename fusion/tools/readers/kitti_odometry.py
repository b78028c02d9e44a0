"""KITTI odometry sequence folder: images, ``calib.txt``, ``poses.txt`` and times.

- Images: ``image_0/``, ``image_l/`` or ``image_2/`` (the first found), PNG, sorted by name.
- ``calib.txt``: ``P0: 3x4`` projection matrix of the (rectified, undistorted) camera; K = P0[:, :3].
- ``poses.txt``: one 3x4 row-major ``world_T_cam0`` per frame, world = the first camera.
- Times: ``times.txt`` or ``times_full_sequence.txt``; only the first N lines (one per image) are used.

Frames: with a camera only, the body is the camera with FRD axes (x = optical z, y = optical x, z = optical
y) and the world is the first body frame (z roughly down, as the KITTI camera is mounted level).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calibration.camera_model import CameraModel, format_camera_yaml
from fusion.core.frames import FRD_R_CAMOPT, rot_to_quat_wxyz
from fusion.core.measurements import CameraStream, GroundTruth, Recording
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, GroundTruthMeta, Sensor, Transform
from fusion.tools.readers.common import read_numeric_rows
from fusion.tools.readers.kitti_gtsam import read_kitti_poses


def _calib_p0(path: Path) -> np.ndarray:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    for i, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            continue
        key, _, rest = s.partition(":") if ":" in s else ("P0", "", s)
        if key.strip() != "P0" and i != 1:
            continue
        parts = rest.split()
        if len(parts) != 12:
            raise DataError.at(path, i, "P0", f"expected 12 numbers, found {len(parts)}")
        try:
            return np.array([float(p) for p in parts]).reshape(3, 4)
        except ValueError:
            raise DataError.at(path, i, "P0", "not a number") from None
    raise DataError.at(path, None, "P0", "no P0 line")


def convert(src: str | Path) -> Dataset:
    root = Path(src)
    img_dir = next((root / d for d in ("image_0", "image_l", "image_2") if (root / d).is_dir()), None)
    if img_dir is None:
        raise DataError.at(root, None, None, "no image_0/, image_l/ or image_2/ folder")
    images = sorted(img_dir.glob("*.png"))
    if not images:
        raise DataError.at(img_dir, None, None, "no PNG images")
    times_path = next((root / n for n in ("times.txt", "times_full_sequence.txt") if (root / n).is_file()), None)
    if times_path is None:
        raise DataError.at(root, None, None, "no times.txt or times_full_sequence.txt")
    t_all = read_numeric_rows(times_path, ("t",), sep=None, header=False, strictly_increasing=0)[:, 0]
    if len(t_all) < len(images):
        raise DataError.at(times_path, None, None, f"{len(t_all)} times for {len(images)} images")
    t = t_all[: len(images)]
    P0 = _calib_p0(root / "calib.txt")
    first = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise DataError.at(images[0], None, None, "cannot decode image")
    cam_model = CameraModel(P0[:, :3].copy(), np.zeros(5), first.shape[1], first.shape[0])
    rels = [f"cam0/{p.name}" for p in images]
    cam = CameraStream(t, np.array(rels, dtype=object), camera_id="cam0")

    gt = None
    poses = root / "poses.txt"
    if poses.is_file():
        R_cam, p_cam = read_kitti_poses(poses)
        if len(p_cam) != len(images):
            raise DataError.at(poses, None, None, f"{len(p_cam)} poses for {len(images)} images")
        # world = first body frame: w_R_b = F R_cam F^T, w_p = F p_cam, with F = FRD_R_CAMOPT
        R_body = np.einsum("ij,njk,lk->nil", FRD_R_CAMOPT, R_cam, FRD_R_CAMOPT)
        p_body = p_cam @ FRD_R_CAMOPT.T
        gt = GroundTruth(t, p_body, rot_to_quat_wxyz(R_body), np.gradient(p_body, t, axis=0))
    body_T_cam = Transform(quat_wxyz=tuple(rot_to_quat_wxyz(FRD_R_CAMOPT)))
    meta = DatasetMeta(
        name=f"kitti-odometry-{root.name}", description="KITTI odometry: monocular grey camera 10 Hz",
        source=str(root), licence="KITTI: CC BY-NC-SA 3.0", master_clock="cam0",
        sensors=[Sensor(id="cam0", kind="camera", file="cam0.csv", calibration="cam0_calibration.yaml",
                        image_dir="cam0", body_T_sensor=body_T_cam, description=f"KITTI {img_dir.name}")],
        ground_truth=GroundTruthMeta(description="KITTI poses; body = camera with FRD axes; world = first body frame")
        if gt is not None else None,
        notes={"frames": "body = camera 0 with FRD axes; world = the first body frame"})
    return Dataset(meta, Recording({"cam0": cam}, gt), files={r: p for r, p in zip(rels, images)},
                   texts={"cam0_calibration.yaml": format_camera_yaml(cam_model)})
