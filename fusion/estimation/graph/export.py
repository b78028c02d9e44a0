"""Estimates of the graph as trajectories: the document-state covariance, IMU-rate export (no IO)."""

from __future__ import annotations

import gtsam
import numpy as np

from fusion.core.frames import rot_to_euler_zyx, rot_to_quat_wxyz
from fusion.estimation.graph.smoother import Estimate
from fusion.estimation.result import Trajectory


def doc_covariance(R: np.ndarray, cov_pose: np.ndarray | None, cov_vel: np.ndarray | None,
                   cov_cross: np.ndarray | None = None) -> np.ndarray | None:
    """Covariance of ``[P_E, P_N, psi, theta, phi, V_E, V_N]`` from the joint marginal of a Pose3 ([rot,
    trans] in body axes) and a velocity (NED). Position: ``R S_t R^T``; Euler angles: ``E S_rot E^T`` with E
    the body-rate to Euler-rate map (a right perturbation acts like a body rate); ``cov_cross`` (6x3) carries
    the pose-velocity terms (zero when absent, as from batch ``Marginals``)."""
    if cov_pose is None or cov_vel is None:
        return None
    yaw, th, ph = rot_to_euler_zyx(R)
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    E = np.array([[0.0, sp / ct, cp / ct], [0.0, cp, -sp], [1.0, sp * st / ct, cp * st / ct]])  # (psi, theta, phi)
    J = np.zeros((9, 9))
    Rp = R[[1, 0], :]  # E, N rows
    J[0:2, 3:6] = Rp
    J[2:5, 0:3] = E
    J[5:7, 6:9] = np.eye(3)[[1, 0]]
    full = np.zeros((9, 9))
    full[:6, :6] = cov_pose
    full[6:, 6:] = cov_vel
    if cov_cross is not None:
        full[:6, 6:] = cov_cross
        full[6:, :6] = cov_cross.T
    return (J @ full @ J.T)[:7, :7]


def trajectory_of(name: str, ests: list[Estimate], causal: bool, covs: dict | None = None) -> Trajectory:
    t = np.array([e.t for e in ests])
    R = np.array([e.pose.rotation().matrix() for e in ests]).reshape(-1, 3, 3)
    p = np.array([e.pose.translation() for e in ests]).reshape(-1, 3)
    v = np.array([e.velocity for e in ests]).reshape(-1, 3)
    cov = None
    if ests and (covs is not None or ests[0].cov_pose is not None):
        cs = []
        for e, Ri in zip(ests, R):
            cp, cv, cx = (covs.get(e.key, (None, None, None)) if covs is not None
                          else (e.cov_pose, e.cov_vel, e.cov_pose_vel))
            c = doc_covariance(Ri, cp, cv, cx)
            cs.append(c if c is not None else np.full((7, 7), np.nan))
        cov = np.array(cs)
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
