"""Synthetic monocular VO measurements from the ground truth (no IO).

A stand-in for the camera chain until the renderer and the VO module exist: relative camera motion between
frames ``1 / rate_hz`` apart, with rotation noise (``sigma_rot_deg`` per axis) and direction noise
(``sigma_dir_deg``), translation reported as a unit vector (mono VO has no scale). At standstill the
translation is zero (no direction), as a real VO would flag it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.core.frames import FRD_R_CAMOPT, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.core.measurements import GroundTruth, VoMeasurement


def synthetic_vo(gt: GroundTruth, rate_hz: float, sigma_rot_deg: float, sigma_dir_deg: float,
                 rng: np.random.Generator, body_R_cam: np.ndarray = FRD_R_CAMOPT,
                 gaps: tuple[tuple[float, float], ...] = ()) -> list[VoMeasurement]:
    step = max(int(round(1.0 / (rate_hz * np.median(np.diff(gt.stamp_s))))), 1)
    idx = np.arange(0, len(gt), step)
    out = []
    R = quat_wxyz_to_rot(gt.ned_q_body)
    for a, b in zip(idx[:-1], idx[1:]):
        t0, t1 = float(gt.stamp_s[a]), float(gt.stamp_s[b])
        if any(g0 <= t1 and t0 < g1 for g0, g1 in gaps):
            continue
        dR = R[a].T @ R[b] @ Rotation.from_rotvec(rng.normal(0, np.radians(sigma_rot_deg), 3)).as_matrix()
        d = R[a].T @ (gt.ned_p_body[b] - gt.ned_p_body[a])
        n = np.linalg.norm(d)
        if n > 0.05:
            u = d / n
            perp = rng.normal(0, np.radians(sigma_dir_deg), 3)
            u = u + perp - (perp @ u) * u
            u /= np.linalg.norm(u)
        else:
            u = np.zeros(3)
        c_R = body_R_cam.T @ dR @ body_R_cam
        out.append(VoMeasurement(t0, t1, tuple(rot_to_quat_wxyz(c_R)), tuple(body_R_cam.T @ u), True, (),
                                 200, 0.9, 10.0, "ok"))
    return out
