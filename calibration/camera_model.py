"""Pinhole camera with OpenCV radial-tangential distortion, stored as an OpenCV FileStorage YAML.

The file uses the keys of OpenCV's own calibration output (``left_intrinsics.yml``): ``camera_matrix``,
``distortion_coefficients`` (k1, k2, p1, p2[, k3]), ``image_width``, ``image_height`` and, when the file
comes from a calibration, ``avg_reprojection_error`` (RMS, px). ``cv2.FileStorage`` reads and writes it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fusion.errors import DataError
from fusion.fileio.atomic import write_text_atomic


@dataclass(frozen=True)
class CameraModel:
    """``K`` (3x3) [px], ``dist`` = (k1, k2, p1, p2[, k3]) [-], image size [px]."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms_px: float = float("nan")

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def colmap_string(self) -> str:
        """COLMAP camera model string (OPENCV model: fx fy cx cy k1 k2 p1 p2)."""
        d = np.zeros(4)
        d[: min(4, len(self.dist))] = self.dist[:4]
        params = [self.fx, self.fy, self.cx, self.cy, *d]
        return f"OPENCV {self.width} {self.height} " + " ".join(f"{p:.10g}" for p in params)

    def resized(self, width: int, height: int) -> "CameraModel":
        """The camera of this image resized to ``width`` x ``height`` (as ``cv2.resize`` maps pixel centres:
        ``u' = (u + 0.5) * s - 0.5`` with ``s = width / self.width``)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraModel(K, self.dist.copy(), int(width), int(height), self.rms_px)


def read_camera_yaml(path: str | Path) -> CameraModel:
    path = Path(path)
    if not path.is_file():
        raise DataError.at(path, None, None, "camera calibration file not found")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise DataError.at(path, None, None, "not an OpenCV FileStorage file")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
        rms_node = fs.getNode("avg_reprojection_error")
        rms = rms_node.real() if not rms_node.empty() else float("nan")
    finally:
        fs.release()
    if K is None or K.shape != (3, 3):
        raise DataError.at(path, None, "camera_matrix", "missing or not 3x3")
    if dist is None:
        raise DataError.at(path, None, "distortion_coefficients", "missing")
    if not (w > 0 and h > 0):
        raise DataError.at(path, None, "image_width", "image_width and image_height must be positive")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError.at(path, None, "camera_matrix", "focal lengths must be positive and finite")
    return CameraModel(K.astype(float), dist.astype(float).ravel(), int(w), int(h), float(rms))


def format_camera_yaml(cam: CameraModel, extra: dict[str, float | np.ndarray] | None = None) -> str:
    fs = cv2.FileStorage("camera.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(cam.width))
    fs.write("image_height", int(cam.height))
    fs.write("camera_matrix", np.asarray(cam.K, float))
    fs.write("distortion_coefficients", np.asarray(cam.dist, float).reshape(1, -1))
    if np.isfinite(cam.rms_px):
        fs.write("avg_reprojection_error", float(cam.rms_px))
    for k, v in (extra or {}).items():
        fs.write(k, v)
    fs.write("colmap_camera", cam.colmap_string())
    return fs.releaseAndGetString()


def write_camera_yaml(path: str | Path, cam: CameraModel, extra=None) -> Path:
    return write_text_atomic(path, format_camera_yaml(cam, extra))
