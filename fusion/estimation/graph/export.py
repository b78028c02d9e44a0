"""Estimates of the graph as trajectories: the document-state covariance, IMU-rate export (no IO)."""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fusion.core.frames import rot_to_euler_zyx, rot_to_quat_wxyz
from fusion.estimation.graph.smoother import Estimate
from fusion.estimation.result import Trajectory


def doc_covariances(R: np.ndarray, cov_pose: np.ndarray, cov_vel: np.ndarray,
                    cov_cross: np.ndarray | None = None, euler: np.ndarray | None = None) -> np.ndarray:
    """Covariances of ``[P_E, P_N, psi, theta, phi, V_E, V_N]`` (N, 7, 7) from the joint marginals of a Pose3
    ([rot, trans] in body axes) and a velocity (NED), for N estimates at once (``R`` (N, 3, 3)).

    ``C = J S J^T`` with ``J`` mapping the tangent to the document's state: position ``R`` (E, N rows);
    Euler angles ``E`` the body-rate to Euler-rate map (a right perturbation acts like a body rate); velocity
    the E, N rows. ``cov_cross`` (N, 6, 3) carries the pose-velocity terms (zero when absent, as from batch
    ``Marginals``); ``euler`` (N, 3): ``rot_to_euler_zyx(R)`` when the caller has it already."""
    R = np.asarray(R, float).reshape(-1, 3, 3)
    n = len(R)
    _, th, ph = (rot_to_euler_zyx(R) if euler is None else np.asarray(euler, float).reshape(-1, 3)).T
    if n == 1:  # one estimate (the live path): math on its two angles, the same numbers as the array functions
        t0, p0 = float(th[0]), float(ph[0])
        ct, st, cp, sp = math.cos(t0), math.sin(t0), math.cos(p0), math.sin(p0)
    else:
        ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    J = np.zeros((n, 7, 9))
    J[:, 0:2, 3:6] = R[:, [1, 0], :]  # E, N rows
    J[:, 2, 1], J[:, 2, 2] = sp / ct, cp / ct  # psi_dot
    J[:, 3, 1], J[:, 3, 2] = cp, -sp  # theta_dot
    J[:, 4, 0], J[:, 4, 1], J[:, 4, 2] = 1.0, sp * st / ct, cp * st / ct  # phi_dot
    J[:, 5, 7], J[:, 6, 6] = 1.0, 1.0  # V_E, V_N
    full = np.zeros((n, 9, 9))
    full[:, :6, :6] = cov_pose
    full[:, 6:, 6:] = cov_vel
    if cov_cross is not None:
        full[:, :6, 6:] = cov_cross
        full[:, 6:, :6] = np.swapaxes(cov_cross, 1, 2)
    return np.einsum("nij,njk,nlk->nil", J, full, J)


def doc_covariance(R: np.ndarray, cov_pose: np.ndarray | None, cov_vel: np.ndarray | None,
                   cov_cross: np.ndarray | None = None, euler: np.ndarray | None = None) -> np.ndarray | None:
    """:func:`doc_covariances` of one estimate (None when a marginal is missing)."""
    if cov_pose is None or cov_vel is None:
        return None
    return doc_covariances(R[None], cov_pose[None], cov_vel[None], None if cov_cross is None else cov_cross[None],
                           None if euler is None else euler[None])[0]


def trajectory_of(name: str, ests: list[Estimate], causal: bool, covs: dict | None = None) -> Trajectory:
    t = np.array([e.t for e in ests])
    R = np.array([e.pose.rotation().matrix() for e in ests]).reshape(-1, 3, 3)
    p = np.array([e.pose.translation() for e in ests]).reshape(-1, 3)
    v = np.array([e.velocity for e in ests]).reshape(-1, 3)
    cov = None
    if ests and (covs is not None or ests[0].cov_pose is not None):
        marg = [covs.get(e.key, (None, None, None)) if covs is not None else (e.cov_pose, e.cov_vel, e.cov_pose_vel)
                for e in ests]
        cov = np.full((len(ests), 7, 7), np.nan)
        have = np.array([m[0] is not None and m[1] is not None for m in marg])
        if have.any():
            idx = np.flatnonzero(have)
            cross = [marg[i][2] for i in idx]
            cx = np.array([c if c is not None else np.zeros((6, 3)) for c in cross])
            cov[idx] = doc_covariances(R[idx], np.array([marg[i][0] for i in idx]), np.array([marg[i][1] for i in idx]), cx)
    return Trajectory(name, t, p, rot_to_quat_wxyz(R) if len(R) else np.zeros((0, 4)), v, cov, causal)


def at_imu_rate(ests: list[Estimate], imu, params: gtsam.PreintegrationCombinedParams) -> list[Estimate]:
    """Estimates at every IMU sample: each keyframe's state propagated by the IMU preintegrated from it with
    its own bias, up to the next keyframe (so the export is continuous at keyframes up to the correction)."""
    ts, acc, gyr = imu.stamp_s, imu.accel_mps2, imu.gyro_radps
    out: list[Estimate] = []
    for n, e in enumerate(ests):
        t_end = ests[n + 1].t if n + 1 < len(ests) else float(ts[-1]) + 1e-9
        out.append(e)
        pim = gtsam.PreintegratedCombinedMeasurements(params, e.bias)
        nav0 = gtsam.NavState(e.pose, e.velocity)
        j = int(np.searchsorted(ts, e.t, side="right"))
        t_prev = e.t
        while j < len(ts) and ts[j] < t_end - 1e-9:
            pim.integrateMeasurement(acc[j - 1], gyr[j - 1], ts[j] - t_prev)
            nav = pim.predict(nav0, e.bias)
            out.append(Estimate(float(ts[j]), e.key, nav.pose(), np.asarray(nav.velocity()), e.bias))
            t_prev = ts[j]
            j += 1
    return out


def first_per_keyframe(ests: list[Estimate]) -> list[Estimate]:
    """The first filtered estimate of each keyframe, in keyframe order: the one delivered when the keyframe
    was made. A keyframe is re-estimated when a later-arriving fix attaches to it; with
    ``graph.keyframe_at_gnss`` false that fix is stamped *after* the keyframe, so the re-estimate would not be
    causal for the keyframe's time. (The previous docstring said "the last" while the code kept the first.)"""
    first: dict[int, Estimate] = {}
    for e in ests:
        first.setdefault(e.key, e)
    return [first[k] for k in sorted(first)]
