"""Camera pre-processing (seed, "Camera pre-processing"): RGB to grey and downsampling.

Downsampling by an integer factor uses area averaging (``cv2.INTER_AREA``, the anti-aliased choice); the
camera intrinsics are scaled to match with :meth:`calibration.camera_model.CameraModel.resized`.
"""

from __future__ import annotations

import cv2
import numpy as np

from calibration.camera_model import CameraModel


def to_grey(image: np.ndarray) -> np.ndarray:
    """BGR (OpenCV's order), BGRA or already-grey image to single-channel uint8/float grey."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"unsupported image shape {image.shape}")


def downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Shrink by an integer ``factor`` with area averaging (factor 1 returns the input)."""
    if factor < 1:
        raise ValueError("downsample factor must be >= 1")
    if factor == 1:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, (w // factor, h // factor), interpolation=cv2.INTER_AREA)


def preprocess_image(image: np.ndarray, camera: CameraModel, *, grey: bool = True,
                     factor: int = 1) -> tuple[np.ndarray, CameraModel]:
    """Grey + downsample an image and return the camera model that matches the result."""
    if image.shape[1] != camera.width or image.shape[0] != camera.height:
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, calibration is {camera.width}x{camera.height}")
    out = to_grey(image) if grey else image
    out = downsample(out, factor)
    return out, camera.resized(out.shape[1], out.shape[0])
