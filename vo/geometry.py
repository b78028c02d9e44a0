"""Two-view geometry (no IO): undistortion of points, relative pose by two backends, triangulation.

Convention: the relative pose ``(R, t)`` maps camera-A coordinates to camera-B: ``X_B = R X_A + t``
(OpenCV's ``recoverPose`` and COLMAP's ``cam2_from_cam1``), with ``|t| = 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera_model import CameraModel
from vo.config import Backend


def undistort_px(pts: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Distorted pixels -> ideal pinhole pixels of the same K (exact inverse of projectPoints, iterated)."""
    if not len(pts):
        return np.zeros((0, 2))
    if not np.any(cam.dist):
        return np.asarray(pts, float).reshape(-1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
    out = cv2.undistortPoints(np.asarray(pts, np.float64).reshape(-1, 1, 2), cam.K, cam.dist, None, None, cam.K, crit)
    return out.reshape(-1, 2)


@dataclass(frozen=True)
class RelativePose:
    R: np.ndarray
    t: np.ndarray  # unit
    inliers: np.ndarray  # bool mask over the input points


def _pinhole(K: np.ndarray):
    import pycolmap

    return pycolmap.Camera(model="PINHOLE", width=int(2 * K[0, 2] + 1), height=int(2 * K[1, 2] + 1),
                           params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def refine(rel: "RelativePose", pa: np.ndarray, pb: np.ndarray, K: np.ndarray) -> "RelativePose":
    """Levenberg-Marquardt on the Sampson error of the inliers (pycolmap ``refine_relative_pose``): the
    RANSAC pose is the best *minimal-sample* model; this is the least-squares one over all inliers."""
    import pycolmap

    cam = _pinhole(K)
    init = pycolmap.Rigid3d(pycolmap.Rotation3d(rel.R), rel.t)
    out = pycolmap.refine_relative_pose(init, cam, np.asarray(pa, float), cam, np.asarray(pb, float), rel.inliers)
    if not out:
        return rel
    pose = out["cam2_from_cam1"]
    t = np.asarray(pose.translation, float)
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) < 1e-9 or t @ rel.t < 0:
        return rel
    return RelativePose(np.asarray(pose.rotation.matrix()), t / np.linalg.norm(t), rel.inliers)


def relative_pose(pa: np.ndarray, pb: np.ndarray, K: np.ndarray, backend: Backend, threshold_px: float,
                  confidence: float, seed: int = 0, refine_pose: bool = True,
                  method: str = "magsac") -> RelativePose | None:
    """Essential matrix with robust estimation, decomposed with the cheirality check, then refined on the
    inliers; None when it fails. ``method`` (OpenCV backend): ``magsac`` (USAC MAGSAC) or ``ransac``."""
    rel = _robust_pose(pa, pb, K, backend, threshold_px, confidence, seed, method)
    if rel is None or not refine_pose:
        return rel
    return refine(rel, pa, pb, K)


def _robust_pose(pa, pb, K, backend, threshold_px, confidence, seed, method="magsac") -> RelativePose | None:
    if len(pa) < 8:
        return None
    if backend == Backend.OPENCV:
        flag = cv2.USAC_MAGSAC if method == "magsac" else cv2.RANSAC
        E, mask = cv2.findEssentialMat(pa, pb, K, flag, confidence, threshold_px)
        if E is None or E.shape != (3, 3):
            return None
        mask = mask.ravel().astype(bool)
        n, R, t, mask_pose = cv2.recoverPose(E, pa, pb, K, mask=mask.astype(np.uint8).reshape(-1, 1))
        inl = mask_pose.ravel() > 0
        if n < 5:
            return None
        return RelativePose(R, t.ravel() / np.linalg.norm(t), inl)
    import pycolmap

    cam = _pinhole(K)
    opts = pycolmap.RANSACOptions()
    opts.max_error = threshold_px
    opts.confidence = confidence
    opts.random_seed = seed
    opts.min_num_trials = 50  # pycolmap's default 1000 minimum costs ~45 ms a pair for no gain at 80 % inliers
    opts.max_num_trials = 2000
    res = pycolmap.estimate_essential_matrix(np.asarray(pa, float), np.asarray(pb, float), cam, cam, opts)
    if not res:
        return None
    pose = res["cam2_from_cam1"]
    t = np.asarray(pose.translation, float)
    return RelativePose(np.asarray(pose.rotation.matrix()), t / np.linalg.norm(t), np.asarray(res["inlier_mask"], bool))


def rotation_compensated_parallax(pa: np.ndarray, pb: np.ndarray, K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Per-point pixel displacement that remains after removing the rotation (``b`` mapped by ``K R^T K^-1``)."""
    H = K @ R.T @ np.linalg.inv(K)
    hb = np.column_stack([pb, np.ones(len(pb))]) @ H.T
    return np.linalg.norm(hb[:, :2] / hb[:, 2:] - pa, axis=1)
