"""Odometry as body-frame displacements (issue 16): the shared model ``body_displacement`` and its Jacobians
(numeric), the graph's between factor and the EKF's clone row built on it, the twist integration against an
analytic arc, the odometry pose through the dataset files, and the GNSS-free drift on a short skid-steer drive."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from fusion.core.frames import euler_zyx_to_rot, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.estimation.ekf import N_CLONE, N_STATE, EkfSensorFusion
from fusion.estimation.graph.factors import body_displacement_factor
from fusion.estimation.models import body_displacement, integrate_body_velocity, odometry_pose_displacement


def _exp(w):
    return gtsam.Rot3.Expmap(np.asarray(w, float)).matrix()


def test_body_displacement_jacobians_numeric():
    """``h = R_i^T (p_j - p_i)``: the analytic Jacobians (right rotation perturbation, positions) against
    central differences, to 1e-8."""
    rng = np.random.default_rng(3)
    R = euler_zyx_to_rot(0.8, 0.1, -0.05)
    pi, pj = rng.normal(size=3), rng.normal(size=3) + 2.0
    h, J_rot, J_pi, J_pj = body_displacement(R, pi, pj)
    np.testing.assert_allclose(h, R.T @ (pj - pi), atol=1e-15)
    eps = 1e-6
    num = np.zeros((3, 9))
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        num[:, k] = (body_displacement(R @ _exp(e), pi, pj)[0] - body_displacement(R @ _exp(-e), pi, pj)[0]) / (2 * eps)
        num[:, 3 + k] = (body_displacement(R, pi + e, pj)[0] - body_displacement(R, pi - e, pj)[0]) / (2 * eps)
        num[:, 6 + k] = (body_displacement(R, pi, pj + e)[0] - body_displacement(R, pi, pj - e)[0]) / (2 * eps)
    np.testing.assert_allclose(np.hstack([J_rot, J_pi, J_pj]), num, atol=1e-8)


def test_graph_factor_matches_nonlinear_model():
    """The graph's linearised between factor: its error at perturbed poses equals the nonlinear model's
    whitened squared residual to first order (ratio within 1e-3 for 1e-4 perturbations), and it is invariant
    to a common translation (the odom frame's origin does not matter)."""
    pi = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.05, -0.03), np.array([1.0, 2.0, 0.3]))
    pj = gtsam.Pose3(gtsam.Rot3.Ypr(0.75, 0.04, -0.02), np.array([1.5, 2.4, 0.31]))
    d, cov = np.array([0.6, -0.05, 0.01]), np.diag([1e-4, 4e-4, 9e-4])
    f = body_displacement_factor(1, 2, pi, pj, d, cov)
    W = np.linalg.inv(np.linalg.cholesky(cov))
    rng = np.random.default_rng(0)
    for _ in range(5):
        dx = rng.normal(size=12) * 1e-4
        qi, qj = pi.retract(dx[:6]), pj.retract(dx[6:])
        v = gtsam.Values()
        v.insert(1, qi)
        v.insert(2, qj)
        h = body_displacement(qi.rotation().matrix(), qi.translation(), qj.translation())[0]
        want = 0.5 * float(np.sum((W @ (h - d)) ** 2))
        assert f.error(v) == pytest.approx(want, rel=1e-3)
    shift = np.array([3.0, -1.0, 0.5])
    v, w = gtsam.Values(), gtsam.Values()
    v.insert(1, pi)
    v.insert(2, pj)
    w.insert(1, gtsam.Pose3(pi.rotation(), pi.translation() + shift))
    w.insert(2, gtsam.Pose3(pj.rotation(), pj.translation() + shift))
    assert f.error(w) == pytest.approx(f.error(v), rel=1e-12)


