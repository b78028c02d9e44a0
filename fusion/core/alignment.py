"""Least-squares alignment of point sets (Umeyama 1991, "Least-squares estimation of transformation
parameters between two point patterns", IEEE TPAMI 13(4)). Equation numbers refer to that paper."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Similarity:
    """``dst ~= scale * R @ src + t``."""

    R: np.ndarray
    t: np.ndarray
    scale: float = 1.0

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(p) @ self.R.T + self.t


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = False, yaw_only: bool = False) -> Similarity:
    """Rotation (and scale) and translation minimising ``sum |dst - (s R src + t)|^2``.

    ``yaw_only`` restricts R to a rotation about the z axis (the 4-DOF alignment of GNSS/INS and VIO).
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError("umeyama needs two (N>=3, 3) arrays of equal shape")
    mu_s, mu_d = src.mean(0), dst.mean(0)  # eqs. (34), (35)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.mean(np.sum(xs**2, axis=1))  # eq. (36)
    if yaw_only:
        # Rotation about z only: maximise sum over points of the 2-D cross-correlation.
        a = np.sum(xs[:, 0] * xd[:, 0] + xs[:, 1] * xd[:, 1])
        b = np.sum(xs[:, 0] * xd[:, 1] - xs[:, 1] * xd[:, 0])
        yaw = np.arctan2(b, a)
        c, s_ = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        scale = float(np.sum(xd * (xs @ R.T)) / len(src) / var_s) if with_scale else 1.0
        return Similarity(R, mu_d - scale * R @ mu_s, scale)
    sigma = xd.T @ xs / len(src)  # eq. (38)
    U, d, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # eq. (39): reflection -> flip the smallest axis
        S[2, 2] = -1.0
    R = U @ S @ Vt  # eq. (40)
    scale = float(np.trace(np.diag(d) @ S) / var_s) if with_scale else 1.0  # eq. (42)
    t = mu_d - scale * R @ mu_s  # eq. (41)
    return Similarity(R, t, scale)
