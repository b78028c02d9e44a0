"""Frame and rotation conventions, written once.

- Global frame: NED (north, east, down) local tangent plane at a datum.
- Body frame: FRD (x forward, y right, z down).
- Euler angles: ZYX, yaw psi, pitch theta, roll phi: ``ned_R_body = Rz(psi) Ry(theta) Rx(phi)``.
- Quaternions: Hamilton, stored ``quat_wxyz`` (w first) in this package. TUM files store ``qx qy qz qw``;
  the conversion happens in the TUM writer only.
- ``a_R_b`` maps coordinates in frame b to frame a: ``a_v = a_R_b @ b_v``.

Every function is vectorised: a leading batch dimension is allowed everywhere.
"""

from __future__ import annotations

import math

import numpy as np

# Standard gravity, pointing down (+z in NED). The estimators and the simulator share it.
GRAVITY_MPS2 = 9.80665

# FLU (x forward, y left, z up; ROS base_link, KITTI OXTS) to FRD: flip y and z.
FRD_R_FLU = np.diag([1.0, -1.0, -1.0])
# ENU to NED: swap x/y, flip z.
NED_R_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Optical camera frame (x right, y down, z forward; OpenCV, KITTI, EuRoC) to FRD body axes of a camera
# looking forward: body x = camera z, body y = camera x, body z = camera y.
FRD_R_CAMOPT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi). The one place in the package where angles are wrapped."""
    if isinstance(angle_rad, float):  # scalar fast path (the EKF's inner loop); same result as below
        return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi
    wrapped = (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def rot_x(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def euler_zyx_to_rot(yaw_rad, pitch_rad, roll_rad) -> np.ndarray:
    """``ned_R_body = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def rot_to_euler_zyx(ned_R_body: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_zyx_to_rot`; returns ``[..., (yaw, pitch, roll)]`` in rad.

    Pitch is clipped to [-pi/2, pi/2]; at the gimbal-lock singularity yaw absorbs the whole rotation.
    """
    R = np.asarray(ned_R_body, dtype=float)
    if R.shape == (3, 3):  # one rotation: math on its floats gives the same numbers as the array functions, cheaper
        (r00, _, _), (r10, _, _), (r20, r21, r22) = R.tolist()
        return np.array([math.atan2(r10, r00), -math.asin(min(max(r20, -1.0), 1.0)), math.atan2(r21, r22)])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.stack([yaw, pitch, roll], axis=-1)


def quat_wxyz_to_rot(q: np.ndarray) -> np.ndarray:
    """Hamilton unit quaternion (w, x, y, z) to rotation matrix. The input is normalised first."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rot_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to Hamilton quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):
        q = _rot_to_quat_one(R.tolist())
        if q is not None:
            return np.array(q)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    q = np.empty((R.shape[0], 4))
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], -1)
    case = np.where(tr > diag.max(axis=1), 3, diag.argmax(axis=1))
    for k in range(4):
        m = case == k
        if not m.any():
            continue
        Rm = R[m]
        if k == 3:
            s = 2.0 * np.sqrt(1.0 + tr[m])
            q[m] = np.stack(
                [0.25 * s, (Rm[:, 2, 1] - Rm[:, 1, 2]) / s, (Rm[:, 0, 2] - Rm[:, 2, 0]) / s,
                 (Rm[:, 1, 0] - Rm[:, 0, 1]) / s], -1)
        else:
            i, j, l = k, (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + Rm[:, i, i] - Rm[:, j, j] - Rm[:, l, l])
            v = np.empty((m.sum(), 4))
            v[:, 0] = (Rm[:, l, j] - Rm[:, j, l]) / s
            v[:, 1 + i] = 0.25 * s
            v[:, 1 + j] = (Rm[:, j, i] + Rm[:, i, j]) / s
            v[:, 1 + l] = (Rm[:, l, i] + Rm[:, i, l]) / s
            q[m] = v
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*batch, 4)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def slerp_wxyz(t: np.ndarray, t_ref: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of a quaternion series at times ``t`` (clamped to the ends)."""
    t = np.asarray(t, float)
    idx = np.clip(np.searchsorted(t_ref, t, side="right") - 1, 0, len(t_ref) - 2)
    t0, t1 = t_ref[idx], t_ref[idx + 1]
    u = np.clip((t - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0, 1.0)
    q0, q1 = q_ref[idx], q_ref[idx + 1]
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-8
    s = np.sin(np.where(small, 1.0, theta))
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / s)
    w1 = np.where(small, u, np.sin(u * theta) / s)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (rad) of a rotation matrix, robust near 0 and pi."""
    R = np.asarray(R, float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def _rot_to_quat_one(M: list) -> list[float] | None:
    """:func:`rot_to_quat_wxyz` of one finite matrix (nested lists) in Python floats, the same operations in
    the same order (bit for bit what the array form gives; a per-estimate cost); None when not finite."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = M
    tr = r00 + r11 + r22
    if not math.isfinite(tr + r01 + r02 + r10 + r12 + r20 + r21):
        return None
    d = (r00, r11, r22)
    dm = max(d)
    if tr > dm:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    else:
        i = d.index(dm)
        j, k = (i + 1) % 3, (i + 2) % 3
        v = 1.0 + M[i][i] - M[j][j] - M[k][k]
        if not v > 0.0:  # (not a rotation: the array form's NaN or division by zero)
            return None
        s = 2.0 * math.sqrt(v)
        q = [0.0] * 4
        q[0] = (M[k][j] - M[j][k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (M[j][i] + M[i][j]) / s
        q[1 + k] = (M[k][i] + M[i][k]) / s
    f = -1.0 if q[0] < 0 else 1.0
    q = [v * f for v in q]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [v / n for v in q]