def test_ekf_clone_row_jacobian_numeric():
    """The EKF's odometry row (forward, right displacement since the clone, in the clone's heading frame):
    its H against central differences of h over the whole state with clone, to 1e-7; and the update pulls
    the position toward the measured displacement."""
    ekf = EkfSensorFusion(1e-4, 1e-3)
    ekf.initialization(np.array([3.0, 4.0, 0.6, 0.02, -0.01, 0.5, 0.8]), np.full(N_STATE, 0.1))
    ekf.clone()
    for _ in range(100):  # 1 s of driving since the clone (the covariance of the displacement grows)
        ekf.predict(np.array([0.0, 0.0, 0.05]), np.array([0.1, 0.0, -9.80665]), 0.01)

    def h_of(x):
        return body_displacement(euler_zyx_to_rot(x[9], 0.0, 0.0), np.array([x[8], x[7], 0.0]),
                                 np.array([x[1], x[0], 0.0]))[0][:2]

    captured = {}
    orig = ekf._update

    def spy(z, h, H, R, gate, **kw):
        captured.update(h=h, H=H)
        return orig(z, h, H, R, gate, **kw)

    ekf._update = spy
    x0 = ekf.x.copy()
    assert np.linalg.norm(h_of(x0)) > 0.5
    rec = ekf.update_odometry_displacement(h_of(x0) + [0.05, -0.02], np.array([0.01, 0.01]), 1e9)
    assert rec.accepted and rec.dof == 2 and rec.sensor == "body_velocity"
    np.testing.assert_allclose(captured["h"], h_of(x0), atol=1e-14)
    eps = 1e-6
    num = np.zeros((2, N_STATE + N_CLONE))
    for k in range(N_STATE + N_CLONE):
        e = np.zeros(N_STATE + N_CLONE)
        e[k] = eps
        num[:, k] = (h_of(x0 + e) - h_of(x0 - e)) / (2 * eps)
    np.testing.assert_allclose(captured["H"], num, atol=1e-7)
    z = h_of(x0) + [0.05, -0.02]
    assert np.linalg.norm(z - h_of(ekf.x)) < 0.5 * np.linalg.norm(z - h_of(x0))  # pulled toward it


def test_integrate_body_velocity_arc():
    """A constant forward speed 1 m/s and yaw rate 0.5 rad/s for 1 s: the integrated body-frame displacement
    is the arc chord ``(sin wT, 1 - cos wT) / w`` (FRD: a positive yaw rate turns right) to 2e-4 m with odometry
    at 20 Hz and the gyro at 200 Hz; the covariance is the trapezoid weights' ``sum w^2 sigma^2``."""
    w, T = 0.5, 1.0
    ts = np.arange(-0.1, 1.2, 0.05)
    v = np.tile([1.0, 0.0, 0.0], (len(ts), 1))
    sig = np.tile([0.05, 0.02, 0.02], (len(ts), 1))
    imu_t = np.arange(-0.1, 1.2, 0.005)
    gyro = np.tile([0.0, 0.0, w], (len(imu_t), 1))
    d, cov = integrate_body_velocity(ts, v, sig, 0.0, T, imu_t, gyro)
    np.testing.assert_allclose(d, [np.sin(w * T) / w, (1 - np.cos(w * T)) / w, 0.0], atol=2e-4)
    h = 0.05
    n = round(T / h) + 1  # samples on [0, T], the two end ones with half a step
    var_x = 0.05**2 * (h**2 * (n - 2) + 2 * (h / 2) ** 2)
    assert np.trace(cov[:2, :2]) == pytest.approx(var_x + 0.02**2 * (h**2 * (n - 2) + 2 * (h / 2) ** 2), rel=1e-9)
    assert integrate_body_velocity(ts, v, sig, 0.0, 2.0, imu_t, gyro) is None  # samples end before t1


def test_odometry_pose_displacement_is_frame_free():
    """The displacement between two odometry poses does not change when the odom frame is moved and turned
    (the arbitrary origin and yaw of REP-105's odom frame)."""
    Ra, Rb = euler_zyx_to_rot(0.3, 0.02, 0.01), euler_zyx_to_rot(0.5, 0.01, 0.0)
    pa, pb = np.array([1.0, 2.0, 0.0]), np.array([1.8, 2.5, 0.05])
    d = odometry_pose_displacement(rot_to_quat_wxyz(Ra), pa, pb)
    M, off = euler_zyx_to_rot(2.0, 0.0, 0.0), np.array([100.0, -50.0, 3.0])
    d2 = odometry_pose_displacement(rot_to_quat_wxyz(M @ Ra), M @ pa + off, M @ pb + off)
    np.testing.assert_allclose(d2, d, atol=1e-12)
    np.testing.assert_allclose(d, Ra.T @ (pb - pa), atol=1e-12)


def with_odometry_pose(ds, yaw0: float = 1.0, offset=(5.0, -3.0, 0.2)):
    """The dataset with an odometry pose on its body-velocity stream: the (noisy) twist integrated with the
    true attitude, in an odom frame turned by ``yaw0`` and moved by ``offset`` (what a wheel-odometry node with
    a perfect heading would publish; the displacements use none of its absolute heading)."""
    from fusion.core.measurements import Recording

    rec = ds.recording
    od, gt = rec.streams["odom0"], rec.ground_truth
    j = np.minimum(np.searchsorted(gt.stamp_s, od.stamp_s), len(gt) - 1)
    R = np.stack([quat_wxyz_to_rot(q) for q in gt.ned_q_body[j]])
    M = euler_zyx_to_rot(yaw0, 0.0, 0.0)
    vw = np.einsum("nij,nj->ni", R, od.body_v_mps)
    dt = np.diff(od.stamp_s)
    p = np.cumsum(np.r_[[np.zeros(3)], 0.5 * (vw[1:] + vw[:-1]) * dt[:, None]], axis=0) @ M.T + np.asarray(offset)
    q = np.stack([rot_to_quat_wxyz(M @ r) for r in R])
    streams = dict(rec.streams)
    streams["odom0"] = replace(od, odom_p_m=p, odom_q_wxyz=q)
    return replace(ds, recording=Recording(streams, gt))


def test_odometry_pose_dataset_round_trip(tmp_path):
    """The odometry pose columns of body_velocity.csv: written and read back to 1e-9; a stream without them
    reads back NaN."""
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import read_dataset, write_dataset

    ds0, _ = simulate(load_scenario("skid-steer", {"duration_s": 8.0}), seed=2)
    ds = with_odometry_pose(ds0)
    a = ds.recording.streams["odom0"]
    b = read_dataset(write_dataset(ds, tmp_path / "p")).recording.streams["odom0"]
    np.testing.assert_allclose(b.odom_p_m, a.odom_p_m, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.odom_q_wxyz, a.odom_q_wxyz, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.body_v_mps, a.body_v_mps, atol=1e-9, rtol=0)
    c = read_dataset(write_dataset(ds0, tmp_path / "n")).recording.streams["odom0"]
    assert np.isnan(c.odom_p_m).all() and np.isnan(c.odom_q_wxyz).all()


@pytest.fixture(scope="module")
def skid60():
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate

    ds, _ = simulate(load_scenario("skid-steer", {"duration_s": 60.0}), seed=1)
    return ds


def _drift(ds, est: str, body_velocity: dict) -> float:
    """Final horizontal position error as a fraction of the distance driven, IMU + odometry only (the start
    heading given: there is no orientation stream)."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import run_dataset

    cfg = Config.model_validate({"sensors": {"orientation": {"enabled": False}, "init": {"heading_deg": 60.0},
                                             "body_velocity": body_velocity}})
    res = run_dataset(ds, est, cfg, ablation=Ablation(no_gnss=True))
    tr, gt = res.trajectories["ekf" if est == "ekf" else "smoothed"], ds.recording.ground_truth
    i0, i1 = np.minimum(np.searchsorted(gt.stamp_s, [res.init_t, tr.t[-1]]), len(gt) - 1)
    dist = float(np.linalg.norm(np.diff(gt.ned_p_body[i0:i1 + 1, :2], axis=0), axis=1).sum())
    assert dist > 40.0
    return float(np.linalg.norm(tr.p_ned[-1, :2] - (gt.ned_p_body[i1, :2] - gt.ned_p_body[i0, :2]))) / dist


def test_skid_steer_drift_twist_displacements(skid60):
    """The simulated skid-steer robot, 60 s (45 m), seed 1, no GNSS: the graph with every twist sample
    integrated between keyframes ends within 0.3 % of the distance (measured 0.155 %), and better than with the
    sample nearest each keyframe only (measured 0.254 %)."""
    every = _drift(skid60, "isam2", {})
    nearest = _drift(skid60, "isam2", {"graph_mode": "keyframe"})
    print(f"isam2 drift: every sample {100 * every:.3f} %, nearest sample {100 * nearest:.3f} %")
    assert every < 0.003
    assert every < nearest


def test_skid_steer_drift_odometry_pose(skid60):
    """The same drive with an odometry pose (the noisy twist integrated in a turned, moved odom frame) used as
    displacements instead of the twist: the EKF (through its clone) and the graph end within 0.3 % of the
    distance (measured 0.161 % and 0.231 %)."""
    ds = with_odometry_pose(skid60)
    for est in ("ekf", "isam2"):
        e = _drift(ds, est, {"use_pose": True})
        print(f"{est} drift with the odometry pose: {100 * e:.3f} %")
        assert e < 0.003, (est, e)
